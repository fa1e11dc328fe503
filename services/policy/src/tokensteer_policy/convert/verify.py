"""Checks that a converted checkpoint is exactly what LeRobot's `PI0FastPytorch` expects.

- `expected_shapes`: the model's own state dict (names and shapes), built on the meta device, so
  even the full-size model (3.45 B parameters) costs no memory;
- `check_targets`: every expected key is produced with its shape, and nothing is left over;
- `strict_load`: `load_state_dict(strict=True)` of the written file into the model the checkpoint
  directory describes (never `from_pretrained`, which prints and returns random weights when the
  load fails). Tensors are memory-mapped and assigned, not copied.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Mapping

from .errors import ConversionError

MODEL_PREFIX = "model."
"""`PI0FastPolicy` keys = `PI0FastPytorch` keys with this prefix (what `save_pretrained` writes)."""


def _meta_model(config, arch):
    import torch
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPytorch

    from ..tiny import architecture

    with architecture(arch), torch.device("meta"):
        return PI0FastPytorch(config)


def expected_shapes(config, arch) -> dict[str, tuple[int, ...]]:
    """`{key: shape}` of `PI0FastPytorch(config)` (with the architecture override `arch`, or None)."""
    return {k: tuple(v.shape) for k, v in _meta_model(config, arch).state_dict().items()}


def check_targets(produced: Iterable[tuple[str, tuple[int, ...]]], expected: Mapping[str, tuple[int, ...]]) -> None:
    """Raise ConversionError unless `produced` is exactly `expected`: every key, its shape, no more."""
    got = dict(produced)
    missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
    wrong = [(k, got[k], expected[k]) for k in sorted(set(got) & set(expected)) if tuple(got[k]) != tuple(expected[k])]
    if missing or extra or wrong:
        raise ConversionError(
            f"the conversion does not produce LeRobot's state dict: {len(missing)} keys missing {missing[:3]}, "
            f"{len(extra)} left over {extra[:3]}, {len(wrong)} of the wrong shape "
            + "; ".join(f"{k}: {a} vs {b}" for k, a, b in wrong[:3]))


def strict_load(checkpoint: str | Path) -> int:
    """Load `checkpoint/model.safetensors` strictly into the model `checkpoint/config.json` (and its
    architecture override) describes; return the number of tensors loaded."""
    from lerobot.configs import PreTrainedConfig
    from safetensors import safe_open

    from ..policy_dir import read_arch, weights_file

    ckpt = Path(checkpoint)
    config = PreTrainedConfig.from_pretrained(ckpt, local_files_only=True)
    model = _meta_model(config, read_arch(ckpt))
    with safe_open(str(weights_file(ckpt)), framework="pt") as f:
        state = {k.removeprefix(MODEL_PREFIX): f.get_tensor(k) for k in f.keys()}
    try:
        model.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as exc:
        raise ConversionError(f"strict load of {ckpt} failed: {exc}") from exc
    return len(state)
