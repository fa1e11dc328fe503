"""A tiny random π0-FAST checkpoint, written once per test session and reloaded strictly."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    from tokensteer_policy.tiny import build_tiny_checkpoint

    return build_tiny_checkpoint(tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="session")
def tiny_policy(tiny_ckpt):
    from tokensteer_policy.lerobot_backend import load_policy

    return load_policy(tiny_ckpt.root, tiny_ckpt.text_tokenizer, tiny_ckpt.fast_tokenizer, device="cpu")


@pytest.fixture(scope="session")
def state_stats(tiny_ckpt):
    st = tiny_ckpt.policy_dir.read_stats()["observation.state"]
    return st["q01"], st["q99"]


@pytest.fixture(scope="session")
def fast_tok(tiny_ckpt):
    from tokensteer_proto.fast import FastTokenizer

    return FastTokenizer.load(tiny_ckpt.fast_tokenizer)


@pytest.fixture(scope="session")
def openpi_fixture():
    """The tiny π0-FAST reference made by openpi's own JAX code (`shared/fixtures/openpi_pi0fast_tiny`,
    beside the repository; `TOKENSTEER_OPENPI_FIXTURE` overrides)."""
    import os
    from pathlib import Path

    path = Path(os.environ.get("TOKENSTEER_OPENPI_FIXTURE") or
                Path(__file__).resolve().parents[3].parent / "shared" / "fixtures" / "openpi_pi0fast_tiny")
    if not (path / "params").is_dir() or not (path / "reference.npz").is_file():
        pytest.skip(f"openpi reference fixture not found at {path} (it lives in shared/fixtures beside the repo)")
    return path


@pytest.fixture(scope="session")
def converted_openpi(openpi_fixture, tmp_path_factory):
    """The fixture converted by `convert_openpi`, with the project's stand-in tokenizers."""
    from tokensteer_policy.convert import convert_openpi

    return convert_openpi(openpi_fixture, tmp_path_factory.mktemp("openpi") / "policy", standin_tokenizers=True)


@pytest.fixture(scope="session")
def codec(tiny_policy):
    """The tiny policy's FAST codec (10 x 8 chunks, identity-like quantile stats)."""
    import numpy as np

    from tokensteer_policy.action_codec import ActionCodec
    from tokensteer_proto.messages import NormStats
    from tokensteer_proto.normalize import Normalizer

    norm = Normalizer("quantile", NormStats(q01=np.full(8, -1.0), q99=np.full(8, 1.0)), 8)
    return ActionCodec(tiny_policy.action_tokenizer, 10, 8, norm)


@pytest.fixture(scope="session")
def grammar(codec):
    return codec.grammar()
