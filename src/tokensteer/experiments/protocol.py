"""Where our protocol differs from the paper's: the list every report prints under "Where we differ".

The common differences (policy, actions executed a chunk, episode limits, clock, cameras, trial
counts) are read from the records themselves — what the sim said it did — not from defaults; each
experiment adds its own (layout, users, definitions).
"""

from __future__ import annotations

from typing import Any

from tokensteer_proto import robot

PAPER_EXECUTE = 8
"""DROID's runtime executes 8 actions of each 10-action π0-FAST chunk."""
PAPER_IMAGE = 224
"""π0-FAST-DROID's camera images (224 × 224)."""

POLICY_NOTE = (
    "The policy is not the paper's: a 0.95 M-parameter π0-FAST trained in this sim on a few thousand "
    "scripted demonstrations (docs/embedded-policy.md) stands in for the 3 B π0-FAST-DROID. Token Steering "
    "only shows when the policy's first action tokens carry the direction and its completions follow "
    "them, so these rates are a property of this small policy as much as of the method. The services, the "
    "steering tokens, the window and the sim's judges are the real thing, and a better checkpoint runs "
    "through the same command.")


def _values(records: list[dict[str, Any]], key: str) -> list[Any]:
    return sorted({str(r.get(key)) for r in records})


def _steps(m: int) -> str:
    """`600 steps (40 s)`: an episode limit in 15 Hz steps and sim seconds."""
    return f"{m} step{'s' if m != 1 else ''} ({m / robot.CONTROL_HZ:.3g} s)"


def common(records: list[dict[str, Any]], n: int | str, paper_n: str, paper_limit: str) -> list[str]:
    """The differences every experiment shares, as the records show them."""
    execute = _values(records, "execute_steps")
    limits: dict[str, set[int]] = {}
    for r in records:
        if r.get("max_steps") is not None:
            limits.setdefault(r["task"], set()).add(int(r["max_steps"]))
    said = "; ".join(f"{t} {', '.join(_steps(m) for m in sorted(ms))}"
                     for t, ms in sorted(limits.items())) or "not recorded (records made before the sim said)"
    cams = sorted({tuple(r["cameras"]) for r in records if r.get("cameras") and None not in r["cameras"]})
    out = [
        f"**Policy.** {POLICY_NOTE}",
        f"**Actions a chunk.** The sim executed {' / '.join(execute)} of each 10-action chunk before asking again "
        f"(the policy's spec); DROID's runtime, the paper's, executes {PAPER_EXECUTE}.",
        f"**Episode limits.** Here: {said}. The paper: {paper_limit}.",
        "**Clock.** Sim time in lockstep: the arm waits while the policy decodes, so decode time never moves the "
        "robot and completion times are sim seconds (the paper's robot ran on, and its times are wall clock).",
        f"**Cameras.** {', '.join(f'{w}×{h}' for w, h in cams) or 'not recorded'} images (the policy's training "
        f"size); π0-FAST-DROID sees {PAPER_IMAGE}×{PAPER_IMAGE}.",
        f"**Trials.** {n if isinstance(n, str) else f'{n} a cell'} here; the paper: {paper_n}.",
    ]
    return out


def where_we_differ(items: list[str]) -> str:
    """The report's "Where we differ" section: one bullet a difference."""
    return "**Where we differ.**\n\n" + "\n".join(f"- {item}" for item in items)
