"""The engine and the spec over a checkpoint directory (the `checkpoint` backend path)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from tokensteer_policy.engine import PolicyEngine, read_stats
from tokensteer_policy.settings import PolicySettings
from tokensteer_policy.testing import constant_chunk, make_obs
from tokensteer_proto import fast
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
    (copy / "stats.json").unlink()
    got = read_stats(copy)
    for feature in ("action", "observation.state"):
        for k in ("q01", "q99"):
            np.testing.assert_allclose(got[feature][k], ref[feature][k], rtol=1e-6)
