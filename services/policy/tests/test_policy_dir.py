"""PolicyDir: the policy directory's layout, read and written in one place."""

from __future__ import annotations

import hashlib

import pytest

from tokensteer_policy.policy_dir import PolicyDir, PolicyDirError, read_arch
from tokensteer_policy.settings import PolicySettings


def test_the_embedded_policy_is_a_complete_policy_directory_built_here():
    d = PolicyDir.embedded()
    assert d.check() is d and d.is_complete() and d.built_here
    assert d.read_arch() is not None and d.read_arch() == read_arch(d.checkpoint)
    assert set(d.read_stats()) == {"action", "observation.state"}
    assert d.weights_sha256() == hashlib.sha256(d.weights.read_bytes()).hexdigest()
    # what soup compares: everything but the weights, and never config.json (it names the run's tokenizers)
    assert d.weights not in d.shared_parts() and d.config not in d.shared_parts()


def test_an_incomplete_directory_is_named_part_by_part(tmp_path):
    d = PolicyDir(tmp_path / "p")
    with pytest.raises(PolicyDirError, match="no checkpoint/"):
        d.check()
    d.checkpoint.mkdir(parents=True)
    d.config.write_text("{}")
    with pytest.raises(PolicyDirError, match="no checkpoint/model.safetensors"):
        d.check()
    d.weights.write_bytes(b"w")
    with pytest.raises(PolicyDirError, match="no text_tokenizer"):
        d.check()
    d.text_tokenizer.mkdir()
    d.fast_tokenizer.mkdir()
    assert d.check().is_complete() and not d.built_here and d.read_arch() is None


def test_the_tiny_checkpoint_is_written_by_the_one_writer(tiny_ckpt):
    """Weights, arch, stats and LeRobot's own processor files, whose normaliser holds the same stats."""
    d = tiny_ckpt.policy_dir
    assert d is not None and d.checkpoint == tiny_ckpt.root and d.is_complete() and d.built_here
    assert d.read_arch() == tiny_ckpt.arch
    processors = sorted(p.name for p in d.checkpoint.glob("policy_*processor*"))
    assert any(n.startswith("policy_preprocessor") for n in processors) and any(n.startswith("policy_postprocessor") for n in processors)


def test_the_service_settings_take_a_policy_directory(tiny_ckpt, tmp_path):
    d = tiny_ckpt.policy_dir
    s = PolicySettings(backend="checkpoint", policy_dir=d.root)
    assert s.files() == (d.checkpoint, d.text_tokenizer, d.fast_tokenizer)
    s = PolicySettings(backend="checkpoint", checkpoint=d.checkpoint, fast_tokenizer=tmp_path)  # tokenizers beside it by default
    assert s.files() == (d.checkpoint, d.text_tokenizer, tmp_path)
    with pytest.raises(ValueError, match="TOKENSTEER_POLICY_DIR"):
        PolicySettings(backend="checkpoint")
    with pytest.raises(ValueError, match="has no config.json"):
        PolicySettings(backend="checkpoint", policy_dir=tmp_path)
