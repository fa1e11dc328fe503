"""The block-and-bowl steering sweeps: injection window (Table 1, Fig. 1) and start index (Fig. 2).

Four blocks left/right/front/back of a bowl, the direction-agnostic instruction "pick up the block
and place it in the bowl"; the scripted user holds the direction of one block at 1 m/s for the
first second of the episode; the policy forces action tokens [b, b+w) to the steering tokens.
Every cell runs the same seeds in every direction, so conditions are paired by (direction, seed).
Metrics (`metrics`): SIR as the appendix defines it (the first block lifted is the steered one) and
as the main text does (the steered block ends in the bowl); MPE over the SIR (pick) successes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import metrics, protocol, stats
from .base import Condition, Experiment, Figure, by, error_bars, fmt, pair, table, write_csv
from .trials import Trial, control, steer_script

DIRECTIONS = ("forward", "back", "left", "right")
STEER_S, STEER_SPEED = 1.0, 1.0
PAPER_WINDOW = {1: (0.38, 0.724), 2: (1.00, 0.663), 4: (1.00, 0.602), 6: (0.94, 0.564)}
"""Table 1: injection window -> (SIR, MPE)."""
PAPER_N = "16 trials a window (its SIRs are sixteenths: 0.38 = 6/16, 0.94 = 15/16), 4 directions"
LAYOUT_NOTE = ("**Layout.** Our blocks sit 20 cm from the bowl's centre (the back one 15 cm, the arm's reach near "
               "its base), the bowl under the start tool; the paper gives no distances.")
MPE_NOTE = ("**MPE.** Straight line over travelled tool path from the start to the lift, over the SIR (pick) "
            "successes: the main text's definition. The appendix's whole-rollout version ends near the start "
            "above the bowl and would say nothing for a pick-and-place.")


def summary(rs: list[dict[str, Any]]) -> dict[str, stats.Estimate]:
    """One cell: both SIRs, MPE over the SIR successes, task success, tokens forced a steered chunk."""
    place, missing = metrics.known([metrics.sir_place(r) for r in rs])
    forced = [r["tokens_forced"] / r["steered_chunks"] for r in rs if r["steered_chunks"]]
    return {"sir": stats.rate([metrics.sir_pick(r) for r in rs]),
            "sir_place": stats.rate([bool(v) for v in place]) if not missing else stats.proportion(0, 0),
            "mpe": stats.bootstrap(metrics.mpe_values(rs)),
            "success": stats.rate([r["success"] for r in rs]),
            "forced": stats.bootstrap(forced)}


def by_direction(rs: list[dict[str, Any]]) -> str:
    """Pick SIR per direction as k/n (n is too small a direction for an interval to say much)."""
    cells = []
    for d in DIRECTIONS:
        g = [r for r in rs if r["tags"]["direction"] == d]
        cells.append(f"{sum(metrics.sir_pick(r) for r in g)}/{len(g)}" if g else "–")
    return " / ".join(cells)


def inside(e: stats.Estimate, paper: float | None) -> str:
    """Is the paper's value inside our 95 % interval?"""
    if paper is None or not np.isfinite(e.low):
        return "–"
    return "yes" if e.low - 1e-9 <= paper <= e.high + 1e-9 else "no"


def _draw_layout(ax: Any) -> None:
    from tokensteer_sim.tasks.blocks import BOWL_CENTRE, BOWL_RADIUS, DIRECTIONS, nominal_block_xy

    import matplotlib.pyplot as plt

    ax.add_patch(plt.Circle((-BOWL_CENTRE[1], BOWL_CENTRE[0]), BOWL_RADIUS, fill=False, color="navy"))
    for name in DIRECTIONS:
        p = nominal_block_xy(name)
        ax.scatter(-p[1], p[0], marker="s", s=60, color="grey", zorder=3)
    ax.set_aspect("equal")
    ax.set_xlim(-0.3, 0.3)
    ax.set_ylim(0.2, 0.75)


def draw_paths(ax: Any, rs: list[dict[str, Any]], title: str) -> None:
    """Top-down tool paths: blue when the steered block was picked, red otherwise."""
    _draw_layout(ax)
    for r in rs:
        p = np.asarray(r["path"])
        if len(p):
            ax.plot(-p[:, 1], p[:, 0], color="tab:blue" if metrics.sir_pick(r) else "tab:red", alpha=0.6, lw=1)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("-y (m)", fontsize=8)
    ax.set_ylabel("x (m)", fontsize=8)


def path_rows(groups: dict[tuple, list[dict[str, Any]]]) -> list[list[Any]]:
    """The paths figure's data: one row per recorded tool position."""
    return [[label, r["key"], r["tags"]["direction"], r.get("picked_direction"), int(metrics.sir_pick(r)), i, p[0], p[1], p[2]]
            for (label,), rs in groups.items() for r in rs for i, p in enumerate(r["path"])]


PATH_HEADER = ["condition", "key", "direction", "picked_direction", "sir_pick", "step", "x", "y", "z"]


class SteeringSweep(Experiment):
    """Steered block_bowl trials over a set of conditions × the four directions."""

    cell = "per condition and direction"
    default_seed_base = 10_000
    tasks = ("block_bowl",)
    paper_n = PAPER_N
    axis = "w"
    """The tag the paper's trend is over (w or b)."""

    def conditions(self) -> list[Condition]:
        raise NotImplementedError

    def protocol(self) -> dict[str, Any]:
        return {"user": steer_script("<direction>", STEER_S, STEER_SPEED), "conditions": [
            {"label": c.label, "control": c.control} for c in [*self.conditions(), *self.params.conditions]]}

    def trials(self) -> list[Trial]:
        out = []
        for cond in [*self.conditions(), *self.params.conditions]:
            for d in DIRECTIONS:
                for i in range(self.n):
                    seed = self.seed_base + i
                    out.append(Trial(key=f"{cond.label}/{d}/s{seed}", task="block_bowl", seed=seed, max_steps=self.limit("block_bowl"),
                                     control=cond.control, user=steer_script(d, STEER_S, STEER_SPEED),
                                     tags={"condition": cond.label, "direction": d, **_window_tags(cond.control)}))
        return out

    def own(self, groups: dict[tuple, list[dict[str, Any]]]) -> list[tuple[Any, list[dict[str, Any]]]]:
        """(setting, records) of the paper's own rows (w1.. or b0..), the ones its trend is about."""
        return [(rs[0]["tags"][self.axis], rs) for (label,), rs in groups.items() if label == f"{self.axis}{rs[0]['tags'][self.axis]}"]

    def trend(self, groups: dict[tuple, list[dict[str, Any]]], outcome: str) -> tuple[stats.Test, list[Any]]:
        """The trend test of `outcome` (sir, success, mpe) over the paper's rows, and those rows' settings."""
        rows = self.own(groups)
        xs, ys = [], []
        for x, rs in rows:
            vals = metrics.mpe_values(rs) if outcome == "mpe" else [
                float(metrics.sir_pick(r) if outcome == "sir" else r["success"]) for r in rs]
            xs += [x] * len(vals)
            ys += vals
        return stats.trend(xs, ys), [x for x, _ in rows]

    def differ(self, records: list[dict[str, Any]], extra: list[str]) -> str:
        return protocol.where_we_differ([*extra, LAYOUT_NOTE, MPE_NOTE, *protocol.common(
            records, f"{self.n * len(DIRECTIONS)} a {self.axis} ({self.n} a direction)", self.paper_n, "none stated (1 s of steering, then the policy until it placed a block)")])


def _window_tags(c: dict[str, Any]) -> dict[str, Any]:
    return {"w": c.get("window_width"), "b": c.get("window_start")}


class WindowExperiment(SteeringSweep):
    name = "window"
    title = "Injection window (Table 1, Fig. 1)"
    paper_ref = "Table 1 / Fig. 1"
    default_trials = 1
    paper_trials = 4  # 16 a window: the paper's SIRs are sixteenths (0.38 = 6/16, 0.94 = 15/16)

    def conditions(self) -> list[Condition]:
        return [Condition(f"w{w}", control(True, 0, w)) for w in (1, 2, 4, 6)]

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        groups = by(records, "condition")
        rows, fig_rows, cells = [], [], {}
        for (label,), rs in groups.items():
            s = cells[label] = summary(rs)
            w = rs[0]["tags"]["w"]
            paper = PAPER_WINDOW.get(w) if label == f"w{w}" else None
            rows.append([label, len(rs), s["sir"].cell(), s["sir_place"].cell(), s["mpe"].cell(3), by_direction(rs),
                         s["success"].cell(), fmt(s["forced"].value, 1), fmt(paper[0]) if paper else "–",
                         inside(s["sir"], paper[0] if paper else None), fmt(paper[1], 3) if paper else "–",
                         inside(s["mpe"], paper[1] if paper else None)])
            for metric in ("sir", "sir_place", "mpe", "success"):
                fig_rows.append([label, w, metric, *s[metric].row(), (paper[0] if metric == "sir" else paper[1] if metric == "mpe" else None) if paper else None])
        tab = table(["condition", "trials", "SIR (pick) [95 % CI] (n)", "SIR (pick and place)", "MPE over SIR successes",
                     "SIR fwd / back / left / right (k/n)", "task success", "tokens forced a steered chunk",
                     "paper SIR", "paper SIR in our CI", "paper MPE", "paper MPE in our CI"], rows)
        fig_a = Figure(out / "window_paths.png", "(a) top-down tool paths per window: blue = the steered block was picked, red = another or none")
        fig_a.data(PATH_HEADER, path_rows(groups))
        with fig_a as plt:
            fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.4), squeeze=False)
            for ax, ((label,), rs) in zip(axes[0], groups.items()):
                draw_paths(ax, rs, label)
        fig_b = Figure(out / "window_mpe.png", "(b) MPE (SIR successes) and SIR (pick) per window with 95 % intervals, ours and the paper's")
        fig_b.data(["condition", "w", "metric", "value", "low", "high", "n", "paper"], fig_rows)
        own = self.own(groups)
        with fig_b as plt:
            fig, ax = plt.subplots(figsize=(4.8, 3.4))
            error_bars(ax, [w for w, _ in own], [cells[f"w{w}"]["mpe"] for w, _ in own], "MPE (ours)")
            ax.plot(list(PAPER_WINDOW), [v[1] for v in PAPER_WINDOW.values()], "s--", label="MPE (paper)")
            error_bars(ax, [w + 0.1 for w, _ in own], [cells[f"w{w}"]["sir"] for w, _ in own], "SIR (ours)")
            ax.plot(list(PAPER_WINDOW), [v[0] for v in PAPER_WINDOW.values()], "s--", label="SIR (paper)")
            ax.set_xlabel("injection window w (tokens)")
            ax.set_ylim(0, 1.05)
            ax.legend(fontsize=7)
        return "\n\n".join([tab, self._tests(groups), fig_a.markdown(), fig_b.markdown(), self.differ(records, [])])

    def _tests(self, groups: dict[tuple, list[dict[str, Any]]]) -> str:
        """The paper's claims, each with its test: SIR rises from w = 1 to w = 2 (paired: McNemar),
        SIR over w (trend), MPE falls with w (trend over the SIR successes' efficiencies)."""
        lines = []
        own = dict(self.own(groups))
        if 1 in own and 2 in own:
            pairs = pair(own[1], own[2], "seed", "direction")
            at1, at2 = [metrics.sir_pick(a) for a, _ in pairs], [metrics.sir_pick(b) for _, b in pairs]
            t = stats.mcnemar(at1, at2)
            verb = ("is higher than" if sum(at2) > sum(at1) else "is lower than") if t.significant else "is not shown to differ from"
            lines.append(f"SIR at w = 2 {verb} SIR at w = 1 ({summary(own[1])['sir'].cell()} → "
                         f"{summary(own[2])['sir'].cell()}; paired by direction and seed, {t.cell()}; the paper: 0.38 → 1.00)")
        if len(own) >= 2:
            ws = sorted(own)
            first, last = summary(own[ws[0]]), summary(own[ws[-1]])
            t, _ = self.trend(groups, "sir")
            lines.append(stats.trend_words("SIR (pick)", "w", t, first["sir"], last["sir"]))
            t, _ = self.trend(groups, "mpe")
            lines.append(stats.trend_words("MPE", "w", t, first["mpe"], last["mpe"]) + "; the paper: MPE falls 0.724 → 0.564")
        return "**Tests** (two-sided, 95 % intervals; words follow the test, p < 0.05):\n\n" + "\n".join(f"- {x}" for x in lines)


class StartIndexExperiment(SteeringSweep):
    name = "start-index"
    title = "Start index of the injection window (Fig. 2)"
    paper_ref = "Fig. 2"
    default_trials = 1
    paper_trials = 4
    axis = "b"
    paper_n = "not stated (the same block-and-bowl protocol as Table 1)"

    def conditions(self) -> list[Condition]:
        return [Condition(f"b{b}", control(True, b, 2)) for b in (0, 1, 2, 3)]

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        groups = by(records, "condition")
        rows, fig_rows, cells = [], [], {}
        for (label,), rs in groups.items():
            s = cells[label] = summary(rs)
            rows.append([label, len(rs), s["sir"].cell(), s["sir_place"].cell(), s["success"].cell(), by_direction(rs), s["mpe"].cell(3)])
            for metric in ("sir", "sir_place", "success", "mpe"):
                fig_rows.append([label, rs[0]["tags"]["b"], metric, *s[metric].row()])
        tab = table(["condition (w = 2)", "trials", "SIR (pick) [95 % CI] (n)", "SIR (pick and place)", "task completion",
                     "SIR fwd / back / left / right (k/n)", "MPE over SIR successes"], rows)
        fig = Figure(out / "start_index.png", "(a) tool paths per start index b; (b) SIR (pick) and task completion vs b, 95 % intervals")
        fig.data(["condition", "b", "metric", "value", "low", "high", "n"], fig_rows)
        write_csv(out / "start_index_paths.csv", PATH_HEADER, path_rows(groups))
        own = self.own(groups)
        with fig as plt:
            f, axes = plt.subplots(1, len(groups) + 1, figsize=(3.0 * (len(groups) + 1), 3.2), squeeze=False)
            for ax, ((label,), rs) in zip(axes[0], groups.items()):
                draw_paths(ax, rs, label)
            ax = axes[0][-1]
            error_bars(ax, [b for b, _ in own], [cells[f"b{b}"]["sir"] for b, _ in own], "SIR (pick)")
            error_bars(ax, [b + 0.1 for b, _ in own], [cells[f"b{b}"]["success"] for b, _ in own], "task completion", "s-")
            ax.set_xlabel("start index b")
            ax.set_ylim(0, 1.05)
            ax.legend(fontsize=7)
        lines = []
        if len(own) >= 2:
            first, last = summary(own[0][1]), summary(own[-1][1])
            t, _ = self.trend(groups, "sir")
            lines.append(stats.trend_words("SIR (pick)", "b", t, first["sir"], last["sir"]) + "; the paper: SIR falls as b grows")
            t, _ = self.trend(groups, "success")
            lines.append(stats.trend_words("task completion", "b", t, first["success"], last["success"])
                         + "; the paper: completion stays high")
        tests = "**Tests** (two-sided, 95 % intervals; words follow the test, p < 0.05):\n\n" + "\n".join(f"- {x}" for x in lines)
        paper = "**The paper** reports no numbers for this figure, only its shape: SIR falls as the window moves to higher-frequency tokens (b = 0 → 3) while task completion stays high."
        return "\n\n".join([tab, tests, fig.markdown() + " Paths: `start_index_paths.csv`.", paper, self.differ(records, [])])
