"""openpi's `assets/<asset_id>/norm_stats.json` -> the policy directory's `stats.json`.

openpi normalises with quantiles as `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1` (and un-normalises
with the same width); LeRobot and `tokensteer_proto.normalize` use `(x - q01) / (q99 - q01)`. The
converted `q99` is therefore openpi's `q99 + 1e-6`, so that every reader of `stats.json` — the
policy service's prompt and chunk decoding, the kinematics service's steering chunks, LeRobot's
own normaliser — computes exactly openpi's numbers. mean/std are copied as they are. The original
file is kept beside it (`OPENPI_STATS_FILE`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .errors import ConversionError

QUANTILE_EPS = 1e-6
"""openpi's `normalize.py` adds this to the quantile range."""
OPENPI_STATS_FILE = "openpi_norm_stats.json"
FEATURES = {"actions": "action", "state": "observation.state"}
"""openpi's stats keys -> LeRobot's feature names."""


def find_norm_stats(src: Path, asset_id: str | None) -> Path:
    """`src/assets/<asset_id>/norm_stats.json` (asset_id defaults to the only one there)."""
    assets = src / "assets"
    if asset_id is None:
        found = sorted(p.parent.name for p in assets.glob("*/norm_stats.json"))
        if not found:
            raise ConversionError(f"no normalisation stats: {assets}/<asset_id>/norm_stats.json is missing")
        if len(found) > 1:
            raise ConversionError(f"several asset ids in {assets} ({', '.join(found)}): choose one (--asset-id)")
        asset_id = found[0]
    path = assets / asset_id / "norm_stats.json"
    if not path.is_file():
        raise ConversionError(f"{path} does not exist")
    return path


def convert_stats(path: Path, action_dim: int) -> dict[str, dict[str, list[float]]]:
    """`{"action": {...}, "observation.state": {...}}` from openpi's NormStats JSON (see module doc)."""
    try:
        raw = json.loads(path.read_text())["norm_stats"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConversionError(f"{path} is not openpi's NormStats JSON ({{\"norm_stats\": {{...}}}}): {exc}") from exc
    out: dict[str, dict[str, list[float]]] = {}
    for theirs, ours in FEATURES.items():
        if theirs not in raw:
            raise ConversionError(f"{path} has no {theirs!r} stats (it has {sorted(raw)})")
        stats = {k: np.asarray(v, dtype=np.float64) for k, v in raw[theirs].items() if v is not None and k in ("mean", "std", "q01", "q99")}
        if "q01" not in stats or "q99" not in stats:
            raise ConversionError(f"{path}: {theirs} stats lack q01/q99 (π0-FAST-DROID normalises with quantiles)")
        if any(v.ndim != 1 or v.size < action_dim or not np.all(np.isfinite(v)) for v in stats.values()):
            raise ConversionError(f"{path}: {theirs} stats must be finite 1-D arrays of at least {action_dim} values")
        if np.any(stats["q99"] < stats["q01"]):
            raise ConversionError(f"{path}: {theirs} has q99 < q01")
        stats["q99"] = stats["q99"] + QUANTILE_EPS
        out[ours] = {k: v.tolist() for k, v in stats.items()}
    return out
