"""Two evaluations of the same episodes side by side: every rate with its Wilson interval, and
McNemar's exact test on the pairs.

A checkpoint decision (docs/embedded-policy.md: choose on development seeds, confirm on a fresh
seed base) compares two `tokensteer eval --out DIR` runs of the same seeds. Episodes pair by task,
instruction, seed and steered direction; two evaluations whose episodes are not the same set are
refused, since unpaired rates tested as paired would mislead. A steered episode counts when the
steered block was the one picked (the SIR); any other episode when it succeeded.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from tokensteer.experiments.stats import Estimate, Test, mcnemar, rate


class MismatchedEvaluations(ValueError):
    """The two evaluations did not run the same episodes."""


Key = tuple[str, str, int, str]


@dataclass(frozen=True)
class Row:
    """One group of paired episodes (a steered direction, a task, an instruction, or all steered)."""

    group: str
    a: Estimate
    b: Estimate
    only_a: int
    only_b: int
    test: Test


def load(directory: Path) -> dict[Key, bool]:
    """An evaluation's outcomes by episode key, from `DIR/episodes.jsonl`."""
    path = Path(directory) / "episodes.jsonl"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not an evaluation directory (tokensteer eval --out DIR writes it)")
    outcomes: dict[Key, bool] = {}
    for line_no, line in enumerate(path.read_text().splitlines(), 1):
        r = json.loads(line)
        key = (r["task"], r["instruction"], int(r["seed"]), r["steer"] or "")
        if key in outcomes:
            raise MismatchedEvaluations(f"{path}:{line_no}: episode {key} appears twice")
        outcomes[key] = r["picked_direction"] == r["steer"] if r["steer"] else bool(r["success"])
    return outcomes


def _group(key: Key) -> str:
    task, instruction, _seed, steer = key
    if steer:
        return f"{task} steer {steer}"
    return task if task == "block_bowl" else f"{task} | {instruction}"


def compare(a_dir: Path, b_dir: Path) -> list[Row]:
    """Per group, then over every steered episode: A's and B's rates, the discordant pairs, the test."""
    a, b = load(a_dir), load(b_dir)
    if a.keys() != b.keys():
        only = sorted(a.keys() - b.keys())[:3], sorted(b.keys() - a.keys())[:3]
        raise MismatchedEvaluations(f"the evaluations ran different episodes: only in A {only[0]}, only in B {only[1]}"
                                    " (use the same --seeds/--steer-seeds/--steer-seed-base/--tasks)")
    groups: dict[str, list[Key]] = {}
    for key in sorted(a):
        groups.setdefault(_group(key), []).append(key)
    steered = [k for k in sorted(a) if k[3]]
    if steered and len(groups) > 1:
        groups["all steered"] = steered
    rows = []
    for name, keys in groups.items():
        xs, ys = [a[k] for k in keys], [b[k] for k in keys]
        rows.append(Row(name, rate(xs), rate(ys), sum(x and not y for x, y in zip(xs, ys)),
                        sum(y and not x for x, y in zip(xs, ys)), mcnemar(xs, ys)))
    return rows


def table(rows: list[Row], a_name: str, b_name: str) -> str:
    """A markdown table of the rows (rates with 95 % Wilson intervals, exact McNemar p)."""
    lines = [f"| episodes (SIR where steered, else success) | {a_name} | {b_name} | only A / only B | McNemar exact p |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.group} | {r.a.cell()} | {r.b.cell()} | {r.only_a} / {r.only_b} | {r.test.p:.3g} |")
    return "\n".join(lines)
