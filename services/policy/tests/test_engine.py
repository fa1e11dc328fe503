"""The engine and the spec over a checkpoint directory (the `checkpoint` backend path)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from tokensteer_policy.engine import PolicyEngine, read_stats
from tokensteer_policy.settings import PolicySettings
from tokensteer_policy.testing import constant_chunk, make_obs
from tokensteer_policy.policy_dir import stats_file
from tokensteer_proto import fast
from tokensteer_proto.errors import SpecMismatchError
from tokensteer_proto.messages import PolicySpec


@pytest.fixture(scope="module")
def engine(tiny_ckpt):
    return PolicyEngine.from_settings(PolicySettings(backend="checkpoint", checkpoint=tiny_ckpt.root, device="cpu"))


def test_spec_carries_stats_and_a_loadable_tokenizer(engine, tiny_ckpt):
    spec = PolicySpec.now("policy.test", 1, spec_version=engine.spec_version, horizon=engine.horizon,
                          action_dim=engine.action_dim, normalization=engine.normalization, stats=engine.stats,
                          tokenizer_files=engine.tokenizer_files)
    assert (spec.horizon, spec.action_dim, spec.normalization) == (10, 8, "quantile")
    tok = fast.load_blob(dict(spec.tokenizer_files))
    assert tok.fingerprint() == fast.FastTokenizer.load(tiny_ckpt.fast_tokenizer).fingerprint()
    assert tok.vocab_size == engine.model.vocab.fast_size


def test_spec_says_what_the_policy_was_trained_and_tuned_for(engine):
    """The checkpoint's camera resolution; no open-loop length unless the settings give one."""
    side = engine.model.policy.config.image_resolution
    assert engine.image_size == (side[0], side[1]) and min(side) >= 8
    assert engine.execute_steps is None
    embedded = PolicyEngine.from_settings(PolicySettings(backend="embedded", device="cpu"))
    assert (embedded.image_size, embedded.execute_steps) == ((64, 64), 4)  # what docs/embedded-policy.md measured


def test_the_shipped_tokenizer_runs_this_packages_own_processor():
    """The embedded policy's FAST directory carries a verbatim copy of proto's processor source
    (what LeRobot's AutoProcessor executes), not an older one."""
    from importlib import resources

    from tokensteer_policy.policy_dir import PolicyDir
    from tokensteer_proto import fast_processor

    source = resources.files("tokensteer_proto").joinpath("fast_processor.py").read_bytes()
    assert (PolicyDir.embedded().fast_tokenizer / fast_processor.PROCESSOR_FILE).read_bytes() == source


def test_execute_steps_beyond_the_horizon_are_refused(engine):
    with pytest.raises(SpecMismatchError, match="execute_steps 11"):
        PolicyEngine(engine.model, engine.codec, normalization=engine.normalization, stats=engine.stats,
                     tokenizer_files=engine.tokenizer_files, spec_version="x", execute_steps=11)


def test_infer_steered_chunk_is_valid_and_unnormalised(engine, tiny_ckpt):
    tok = fast.FastTokenizer.load(tiny_ckpt.fast_tokenizer)
    ids = tok.encode(constant_chunk(7)).tolist()
    inf = engine.infer(make_obs(3), ids, b=0, w=3)
    assert inf.chunk.valid and inf.result.fast_ids[:3].tolist() == ids[:3]
    np.testing.assert_allclose(engine.codec.normalizer.normalize(inf.chunk.actions, clip=False), inf.chunk.normalized, atol=1e-9)


def test_stats_from_lerobot_processor_files(tiny_ckpt, tmp_path):
    ref = read_stats(tiny_ckpt.root)
    copy = tmp_path / "ckpt"
    shutil.copytree(tiny_ckpt.root, copy)
    stats_file(copy).unlink()  # LeRobot's normaliser files are left
    got = read_stats(copy)
    for feature in ("action", "observation.state"):
        for k in ("q01", "q99"):
            np.testing.assert_allclose(got[feature][k], ref[feature][k], rtol=1e-6)


@pytest.fixture(scope="module")
def public_fast_dir(tmp_path_factory):
    """A stand-in for the public FAST tokenizer (byte-level BPE, public layout) with the tiny
    checkpoint's 256 FAST ids; scale 25 makes coefficients up to ±79, so 2-byte characters occur."""
    pytest.importorskip("transformers")
    from tokensteer_policy.tiny import random_chunks
    from tokensteer_proto.fast_standin import build_public_standin

    data = np.concatenate([random_chunks(400, 10, 8, seed=3), np.ones((2, 10, 8)), -np.ones((2, 10, 8))])
    return build_public_standin(tmp_path_factory.mktemp("public_fast"), data, scale=25.0, vocab_size=256)


def test_engine_serves_a_public_byte_level_fast_tokenizer(tiny_ckpt, public_fast_dir):
    from tokensteer_policy.engine import check_fast_blob
    from tokensteer_policy.lerobot_backend import CheckpointError

    engine = PolicyEngine.from_settings(PolicySettings(backend="checkpoint", checkpoint=tiny_ckpt.root,
                                                       fast_tokenizer=public_fast_dir, device="cpu"))
    assert "processing_action_tokenizer.py" not in engine.tokenizer_files  # never the sender's code
    tok = fast.load_blob(dict(engine.tokenizer_files), time_horizon=engine.horizon, action_dim=engine.action_dim)
    assert tok.byte_level and tok.token_bytes() == engine.codec.token_bytes
    assert type(engine.model.policy.action_tokenizer).__name__ == "UniversalActionProcessor"
    chunk = constant_chunk(7, amp=0.3)
    ids = tok.encode(chunk).tolist()
    assert ids == engine.model.policy.action_tokenizer(chunk[None])[0]  # the policy's own processor agrees
    forced = engine.infer(make_obs(3), ids, b=0, w=len(ids))  # the whole steering chunk forced
    assert forced.chunk.valid and forced.result.fast_ids.tolist()[: len(ids)] == ids
    np.testing.assert_allclose(forced.chunk.normalized, tok.decode(ids), atol=1e-12)
    steered = engine.infer(make_obs(4), ids, b=0, w=3)  # free decoding after the window, grammar on
    assert steered.chunk.valid, steered.chunk.reason
    with pytest.raises(CheckpointError, match="differ"):
        check_fast_blob(fast.FastTokenizer.load(tiny_ckpt.fast_tokenizer).to_blob(), engine.codec)
