"""The paper's metrics, per trial record, as its text and appendix define them.

- **SIR (pick)**, the appendix's: the first block grasped and lifted 3 cm is the steered one.
- **SIR (pick and place)**, the main text's "picks up and places the block in the intended
  direction": the block in the bowl at the end is the steered one.
- **MPE**: `pick_path_efficiency` (straight line from the start to where the block was lifted, over
  the tool path travelled until then) averaged over the trials counted as SIR (pick) successes.
- **Entropy**: per action-token position after the injection window, the policy's own
  distribution renormalised over the action tokens; the end marker and any text token are not
  action positions and are left out.
A measurement that is missing is never read as 0: the functions return None (the caller counts and
shows it) or raise `RecordError` where the record contradicts itself.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

END_ID = -1
"""Trace id of the end-of-action marker (`tokensteer_policy.result.END_FAST_ID`); text is -2."""


class RecordError(ValueError):
    """A trial record lacks what its own verdict says it has (e.g. an SIR success without a path)."""


def sir_pick(r: dict[str, Any]) -> bool:
    """The appendix's SIR: the first block picked lies in the steered direction."""
    return r.get("picked_direction") == r["tags"]["direction"]


def sir_place(r: dict[str, Any]) -> bool | None:
    """The main text's SIR: the block in the bowl at the end lies in the steered direction (None:
    the record predates the sim's `placed_direction`)."""
    if "placed_direction" not in r:
        return None
    return r["placed_direction"] == r["tags"]["direction"]


def pick_efficiency(r: dict[str, Any]) -> float:
    """MPE's per-trial value for an SIR (pick) success; a success without one is a broken record."""
    v = r.get("pick_path_efficiency")
    if v is None or not math.isfinite(v) or v <= 0:
        raise RecordError(f"{r['key']}: picked the steered block but has no pick_path_efficiency ({v!r})")
    return float(v)


def mpe_values(rs: list[dict[str, Any]]) -> list[float]:
    """The per-trial path efficiencies MPE averages: those of the SIR (pick) successes."""
    return [pick_efficiency(r) for r in rs if sir_pick(r)]


def token_fraction(r: dict[str, Any]) -> float | None:
    """Forced over decoded action tokens across the episode (None when nothing was decoded)."""
    return r["tokens_forced"] / r["tokens_total"] if r["tokens_total"] else None


def key_fraction(r: dict[str, Any]) -> float | None:
    """Fraction of the episode's sim time the user held a key (the intent service's intent was
    active); None for a record made before it was measured."""
    if r.get("key_s") is None or not r["sim_s"]:
        return None
    return r["key_s"] / r["sim_s"]


def steered_step_fraction(r: dict[str, Any]) -> float | None:
    """Fraction of the executed actions that came from a steered chunk (None: not recorded)."""
    if r.get("steered_steps") is None or not r["steps"]:
        return None
    return r["steered_steps"] / r["steps"]


def known(values: list[float | None]) -> tuple[list[float], int]:
    """The measured values, and how many were missing (shown beside the number, never averaged as 0)."""
    got = [float(v) for v in values if v is not None]
    return got, len(values) - len(got)


# ----- entropy ------------------------------------------------------------------------------
def action_entropy(trace: dict[str, Any]) -> np.ndarray:
    """Entropy at each action position of a decode trace, in order: positions up to (not
    including) the end marker whose id is an action token. NaN stays NaN."""
    ids, ent = trace["ids"], trace["entropy_action"]
    if len(ids) != len(ent):
        raise RecordError(f"trace at step {trace.get('step')}: {len(ids)} ids but {len(ent)} entropies")
    out = []
    for i, e in zip(ids, ent):
        if i == END_ID:
            break
        if i >= 0:
            out.append(float("nan") if e is None else float(e))  # a record keeps a non-finite entropy as null
    return np.asarray(out, dtype=float)


def after_window(trace: dict[str, Any], w: int) -> np.ndarray:
    """Action-position entropies after the first `w` positions (the injection window at b = 0)."""
    return action_entropy(trace)[w:]


def by_position(rows: list[np.ndarray], from_end: bool = False) -> list[list[float]]:
    """Column j = every row's j-th value (counted from the end with `from_end`); rows shorter than
    j + 1 add nothing to column j, and a NaN is left out of its column (`nan_count` counts them)."""
    width = max((len(r) for r in rows), default=0)
    cols: list[list[float]] = [[] for _ in range(width)]
    for r in rows:
        seq = r[::-1] if from_end else r
        for j, v in enumerate(seq):
            if math.isfinite(v):
                cols[j].append(float(v))
    return cols


def nan_count(rows: list[np.ndarray]) -> int:
    return int(sum(int(np.sum(~np.isfinite(r))) for r in rows))
