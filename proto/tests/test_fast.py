"""FAST tokenizer: round trip, strictness, directory/blob format, AutoProcessor and LeRobot."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tokensteer_proto import fast
from tokensteer_proto.errors import SpecMismatchError, TokenizationError

H, D, SCALE = 10, 8, 10.0


def smooth_chunks(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random smooth chunks in [-1, 1]: a few low-frequency cosines per dim."""
    t = (np.arange(H) + 0.5) / H
    out = np.zeros((n, H, D))
    for k in range(3):
        amp = rng.uniform(-1, 1, size=(n, 1, D)) / (k + 1)
        out += amp * np.cos(np.pi * k * t)[None, :, None]
    return np.clip(out / 1.9, -1, 1)


@pytest.fixture(scope="module")
def tok() -> fast.FastTokenizer:
    return fast.FastTokenizer.fit(smooth_chunks(np.random.default_rng(0), 2000), scale=SCALE, vocab_size=512)


@pytest.fixture(scope="module")
def saved(tok, tmp_path_factory):
    return tok.save(tmp_path_factory.mktemp("fast"))


chunk_seeds = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=200, deadline=None)
@given(seed=chunk_seeds)
def test_round_trip_within_quantisation(tok, seed):
    chunk = smooth_chunks(np.random.default_rng(seed), 1)[0]
    ids = tok.encode(chunk)
    back = tok.decode(ids)
    assert back.shape == (H, D)
    # Rounding moves each orthonormal coefficient by <= 0.5/scale; the inverse DCT is an
    # isometry per dim, so every time-domain error is bounded by sqrt(H) * 0.5 / scale.
    assert np.max(np.abs(back - chunk)) <= np.sqrt(H) * 0.5 / SCALE + 1e-12
    assert np.array_equal(tok.decode_coefficients(ids), tok.coefficients(chunk))
    assert tok.coefficient_counts()[ids].sum() == H * D


@settings(max_examples=100, deadline=None)
@given(seed=chunk_seeds)
def test_any_chunk_in_bounds_encodes(tok, seed):
    chunk = np.random.default_rng(seed).uniform(-1, 1, size=(H, D))
    assert np.array_equal(tok.decode_coefficients(tok.encode(chunk)), tok.coefficients(chunk))


@settings(max_examples=100, deadline=None)
@given(seed=chunk_seeds, cut=st.integers(min_value=1, max_value=5))
def test_strict_decode_rejects_truncated_and_extended(tok, seed, cut):
    ids = tok.encode(smooth_chunks(np.random.default_rng(seed), 1)[0])
    with pytest.raises(TokenizationError):
        tok.decode(ids[: max(0, len(ids) - cut)])
    with pytest.raises(TokenizationError):
        tok.decode(np.concatenate([ids, ids[:cut]]))
    relaxed = tok.decode(ids[:-1], relaxed=True)
    assert relaxed.shape == (H, D)


@pytest.mark.parametrize("bad", [[-1], [10**6], [0.5], [[1, 2]], ["a"]])
def test_strict_decode_rejects_garbage(tok, bad):
    good = list(tok.encode(np.zeros((H, D))))
    with pytest.raises(TokenizationError):
        tok.decode(good + bad if not isinstance(bad[0], list) else bad)


def test_encode_rejects_bad_chunks(tok):
    with pytest.raises(SpecMismatchError):
        tok.encode(np.zeros((H, D + 1)))
    with pytest.raises(TokenizationError):
        tok.encode(np.full((H, D), np.nan))
    with pytest.raises(TokenizationError):
        tok.encode(np.full((H, D), 5.0))  # far outside the normalised range


def test_frequency_major_and_counts(tok):
    chunk = np.zeros((H, D))
    chunk[:, 1] = 0.5  # constant joint 2: only its DC coefficient is non-zero
    coeff = tok.coefficients(chunk)
    assert coeff[0, 1] == round(0.5 * np.sqrt(H) * SCALE) and np.count_nonzero(coeff) == 1
    counts = tok.coefficient_counts()
    assert counts.shape == (tok.vocab_size,) and counts.min() >= 1
    assert all(len(tok.token_coefficients(i)) == counts[i] for i in range(0, tok.vocab_size, 37))


def test_blob_round_trip(tok, saved):
    blob = fast.to_blob(saved)
    assert set(blob) == set(fast.BLOB_FILES)
    again = fast.load_blob(blob)
    assert again.fingerprint() == tok.fingerprint()
    chunk = smooth_chunks(np.random.default_rng(1), 1)[0]
    assert np.array_equal(again.encode(chunk), tok.encode(chunk))
    assert fast.FastTokenizer.load(saved).fingerprint() == tok.fingerprint()


@pytest.mark.parametrize("mutate", ["unknown_name", "bad_json", "missing", "wrong_vocab", "bad_bpe"])
def test_load_blob_rejects_bad_files(tok, mutate):
    blob = tok.to_blob()
    if mutate == "unknown_name":
        blob["../evil.py"] = b"x"
    elif mutate == "bad_json":
        blob["processor_config.json"] = b"{not json"
    elif mutate == "missing":
        del blob["tokenizer.json"]
    elif mutate == "wrong_vocab":
        blob["processor_config.json"] = blob["processor_config.json"].replace(b'"vocab_size": ', b'"vocab_size": 1')
    elif mutate == "bad_bpe":
        blob["tokenizer.json"] = b'{"model": 3}'
    with pytest.raises(TokenizationError):
        fast.load_blob(blob)


def test_write_blob_uses_own_processor_source(tok, tmp_path):
    blob = tok.to_blob()
    blob["processing_tokensteer_fast.py"] = b"raise SystemExit('sender code')"
    root = fast.write_blob(blob, tmp_path / "d")
    assert (root / "processing_tokensteer_fast.py").read_bytes() == tok.to_blob()["processing_tokensteer_fast.py"]


def test_fit_rejects_small_vocab():
    with pytest.raises(TokenizationError):
        fast.FastTokenizer.fit(smooth_chunks(np.random.default_rng(0), 10), vocab_size=20)


@pytest.fixture(scope="module")
def auto_processor(saved):
    os.environ["HF_HUB_OFFLINE"] = "1"  # nothing may come from the network
    transformers = pytest.importorskip("transformers")
    return transformers.AutoProcessor.from_pretrained(str(saved), trust_remote_code=True, local_files_only=True)


def test_auto_processor_loads_offline_and_agrees(tok, auto_processor, monkeypatch):
    proc = auto_processor
    assert (proc.scale, proc.min_token, proc.time_horizon, proc.action_dim) == (SCALE, tok.min_token, H, D)
    chunks = smooth_chunks(np.random.default_rng(2), 5)
    ids = proc(chunks)
    assert [list(tok.encode(c)) for c in chunks] == ids
    assert np.allclose(proc.decode(ids, H, D), [tok.decode(i) for i in ids], atol=0, rtol=0)
    with pytest.raises(ValueError):
        proc.decode([ids[0][:-1]], H, D)


def test_lerobot_decode_path_matches(tok, auto_processor):
    torch = pytest.importorskip("torch")
    modeling = pytest.importorskip("lerobot.policies.pi0_fast.modeling_pi0_fast")

    class Holder:  # LeRobot's decode reads only `self.action_tokenizer`
        action_tokenizer = auto_processor

    chunks = smooth_chunks(np.random.default_rng(3), 4)
    # LeRobot's training-side tokenisation calls the processor on a (1, H, D) CPU tensor.
    ids = [auto_processor(torch.tensor(c[None], dtype=torch.float32))[0] for c in chunks]
    assert ids == [list(tok.encode(c.astype(np.float32))) for c in chunks]
    tensors = [torch.tensor(i, dtype=torch.long) for i in ids]
    ours = np.stack([tok.decode(i) for i in ids])
    for relaxed in (True, False):
        theirs = modeling.PI0FastPolicy.decode_actions_with_fast(Holder(), tensors, H, D, relaxed_decoding=relaxed)
        np.testing.assert_allclose(theirs, ours, atol=1e-12)
