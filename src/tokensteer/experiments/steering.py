"""The block-and-bowl steering sweeps: injection window (Table 1, Fig. 1) and start index (Fig. 2).

Four blocks left/right/front/back of a bowl, the direction-agnostic instruction "pick up the block
and place it in the bowl"; the scripted user holds the direction of one block at 1 m/s for the
first second of the episode; the policy forces action tokens [b, b+w) to the steering tokens.
SIR: the fraction of trials whose picked block (the sim's grasp detector) is the steered one.
MPE: the sim's `pick_path_efficiency` (straight line from the start to where the block was
lifted, over the tool path travelled until then), averaged over the trials the task succeeded in.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .base import Condition, Experiment, Figure, by, fmt, rate, table
from .trials import Trial, control, steer_script

DIRECTIONS = ("forward", "back", "left", "right")
STEER_S, STEER_SPEED = 1.0, 1.0
PAPER_WINDOW = {1: (0.38, 0.724), 2: (1.00, 0.663), 4: (1.00, 0.602), 6: (0.94, 0.564)}
"""Table 1: injection window -> (SIR, MPE)."""

POLICY_NOTE = (
    "The policy is not the paper's: a 0.95 M-parameter π0-FAST trained in this sim on a few thousand "
    "scripted demonstrations (docs/embedded-policy.md) stands in for the 3 B π0-FAST-DROID. Token Steering "
    "only shows when the policy's first action tokens carry the direction and its completions follow "
    "them; ours learnt that for some directions only, so its SIR is a property of this small policy as "
    "much as of the method. Everything else — the services, the steering tokens, the window, the sim's "
    "judges — is the real thing, and a better checkpoint runs through the same command.")


def _summary(rs: list[dict[str, Any]]) -> dict[str, Any]:
    sir = rate([r.get("picked_direction") == r["tags"]["direction"] for r in rs])
    done = [r for r in rs if r["success"]]
    eff = [r["pick_path_efficiency"] for r in done if r.get("pick_path_efficiency")]
    steered = [r["tokens_forced"] / max(1, r["steered_chunks"]) for r in rs if r["steered_chunks"]]
    return {"n": len(rs), "sir": sir, "success": rate([r["success"] for r in rs]), "mpe": float(np.mean(eff)) if eff else None,
            "steered_success": rate([r["success"] and r.get("picked_direction") == r["tags"]["direction"] for r in rs]),
            "forced_per_chunk": float(np.mean(steered)) if steered else None}


def _by_direction(rs: list[dict[str, Any]]) -> str:
    cells = []
    for d in DIRECTIONS:
        g = [r for r in rs if r["tags"]["direction"] == d]
        cells.append(fmt(rate([r.get("picked_direction") == d for r in g])) if g else "–")
    return " / ".join(cells)


def _draw_layout(ax: Any, highlight: str | None = None) -> None:
    from tokensteer_sim.tasks.blocks import BOWL_CENTRE, BOWL_RADIUS, DIRECTIONS, nominal_block_xy

    import matplotlib.pyplot as plt

    ax.add_patch(plt.Circle((-BOWL_CENTRE[1], BOWL_CENTRE[0]), BOWL_RADIUS, fill=False, color="navy"))
    for name in DIRECTIONS:
        p = nominal_block_xy(name)
        ax.scatter(-p[1], p[0], marker="s", s=60, color="tab:orange" if name == highlight else "grey", zorder=3)
    ax.set_aspect("equal")
    ax.set_xlim(-0.3, 0.3)
    ax.set_ylim(0.2, 0.75)


def draw_paths(ax: Any, rs: list[dict[str, Any]], title: str) -> None:
    """Top-down tool paths: blue when the steered block was picked, red otherwise."""
    _draw_layout(ax)
    for r in rs:
        p = np.asarray(r["path"])
        if len(p):
            hit = r.get("picked_direction") == r["tags"]["direction"]
            ax.plot(-p[:, 1], p[:, 0], color="tab:blue" if hit else "tab:red", alpha=0.6, lw=1)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("-y (m)", fontsize=8)
    ax.set_ylabel("x (m)", fontsize=8)


class SteeringSweep(Experiment):
    """Steered block_bowl trials over a set of conditions × the four directions."""

    cell = "per condition and direction"
    default_seed_base = 10_000
    default_max_steps = 300

    def conditions(self) -> list[Condition]:
        raise NotImplementedError

    def trials(self) -> list[Trial]:
        out = []
        for cond in [*self.conditions(), *self.params.conditions]:
            for d in DIRECTIONS:
                for i in range(self.n):
                    seed = self.seed_base + i
                    out.append(Trial(key=f"{cond.label}/{d}/s{seed}", task="block_bowl", seed=seed, max_steps=self.max_steps,
                                     control=cond.control, user=steer_script(d, STEER_S, STEER_SPEED),
                                     tags={"condition": cond.label, "direction": d, **_window_tags(cond.control)}))
        return out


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
        rows = []
        for (label,), rs in groups.items():
            s = _summary(rs)
            w = rs[0]["tags"]["w"]
            paper = PAPER_WINDOW.get(w) if label == f"w{w}" else None
            rows.append([label, s["n"], fmt(s["sir"]), fmt(s["mpe"], 3), _by_direction(rs), fmt(s["success"]),
                         fmt(s["forced_per_chunk"], 1), fmt(paper[0]) if paper else "–", fmt(paper[1], 3) if paper else "–"])
        tab = table(["condition", "trials", "SIR", "MPE", "SIR fwd / back / left / right", "task success",
                     "tokens forced a steered chunk", "paper SIR", "paper MPE"], rows)
        fig_a = Figure(out / "window_paths.png", "(a) top-down tool paths per window: blue = the steered block was picked, red = another or none")
        with fig_a as plt:
            fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.4), squeeze=False)
            for ax, ((label,), rs) in zip(axes[0], groups.items()):
                draw_paths(ax, rs, label)
        fig_b = Figure(out / "window_mpe.png", "(b) mean path efficiency (successful trials) and SIR per window, ours and the paper's")
        with fig_b as plt:
            fig, ax = plt.subplots(figsize=(4.5, 3.2))
            ws = [(rs[0]["tags"]["w"], _summary(rs)) for (label,), rs in groups.items() if label == f"w{rs[0]['tags']['w']}"]
            ax.plot([w for w, _ in ws], [s["mpe"] if s["mpe"] is not None else np.nan for _, s in ws], "o-", label="MPE (ours)")
            ax.plot(list(PAPER_WINDOW), [v[1] for v in PAPER_WINDOW.values()], "s--", label="MPE (paper)")
            ax.plot([w for w, _ in ws], [s["sir"] for _, s in ws], "o-", label="SIR (ours)")
            ax.plot(list(PAPER_WINDOW), [v[0] for v in PAPER_WINDOW.values()], "s--", label="SIR (paper)")
            ax.set_xlabel("injection window w (tokens)")
            ax.set_ylim(0, 1.05)
            ax.legend(fontsize=7)
        return "\n\n".join([tab, fig_a.markdown(), fig_b.markdown(), self._words(groups)])

    def _words(self, groups: dict) -> str:
        parts = []
        for (label,), rs in groups.items():
            s = _summary(rs)
            w = rs[0]["tags"]["w"]
            if label == f"w{w}" and w in PAPER_WINDOW:
                parts.append(f"w = {w}: SIR {fmt(s['sir'])} (paper {PAPER_WINDOW[w][0]:.2f}), MPE {fmt(s['mpe'], 3)} "
                             f"(paper {PAPER_WINDOW[w][1]:.3f})")
        return ("**Where we differ.** " + "; ".join(parts) + ". " + POLICY_NOTE + " The paper's trend to look for: "
                "SIR rises from w = 1 to w = 2 and stays high, MPE falls as w grows (wider windows override the "
                "policy's own refinement and overshoot). MPE here is measured from the start to the pick, the "
                "paper's main-text definition; its appendix's whole-rollout version ends near the start above the "
                "bowl and would be meaningless for a pick-and-place.")


class StartIndexExperiment(SteeringSweep):
    name = "start-index"
    title = "Start index of the injection window (Fig. 2)"
    paper_ref = "Fig. 2"
    default_trials = 1
    paper_trials = 4

    def conditions(self) -> list[Condition]:
        return [Condition(f"b{b}", control(True, b, 2)) for b in (0, 1, 2, 3)]

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        groups = by(records, "condition")
        rows = []
        for (label,), rs in groups.items():
            s = _summary(rs)
            rows.append([label, s["n"], fmt(s["sir"]), fmt(s["success"]), _by_direction(rs), fmt(s["mpe"], 3)])
        tab = table(["condition (w = 2)", "trials", "SIR", "task completion", "SIR fwd / back / left / right", "MPE"], rows)
        fig_a = Figure(out / "start_index.png", "(a) example tool paths per start index b; (b) SIR and task completion vs b")
        with fig_a as plt:
            fig, axes = plt.subplots(1, len(groups) + 1, figsize=(3.0 * (len(groups) + 1), 3.2), squeeze=False)
            for ax, ((label,), rs) in zip(axes[0], groups.items()):
                draw_paths(ax, rs, label)
            ax = axes[0][-1]
            bs = [(rs[0]["tags"]["b"], _summary(rs)) for (label,), rs in groups.items() if label == f"b{rs[0]['tags']['b']}"]
            ax.plot([b for b, _ in bs], [s["sir"] for _, s in bs], "o-", label="SIR")
            ax.plot([b for b, _ in bs], [s["success"] for _, s in bs], "s-", label="task completion")
            ax.set_xlabel("start index b")
            ax.set_ylim(0, 1.05)
            ax.legend(fontsize=7)
        sirs = [_summary(rs)["sir"] for rs in groups.values()]
        trend = "falls" if len(sirs) > 1 and sirs[0] is not None and sirs[-1] is not None and sirs[-1] < sirs[0] else "does not fall"
        words = (f"**Where we differ.** The paper reports no numbers for this figure, only its shape: SIR falls as the "
                 f"window moves to higher-frequency tokens (b = 0 → 3) while task completion stays high. Here SIR {trend} "
                 f"from b = 0 to b = 3. " + POLICY_NOTE)
        return "\n\n".join([tab, fig_a.markdown(), words])
