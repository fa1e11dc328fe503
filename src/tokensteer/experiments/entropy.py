"""Entropy after steering (Fig. 3 and the appendix's token-diversity figure).

Twenty `scattered_blocks` scenes × four directions, "pick up the block", w = 2, b = 0, 1 m/s:
the first chunk of each episode is decoded with the same two steering tokens per direction (the
arm starts at the same pose), and the policy's decode trace gives the tokens it generated after
them and, per action position, the entropy of its own distribution over the action tokens
(`DecodeTrace.entropy_action`, before the grammar mask). The same twenty scenes decoded without
steering are the baseline: "low right after the window" means lower than the unsteered policy's
own entropy at that position, on the same scene. The end-of-action marker is not an action
position and is left out (`metrics.action_entropy`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import metrics, protocol, stats
from .base import Experiment, Figure, error_bars, table, write_csv
from .steering import DIRECTIONS
from .trials import NO_USER, Trial, control, steer_script

W = 2
SHOWN = 12
"""Positions in the tables (the figure shows every position with at least 3 chunks)."""


class EntropyExperiment(Experiment):
    name = "entropy"
    title = "Entropy after steering (Fig. 3)"
    paper_ref = "Fig. 3, appendix Fig."
    cell = "scenes (each steered in 4 directions and decoded once unsteered)"
    default_trials = 20
    paper_trials = 20
    default_seed_base = 20_000
    tasks = ("scattered_blocks",)

    def limit(self, task: str) -> int:
        """One control step: the first chunk is all this experiment looks at (--max-steps aside)."""
        return self.params.max_steps or 1

    def protocol(self) -> dict[str, Any]:
        return {"user": steer_script("<direction>", 1.0, 1.0), "w": W, "baseline": "unsteered, same scenes"}

    def trials(self) -> list[Trial]:
        steps = self.limit("scattered_blocks")
        steered = [Trial(key=f"{d}/s{self.seed_base + i}", task="scattered_blocks", seed=self.seed_base + i,
                         max_steps=steps, control=control(True, 0, W), user=steer_script(d, 1.0, 1.0),
                         tags={"condition": "steered", "direction": d, "scene": i}, keep_traces=1)
                   for d in DIRECTIONS for i in range(self.n)]
        unsteered = [Trial(key=f"unsteered/s{self.seed_base + i}", task="scattered_blocks", seed=self.seed_base + i,
                           max_steps=steps, control=control(False, 0, W), user={"user": NO_USER},
                           tags={"condition": "unsteered", "direction": None, "scene": i}, keep_traces=1)
                     for i in range(self.n)]
        return steered + unsteered

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        steered, unsteered = first_chunks(records)
        if not steered:
            return "No steered first chunk was recorded."
        rows_s = {key: metrics.after_window(t, W) for key, (_, t) in steered.items()}
        rows_u = {key: metrics.after_window(t, W) for key, (_, t) in unsteered.items()}
        curves = {(align, cond): [stats.bootstrap(col) for col in metrics.by_position(list(rows.values()), align == "end")]
                  for align in ("start", "end") for cond, rows in (("steered", rows_s), ("unsteered", rows_u))}
        tabs = []
        for align, head in (("start", "action position (1 = first; the window is 1–2)"), ("end", "action position from the end (1 = last)")):
            cs, cu = curves[(align, "steered")], curves[(align, "unsteered")]
            rows = []
            for j in range(min(SHOWN, max(len(cs), len(cu)))):
                pos = W + j + 1 if align == "start" else j + 1
                rows.append([pos, cs[j].cell() if j < len(cs) else "–", cu[j].cell() if j < len(cu) else "–",
                             diff_cell(scene_difference(steered, unsteered, j, align))])
            tabs.append(table([head, "steered: mean entropy, nats [95 % CI] (n chunks)", "unsteered, same scenes",
                               "steered − unsteered, paired by scene: median, signed-rank p (n scenes)"], rows))
        fig = Figure(out / "entropy.png", "(a) the first chunk's FAST ids (rows: direction × scene; the first "
                     f"{W} columns are the forced steering tokens); (b) mean entropy per action position after the window, "
                     "steered and unsteered on the same scenes, 95 % bootstrap intervals; (c) the same counted from the end")
        fig.data(["alignment", "position", "condition", "mean", "low", "high", "n"],
                 [[align, (W + j + 1 if align == "start" else j + 1), cond, *e.row()]
                  for (align, cond), es in curves.items() for j, e in enumerate(es)])
        write_csv(out / "entropy_ids.csv", ["key", "condition", "direction", "scene", "position", "id", "forced", "entropy_action"],
                  [[k, r["tags"]["condition"], r["tags"]["direction"], r["tags"]["scene"], i + 1, t["ids"][i], t["forced"][i], t["entropy_action"][i]]
                   for k, (r, t) in {**steered, **unsteered}.items() for i in range(len(t["ids"]))])
        self._draw(fig, steered, curves)
        distinct = {d: len({tuple(t["ids"]) for r, t in steered.values() if r["tags"]["direction"] == d}) for d in DIRECTIONS}
        per_dir = {d: sum(1 for r, _ in steered.values() if r["tags"]["direction"] == d) for d in DIRECTIONS}
        free = len({tuple(t["ids"]) for _, t in unsteered.values()})
        div = table(["direction", "scenes", "distinct token sequences (steered: after the same steering prefix)"],
                    [[d, per_dir[d], distinct[d]] for d in DIRECTIONS] + [["unsteered (baseline)", len(unsteered), free]])
        nan = metrics.nan_count([*rows_s.values(), *rows_u.values()])
        notes = (f"{nan} action positions had no finite entropy and are left out of their means (never counted as 0). "
                 if nan else "Every action position had a finite entropy. ")
        return "\n\n".join([*tabs, self._tests(steered, unsteered, rows_s), div, notes + "Data: `entropy_ids.csv`.",
                            fig.markdown(), self._differ(records)])

    def _draw(self, fig: Figure, steered: dict, curves: dict) -> None:
        longest = max(len(t["ids"]) for _, t in steered.values())
        ids = np.full((len(steered), longest), np.nan)
        for i, (_, t) in enumerate(steered.values()):
            ids[i, : len(t["ids"])] = t["ids"]
        with fig as plt:
            f, (a, b, c) = plt.subplots(1, 3, figsize=(14, 4.2), gridspec_kw={"width_ratios": [1.3, 1, 1]})
            a.imshow(np.ma.masked_invalid(np.where(ids < 0, np.nan, ids)), aspect="auto", interpolation="nearest", cmap="viridis")
            a.axvline(W - 0.5, color="white", lw=1)
            a.set_xlabel("action-token position")
            a.set_ylabel(" / ".join(DIRECTIONS) + " (scenes)")
            for ax, align in ((b, "start"), (c, "end")):
                for k, cond in enumerate(("steered", "unsteered")):
                    es = [(j, e) for j, e in enumerate(curves[(align, cond)]) if e.n >= 3]
                    xs = [(W + j + 1 if align == "start" else j + 1) + 0.1 * k for j, _ in es]
                    error_bars(ax, xs, [e for _, e in es], cond, "o-" if k == 0 else "s--")
                ax.set_xlabel("action position after the window" if align == "start" else "action position from the end")
                ax.set_ylabel("entropy (nats)")
                ax.legend(fontsize=7)
            c.invert_xaxis()

    def _tests(self, steered: dict, unsteered: dict, rows_s: dict) -> str:
        """The paper's three claims, each with its test."""
        lines = []
        first = scene_difference(steered, unsteered, 0, "start")
        if first.n:
            verb = (("lower" if first.statistic < 0 else "higher") + " than") if first.significant else "not shown to differ from"
            lines.append(f"Right after the window (position {W + 1}) the steered entropy is {verb} the unsteered policy's on the "
                         f"same scenes ({diff_cell(first)}); the paper: small.")
        pairs = [(r[0], r[1]) for r in rows_s.values() if len(r) >= 2 and np.isfinite(r[:2]).all()]
        if pairs:
            t = stats.signed_rank([a for a, _ in pairs], [b for _, b in pairs])
            d = float(np.median([b - a for a, b in pairs]))
            verb = ("rises" if d > 0 else "falls") if t.significant else "is not shown to change"
            lines.append(f"From position {W + 1} to {W + 2} the steered entropy {verb} (median change {d:+.2f} nats; "
                         f"paired by chunk, {t.cell()}); the paper: it rises after the window.")
        late = [(float(np.mean(r[:-1])), float(r[-1])) for r in rows_s.values() if len(r) >= 3 and np.isfinite(r).all()]
        if late:
            t = stats.signed_rank([a for a, _ in late], [b for _, b in late])
            d = float(np.median([b - a for a, b in late]))
            verb = ("lower than" if d < 0 else "higher than") if t.significant else "not shown to differ from"
            lines.append(f"The last action position's entropy is {verb} the chunk's other free positions' mean (median "
                         f"{d:+.2f} nats; paired by chunk, {t.cell()}); the paper: it falls late in the chunk.")
        return ("**Tests** (two-sided; words follow the test, p < 0.05). These three are the paper's claims, tested once "
                "each; the tables' per-position p-values are many (one a position and alignment) and uncorrected for "
                "multiple comparisons — read them as description, not as further findings:\n\n" + "\n".join(f"- {x}" for x in lines))

    def _differ(self, records: list[dict[str, Any]]) -> str:
        return protocol.where_we_differ([
            "**Baseline.** The paper shows no unsteered entropy; ours decodes the same scenes without steering, so a "
            "'low' entropy is low against the policy's own, position for position.",
            "**Entropy.** Over the action-token range (the distribution renormalised there, before the grammar mask), at "
            "action positions only: the end marker is left out. Later positions exist only in longer chunks, so each "
            "position's n is given; the from-the-end table aligns every chunk at its end instead.",
            *protocol.common(records, f"{self.n} scenes × {len(DIRECTIONS)} directions steered ({self.n * len(DIRECTIONS)} trials) "
                             f"and the same {self.n} scenes unsteered", "20 scenes × 4 directions (80 trials)",
                             "none (the first chunk is what is measured)")])


def first_chunks(records: list[dict[str, Any]]) -> tuple[dict[str, tuple[dict, dict]], dict[str, tuple[dict, dict]]]:
    """key -> (record, its first decode trace), steered and unsteered. A steered trial whose first
    chunk was not forced to the window, or an unsteered one that was, or one without a trace, is a
    broken record: `RecordError`, naming it (it must be rerun, not left out)."""
    steered, unsteered, broken = {}, {}, []
    for r in records:
        t = (r.get("traces") or [None])[0]
        cond = r["tags"].get("condition", "steered")
        if t is None:
            broken.append(f"{r['key']} (no trace)")
        elif cond == "steered" and t["forced"][:W] != [1] * W:
            broken.append(f"{r['key']} (first chunk forced {t['forced'][:W]})")
        elif cond == "unsteered" and any(t["forced"]):
            broken.append(f"{r['key']} (unsteered but forced)")
        else:
            (steered if cond == "steered" else unsteered)[r["key"]] = (r, t)
    if broken:
        raise metrics.RecordError(f"{len(broken)} entropy trials cannot be used: {', '.join(broken[:8])}")
    return steered, unsteered


def scene_difference(steered: dict, unsteered: dict, j: int, align: str) -> stats.Test:
    """Signed-rank test over scenes of (the scene's mean steered entropy at position j over its
    directions − its unsteered entropy at j); `statistic` is the median difference's sign × |median|."""
    base = {r["tags"]["scene"]: metrics.after_window(t, W) for r, t in unsteered.values()}
    per_scene: dict[int, list[float]] = {}
    for r, t in steered.values():
        row = metrics.after_window(t, W)
        row = row[::-1] if align == "end" else row
        if j < len(row) and np.isfinite(row[j]):
            per_scene.setdefault(r["tags"]["scene"], []).append(float(row[j]))
    a, b = [], []
    for scene, vals in per_scene.items():
        u = base.get(scene)
        u = None if u is None else (u[::-1] if align == "end" else u)
        if u is not None and j < len(u) and np.isfinite(u[j]):
            a.append(float(u[j]))
            b.append(float(np.mean(vals)))
    t = stats.signed_rank(a, b)
    return stats.Test(t.name, float(np.median(np.subtract(b, a))) if a else float("nan"), t.p, t.n)


def diff_cell(t: stats.Test) -> str:
    """`-0.41 nats, p = 0.003 (n 20)` for a `scene_difference`."""
    if not np.isfinite(t.statistic):
        return f"– (n {t.n})"
    return f"{t.statistic:+.2f} nats, p = {t.p:.3g} (n {t.n})"
