"""The user study (Table 2), with a simulated user in place of the seven people.

`drawer` (banana into the open drawer, then close it) and `sponge_swap` (three plates, two
sponges, three moves), each autonomously and steered: the oracle user presses keys at 0.5 m/s a
press in short bursts with a reaction time and occasional wrong keys, toward where the task's hint
says a person would steer (over the object, over where it goes, behind the drawer front then
forward), and lets the policy act the rest of the time; w = 4, b = 0. Success and stage progress
come from the sim's detectors; completion time is sim time from the start to success. The
paper's Wilcoxon rank-sum tests (scipy) compare the per-trial success (drawer) or progress (swap),
and the completion times of the successful trials.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .base import Experiment, Figure, Params, by, fmt, rate, table
from .steering import POLICY_NOTE
from .trials import NO_USER, Trial, control, oracle_user

TASKS = ("drawer", "sponge_swap")
SPEED, W = 0.5, 4
PAPER = {
    ("drawer", "autonomous"): (0.100, 74.0), ("drawer", "steered"): (0.725, 42.0),
    ("sponge_swap", "autonomous"): (0.167, None), ("sponge_swap", "steered"): (0.938, 133.8),
}
"""Table 2: (success rate — for the swap, stage progress — and median completion time in s)."""
PAPER_P = {"drawer": "success p = 0.003, time p = 0.020", "sponge_swap": "progress p < 0.001"}
MAX_STEPS = {"drawer": 800, "sponge_swap": 900}
"""The drawer's 800-step time-out is the paper's; the swap's is the task's own (60 s)."""
PAPER_MAX_STEPS = {"drawer": 800, "sponge_swap": 3600}
"""The paper gave the swap four minutes (3,600 steps at 15 Hz)."""


def ranksum(a: list[float], b: list[float]) -> float | None:
    """Two-sided Wilcoxon rank-sum p-value (scipy); 1.0 when both samples are one and the same constant."""
    from scipy.stats import ranksums

    if len(a) < 1 or len(b) < 1:
        return None
    if len(set(a) | set(b)) == 1:
        return 1.0
    return float(ranksums(a, b).pvalue)


class UserStudyExperiment(Experiment):
    name = "user-study"
    title = "User study with a simulated user (Table 2)"
    paper_ref = "Table 2"
    cell = "per task and condition"
    default_trials = 2
    paper_trials = 40  # the drawer's 72.5 % and 10.0 % are fortieths
    default_seed_base = 40_000
    default_max_steps = 0  # per task: MAX_STEPS

    def __init__(self, params: Params = Params()) -> None:
        super().__init__(params)
        self.steps = {t: params.max_steps or (PAPER_MAX_STEPS if params.paper else MAX_STEPS)[t] for t in TASKS}

    def setting(self) -> dict[str, Any]:
        return {**super().setting(), "max_steps": self.steps}

    def trials(self) -> list[Trial]:
        out = []
        for task in TASKS:
            for condition in ("autonomous", "steered"):
                steered = condition == "steered"
                for i in range(self.n):
                    seed = self.seed_base + i
                    out.append(Trial(key=f"{task}/{condition}/s{seed}", task=task, seed=seed, max_steps=self.steps[task],
                                     control=control(steered, 0, W), user=oracle_user(SPEED) if steered else {"user": NO_USER},
                                     tags={"task": task, "condition": condition}))
        return out

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        groups = by(records, "task", "condition")
        rows, tests, plot = [], [], []
        for task in TASKS:
            score = {}
            times = {}
            for condition in ("autonomous", "steered"):
                rs = groups.get((task, condition), [])
                if not rs:
                    continue
                score[condition] = [float(r["success"]) if task == "drawer" else float(r.get("progress") or 0.0) for r in rs]
                times[condition] = [r["sim_s"] for r in rs if r["success"]]
                paper = PAPER[(task, condition)]
                rows.append([task, condition, len(rs), fmt(rate([r["success"] for r in rs]), pct=True),
                             fmt(float(np.mean(score[condition])), pct=True) if task == "sponge_swap" else "–",
                             fmt(float(np.median(times[condition])), 1) if times[condition] else "–",
                             f"{paper[0]:.1%}", f"{paper[1]:.1f}" if paper[1] else "–"])
                plot.append((f"{task}\n{condition}", float(np.mean(score[condition])), times[condition]))
            if len(score) == 2:
                p_score = ranksum(score["autonomous"], score["steered"])
                p_time = ranksum(times["autonomous"], times["steered"]) if times["autonomous"] and times["steered"] else None
                tests.append([task, "success" if task == "drawer" else "stage progress", fmt(p_score, 3),
                              fmt(p_time, 3), PAPER_P[task]])
        tab = table(["task", "condition", "trials", "success", "stage progress", "median completion (s, sim)",
                     "paper success / progress", "paper median (s)"], rows)
        test_tab = table(["task", "score compared", "p (score)", "p (completion time)", "paper"], tests)
        fig = Figure(out / "user_study.png", "success (drawer) or stage progress (swap) per condition, and completion "
                     "times of the successful trials (sim seconds)")
        with fig as plt:
            f, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
            x = np.arange(len(plot))
            a.bar(x, [v[1] for v in plot])
            a.set_xticks(x, [v[0] for v in plot], fontsize=7)
            a.set_ylim(0, 1.05)
            for i, v in enumerate(plot):
                b.scatter(np.full(len(v[2]), i), v[2])
            b.set_xticks(x, [v[0] for v in plot], fontsize=7)
            b.set_ylabel("completion time (s)")
        words = ("**Where we differ.** The paper's seven people watched the robot and pressed keys; here a simulated "
                 "user presses toward the task's hint, which knows the plan (and, for the swap, remembers the start "
                 "arrangement, as the paper's users did). Its grasps and releases are left to the policy, as in the "
                 "paper: the six keys only move the tool. Completion times are sim seconds. "
                 "Trial counts at the defaults are far too small for the rank-sum tests to mean much; `--paper` runs the "
                 "paper's. " + POLICY_NOTE + " If the policy never learnt a task (the shipped checkpoint was trained "
                 "without drawer or sponge_swap demonstrations), neither condition succeeds and the table says so.")
        return "\n\n".join([tab, test_tab, fig.markdown(), words])
