"""Where a checkpoint directory came from, recorded beside its weights (`SOURCE_FILE`).

A checkpoint converted from openpi says so, and which decode layout its weights were trained
for, so that the policy service decodes it in openpi's layout without being told; settings can
still override (`TOKENSTEER_LAYOUT`, `TOKENSTEER_POSITION_SKIP`). Checkpoints without the file are
this project's own or LeRobot's.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

SOURCE_FILE = "tokensteer_source.json"


@dataclass(frozen=True)
class CheckpointSource:
    """The record a converter writes into the checkpoint directory."""

    kind: Literal["openpi"]
    """The framework the weights were trained in."""
    layout: Literal["training", "lerobot", "openpi"]
    """The token layout the weights expect (see docs/policy.md)."""
    position_skip: int = 0
    """Positions skipped between the prefill and the first decoded token (openpi's sampler: 1)."""
    standin_tokenizers: bool = False
    """The tokenizer directories beside the checkpoint are stand-ins built by this project, not
    the real PaliGemma / `physical-intelligence/fast` files (the fixture's, for tests)."""
    details: dict[str, Any] = field(default_factory=dict)
    """Anything else worth keeping: the source path, sizes, on-disk dtypes, the stats' conversion."""

    def write(self, checkpoint: str | Path) -> Path:
        path = Path(checkpoint) / SOURCE_FILE
        path.write_text(json.dumps(asdict(self), indent=2))
        return path


def read_source(checkpoint: str | Path) -> CheckpointSource | None:
    """The checkpoint's source record, or None when it has none."""
    path = Path(checkpoint) / SOURCE_FILE
    if not path.is_file():
        return None
    return CheckpointSource(**json.loads(path.read_text()))
