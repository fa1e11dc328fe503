"""FAST tokenizer: round trip, strictness, directory/blob format, AutoProcessor and LeRobot."""

from __future__ import annotations

import json
import os
from importlib import resources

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
    assert set(blob) == set(fast.TOKENSTEER_FILES)
    again = fast.load_blob(blob)
    assert isinstance(again, fast.CharLevelFastTokenizer) and again.fingerprint() == tok.fingerprint()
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


# ------------------------------------------- the public FAST layout (byte-level BPE, stand-in)
OWN_PROCESSOR_SOURCE = resources.files("tokensteer_proto").joinpath("fast_processor.py").read_bytes()
PUBLIC_SCALE = 60.0  # coefficients up to ±190: shifted by min_token, most are 2-byte UTF-8, and the
# seeded alphabet (381 characters, the public one has 709) covers every byte-level byte token


def public_data() -> np.ndarray:
    """Training chunks for the stand-in; the constant ±1 chunks put the full range in the data (the
    public fit takes min/max from the data)."""
    chunks = smooth_chunks(np.random.default_rng(10), 1500)
    return np.concatenate([chunks, np.ones((2, H, D)), -np.ones((2, H, D))])


@pytest.fixture(scope="module", params=[900, 420], ids=["merged", "split"])
def public_dir(request, tmp_path_factory):
    """A public-layout directory; vocab 420 leaves few merges, so most 2-byte coefficients are
    encoded as two byte tokens that each hold half a character."""
    from tokensteer_proto.fast_standin import build_public_standin

    pytest.importorskip("transformers")
    return build_public_standin(tmp_path_factory.mktemp("public"), public_data(), scale=PUBLIC_SCALE,
                                vocab_size=request.param)


@pytest.fixture(scope="module")
def public_tok(public_dir):
    return fast.FastTokenizer.load(public_dir, time_horizon=H, action_dim=D)


@pytest.fixture(scope="module")
def public_processor(public_dir):
    os.environ["HF_HUB_OFFLINE"] = "1"
    transformers = pytest.importorskip("transformers")
    return transformers.AutoProcessor.from_pretrained(str(public_dir), trust_remote_code=True, local_files_only=True)


def _splits_a_character(b: bytes) -> bool:
    return bool(b) and (b[0] & 0xC0 == 0x80 or b[-1] >= 0xC0 or (b[-1] & 0xC0 == 0x80 and len(b) == 1))


def test_public_layout_loads_as_byte_level(public_tok, public_dir):
    tok = public_tok
    assert tok.byte_level and (tok.scale, tok.min_token) == (PUBLIC_SCALE, -tok.max_token)
    assert tok.max_token == round(np.sqrt(H) * PUBLIC_SCALE)  # the seeded alphabet's top: the data's max
    assert (tok.time_horizon, tok.action_dim) == (H, D)
    assert fast.FastTokenizer.load(public_dir).time_horizon is None  # the public config leaves it open
    # byte-level tokens can hold part of a coefficient: per-token counts are the character-level format's alone
    assert isinstance(tok, fast.ByteLevelFastTokenizer) and not hasattr(tok, "coefficient_counts")
    assert isinstance(fast.FastTokenizer.load(public_dir), fast.ByteLevelFastTokenizer)


def test_public_encode_equals_the_public_processor_and_decodes_back(public_tok, public_processor, request):
    rng = np.random.default_rng(4)
    chunks = np.concatenate([smooth_chunks(rng, 40), rng.uniform(-1, 1, size=(10, H, D))])
    theirs = public_processor(chunks)
    ours = [public_tok.encode(c).tolist() for c in chunks]
    assert ours == theirs
    for c, ids in zip(chunks, ours):
        assert np.array_equal(public_tok.decode_coefficients(ids), public_tok.coefficients(c))
        assert np.max(np.abs(public_tok.decode(ids) - c)) <= np.sqrt(H) * 0.5 / PUBLIC_SCALE + 1e-12
    np.testing.assert_allclose(public_processor.decode(ours, time_horizon=H, action_dim=D),
                               [public_tok.decode(i) for i in ours], atol=1e-12)
    tb = public_tok.token_bytes()
    split = sum(_splits_a_character(tb[i]) for ids in ours for i in ids)
    if "split" in request.node.callspec.id:
        assert split > 0  # the byte-level path really is exercised


def test_public_strict_decode(public_tok):
    tok = public_tok
    ids = tok.encode(smooth_chunks(np.random.default_rng(5), 1)[0]).tolist()
    with pytest.raises(TokenizationError):
        tok.decode(ids[:-1])  # too few coefficients (or half a character)
    with pytest.raises(TokenizationError):
        tok.decode(ids + ids[:1])
    with pytest.raises(TokenizationError):
        tok.decode(ids + [tok.vocab_size])
    tb = tok.token_bytes()
    unused = [i for i, b in enumerate(tb) if not b]  # seeded raw characters no encoding produces
    assert unused
    with pytest.raises(TokenizationError, match="unknown"):
        tok.decode(ids + unused[:1])
    lead = next(i for i, b in enumerate(tb) if len(b) == 1 and b[0] >= 0xC2)  # a lone UTF-8 lead byte
    with pytest.raises(TokenizationError, match="UTF-8"):
        tok.decode(ids[:-1] + [lead])
    assert tok.decode(ids[:-1], relaxed=True).shape == (H, D)
    with pytest.raises(TokenizationError):
        tok.encode(np.full((H, D), 5.0))
    with pytest.raises(TokenizationError, match="shape"):
        fast.load_blob(tok.to_blob()).decode(ids)  # no shape in the public config and none given


def test_public_lerobot_decode_path_matches(public_tok, public_processor):
    torch = pytest.importorskip("torch")
    modeling = pytest.importorskip("lerobot.policies.pi0_fast.modeling_pi0_fast")

    class Holder:
        action_tokenizer = public_processor

    chunks = smooth_chunks(np.random.default_rng(6), 6)
    ids = [public_tok.encode(c).tolist() for c in chunks]
    tensors = [torch.tensor(i, dtype=torch.long) for i in ids]
    ours = np.stack([public_tok.decode(i) for i in ids])
    for relaxed in (True, False):
        theirs = modeling.PI0FastPolicy.decode_actions_with_fast(Holder(), tensors, H, D, relaxed_decoding=relaxed)
        np.testing.assert_allclose(theirs, ours, atol=1e-12)


def test_public_blob_carries_no_code_and_writes_ours(public_tok, public_dir, tmp_path):
    blob = fast.to_blob(public_dir)
    assert set(blob) == {"processor_config.json", "tokenizer.json", "tokenizer_config.json"}
    with pytest.raises(TokenizationError, match="unexpected"):
        fast.load_blob({**blob, "processing_action_tokenizer.py": b"import os"})
    again = fast.load_blob(blob, time_horizon=H, action_dim=D)
    assert again.fingerprint() == public_tok.fingerprint() and again.to_blob() == blob
    shaped = {**blob, "processor_config.json": json.dumps(
        {**json.loads(blob["processor_config.json"]), "time_horizon": H, "action_dim": D}).encode()}
    assert (fast.load_blob(shaped).time_horizon, fast.load_blob(shaped).action_dim) == (H, D)
    with pytest.raises(SpecMismatchError):
        fast.load_blob(shaped, time_horizon=H + 1, action_dim=D)  # a stated shape is never overridden
    root = fast.write_blob({**blob, "processing_tokensteer_fast.py": b"raise SystemExit('sender code')"}, tmp_path / "w")
    assert sorted(p.name for p in root.iterdir()) == sorted(
        ["processor_config.json", "tokenizer.json", "tokenizer_config.json", "processing_tokensteer_fast.py"])
    assert (root / "processing_tokensteer_fast.py").read_bytes() == OWN_PROCESSOR_SOURCE
    written = fast.FastTokenizer.load(root, time_horizon=H, action_dim=D)
    chunk = smooth_chunks(np.random.default_rng(7), 1)[0]
    assert written.byte_level and np.array_equal(written.encode(chunk), public_tok.encode(chunk))
    os.environ["HF_HUB_OFFLINE"] = "1"
    transformers = pytest.importorskip("transformers")
    proc = transformers.AutoProcessor.from_pretrained(str(root), trust_remote_code=True, local_files_only=True)
    assert type(proc).__name__ == "TokensteerFastProcessor"
    ids = proc(chunk[None])
    assert ids == [public_tok.encode(chunk).tolist()]
    np.testing.assert_allclose(proc.decode(ids, H, D)[0], public_tok.decode(ids[0]), atol=0)


@pytest.mark.parametrize("mutate", ["two_configs", "no_config", "tokenizer_config_code", "not_bytelevel", "vocab_small", "no_min"])
def test_public_load_rejects_bad_files(public_dir, mutate):
    blob = fast.to_blob(public_dir)
    cfg = json.loads(blob["processor_config.json"])
    if mutate == "two_configs":
        blob["preprocessor_config.json"] = blob["processor_config.json"]
    elif mutate == "no_config":
        del blob["processor_config.json"]
    elif mutate == "tokenizer_config_code":
        blob["tokenizer_config.json"] = json.dumps({"auto_map": {"AutoTokenizer": ["x.Y", None]}}).encode()
    elif mutate == "not_bytelevel":
        bpe = json.loads(blob["tokenizer.json"])
        bpe["decoder"] = None
        blob["tokenizer.json"] = json.dumps(bpe).encode()
    elif mutate == "vocab_small":
        blob["processor_config.json"] = json.dumps({**cfg, "vocab_size": 100}).encode()
    elif mutate == "no_min":
        blob["processor_config.json"] = json.dumps({k: v for k, v in cfg.items() if k != "min_token"}).encode()
    with pytest.raises(TokenizationError):
        fast.load_blob(blob)


def test_public_preprocessor_config_name_is_accepted(public_dir, public_tok):
    blob = fast.to_blob(public_dir)
    blob["preprocessor_config.json"] = blob.pop("processor_config.json")
    assert fast.load_blob(blob, time_horizon=H, action_dim=D).fingerprint() == public_tok.fingerprint()


def test_public_encode_refuses_what_a_sparsely_seeded_bpe_would_drop(tmp_path):
    """A BPE seeded with fewer than 324 characters may lack the byte tokens of characters absent
    from its data (here chr(1), coefficient min_token + 1): encode refuses instead of returning
    the ids the BPE gives, which would silently miss that coefficient."""
    from tokensteer_proto.fast_standin import build_public_standin

    pytest.importorskip("transformers")
    scale = 100 / np.sqrt(H)  # a constant ±1 column has DC coefficient ±100: characters 0..200
    data = np.concatenate([0.2 * smooth_chunks(np.random.default_rng(11), 300), np.ones((1, H, D)), -np.ones((1, H, D))])
    tok = fast.FastTokenizer.load(build_public_standin(tmp_path, data, scale=scale, vocab_size=400), time_horizon=H, action_dim=D)
    assert (tok.min_token, tok.max_token) == (-100, 100)
    column = lambda c: np.tile(np.r_[c / (np.sqrt(H) * scale), np.zeros(D - 1)], (H, 1))  # noqa: E731
    for c in (tok.min_token, 0, tok.max_token):
        assert tok.decode_coefficients(tok.encode(column(c)))[0, 0] == c
    assert len(tok.bpe.encode(fast.fp.to_text(tok.coefficients(column(-99)), tok.min_token)).ids) > 0
    with pytest.raises(TokenizationError, match="cannot encode"):
        tok.encode(column(-99))
