"""Average the weights of trained policy directories (a "model soup", Wortsman et al. 2022).

Fine-tunes of one ancestor on the same data can each be best in different directions; their
weight average often keeps the strengths of both (measured: docs/embedded-policy.md, "Run 9+10").
Only directories that share everything but the weights can be averaged: the architecture, the
normalisation stats and both tokenizers must be byte-identical, else a `SoupError` names what
differs and nothing is written. With `grow`, an ingredient may be shallower than the first (fewer
Gemma or SigLIP layers, nothing else different): it joins as the first's architecture with identity
layers (`transplant.grown_layers`) — e.g. a deepened fine-tune averaged with its ancestor.
"""

from __future__ import annotations

import filecmp
import json
import shutil
from pathlib import Path

from tokensteer_policy.policy_dir import PolicyDir



class SoupError(ValueError):
    """The directories cannot be averaged (missing weights, or they differ in more than weights)."""


def _same(a: Path, b: Path) -> bool:
    if a.is_dir() and b.is_dir():
        cmp = filecmp.dircmp(a, b)
        return not (cmp.left_only or cmp.right_only or cmp.funny_files) and all(
            filecmp.cmp(a / f, b / f, shallow=False) for f in cmp.common_files) and all(
            _same(a / d, b / d) for d in cmp.common_dirs)
    return a.is_file() and b.is_file() and filecmp.cmp(a, b, shallow=False)


DEPTHS = ("depth", "vision_depth")
"""Architecture fields a grown ingredient may have fewer of."""


def _shallower(d: PolicyDir, first: PolicyDir) -> bool:
    """`d`'s architecture is `first`'s with fewer (or as many) layers, and nothing else different."""
    mine, theirs = json.loads(d.arch_file.read_text()), json.loads(first.arch_file.read_text())
    return all(mine[k] <= theirs[k] for k in DEPTHS) and {k: v for k, v in mine.items() if k not in DEPTHS} == {
        k: v for k, v in theirs.items() if k not in DEPTHS}


def average(dirs: list[Path], out: Path, grow: bool = False) -> Path:
    """Write to `out` a policy directory whose weights are the mean of `dirs`' (the rest copied
    from the first); returns `out`. `grow`: shallower ingredients join with identity layers."""
    from safetensors.torch import load_file, save_file

    from .transplant import grown_layers

    if len(dirs) < 2:
        raise SoupError("average needs at least two policy directories")
    if out.exists():
        raise SoupError(f"{out} exists; choose a new directory")
    first = PolicyDir(dirs[0])
    for d in map(PolicyDir, dirs):
        if not d.weights.is_file():
            raise SoupError(f"{d.root} has no {d.weights.relative_to(d.root)}")
        for mine, theirs in zip(d.shared_parts(), first.shared_parts()):  # everything but the weights
            if not _same(theirs, mine) and not (grow and mine == d.arch_file and _shallower(d, first)):
                raise SoupError(f"{mine} differs from {theirs}: only weights may differ"
                                + ("" if grow or mine != d.arch_file else " (a shallower ingredient needs grow)"))
    tensors = [load_file(PolicyDir(d).weights) for d in dirs]
    if grow:
        tensors = [tensors[0]] + [{**t, **grown_layers(tensors[0], t)} for t in tensors[1:]]
    if any(t.keys() != tensors[0].keys() for t in tensors):
        raise SoupError("the checkpoints hold different tensors")
    mean = {}
    for name, first in tensors[0].items():
        if any(t[name].shape != first.shape for t in tensors):
            raise SoupError(f"tensor {name} has different shapes")
        mean[name] = (sum(t[name].double() for t in tensors) / len(tensors)).to(first.dtype) if first.is_floating_point() else first
    shutil.copytree(dirs[0], out)
    save_file(mean, PolicyDir(out).weights, metadata={"format": "pt"})
    return out
