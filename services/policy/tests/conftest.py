"""A tiny random π0-FAST checkpoint, written once per test session and reloaded strictly."""

from __future__ import annotations

import json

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
    st = json.loads((tiny_ckpt.root / "stats.json").read_text())["observation.state"]
    return st["q01"], st["q99"]


@pytest.fixture(scope="session")
def fast_tok(tiny_ckpt):
    from tokensteer_proto.fast import FastTokenizer

    return FastTokenizer.load(tiny_ckpt.fast_tokenizer)
