"""The user study (Table 2), with seven simulated users in place of the seven people.

`drawer` (banana into the open drawer, then close it) and `sponge_swap` (three plates, two
sponges, three moves), each autonomously and steered, on the same seeds (trial i of both
conditions is seed base + i: the design is paired by seed). Steered trial i is steered by user
i mod 7 (`users.population`): the oracle presses keys at 0.5 m/s a press in short bursts toward
where the task's hint says a person would steer, and lets the policy act the rest of the time;
w = 4, b = 0. Success and stage progress come from the sim's detectors; completion time is sim
time from the start to success. Tests: McNemar (success) and Wilcoxon signed-rank (progress)
paired by seed, the signed-rank test over users of each user's steered minus autonomous score on
that user's seeds (the paper's analysis unit), Mann-Whitney U for completion times, and the
paper's rank-sum beside, labelled as its.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import metrics, protocol, stats
from .base import Experiment, Figure, by, error_bars, fmt, pair, table, write_csv
from .trials import NO_USER, Trial, control
from .users import RANGES, USER_SEED, USERS, population

TASKS = ("drawer", "sponge_swap")
SPEED, W = 0.5, 4
PAPER = {
    ("drawer", "autonomous"): (0.100, 74.0), ("drawer", "steered"): (0.725, 42.0),
    ("sponge_swap", "autonomous"): (0.167, None), ("sponge_swap", "steered"): (0.938, 133.8),
}
"""Table 2: (success rate — for the swap, stage progress — and median completion time in s)."""
PAPER_P = {"drawer": "success p = 0.003, time p = 0.020", "sponge_swap": "progress p < 0.001"}
PAPER_MAX_STEPS = {"drawer": 800, "sponge_swap": 3600}
"""The paper's time-outs: the drawer's 800 timesteps, the swap's four minutes (3,600 steps at 15 Hz)."""
PAPER_LIMITS = ("the drawer 800 timesteps (yet its autonomous median completion, 74 s, is longer than 800 steps at "
                "15 Hz, 53 s: its timesteps are not our 15 Hz control steps), the swap four minutes")


def score(r: dict[str, Any]) -> float:
    """What Table 2 compares: success (drawer) or stage progress (swap); a missing progress is a broken record."""
    if r["task"] == "drawer":
        return float(r["success"])
    if r.get("progress") is None:
        raise metrics.RecordError(f"{r['key']}: no stage progress in the sim's verdict")
    return float(r["progress"])


def usage(rs: list[dict[str, Any]]) -> dict[str, stats.Estimate]:
    """How much of the steered work was the user's: tokens forced, time a key was held, actions from steered chunks."""
    out = {}
    for name, fn in (("tokens", metrics.token_fraction), ("keys", metrics.key_fraction), ("steps", metrics.steered_step_fraction)):
        values, _ = metrics.known([fn(r) for r in rs])
        out[name] = stats.bootstrap(values)
    return out


class UserStudyExperiment(Experiment):
    name = "user-study"
    title = "User study with seven simulated users (Table 2)"
    paper_ref = "Table 2"
    cell = "per task and condition (steered trials dealt to 7 simulated users in turn)"
    default_trials = 7
    paper_trials = 40  # the drawer's 72.5 % and 10.0 % are fortieths
    default_seed_base = 40_000
    tasks = TASKS
    paper_limits = PAPER_MAX_STEPS

    def protocol(self) -> dict[str, Any]:
        return {"w": W, "magnitude": SPEED, "users": [u.plan(SPEED) for u in population()], "user_seed": USER_SEED}

    def trials(self) -> list[Trial]:
        users = population()
        out = []
        for task in TASKS:
            for condition in ("autonomous", "steered"):
                steered = condition == "steered"
                for i in range(self.n):
                    seed, user = self.seed_base + i, users[i % USERS]
                    out.append(Trial(key=f"{task}/{condition}/s{seed}", task=task, seed=seed, max_steps=self.limit(task),
                                     control=control(steered, 0, W), user=user.plan(SPEED) if steered else {"user": NO_USER},
                                     tags={"task": task, "condition": condition, "user": user.id if steered else None}))
        return out

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        groups = by(records, "task", "condition")
        rows, tests, fig_rows, per_user = [], [], [], []
        for task in TASKS:
            auto, steer = groups.get((task, "autonomous"), []), groups.get((task, "steered"), [])
            for condition, rs in (("autonomous", auto), ("steered", steer)):
                if not rs:
                    continue
                s = stats.rate([r["success"] for r in rs])
                prog = stats.bootstrap([score(r) for r in rs]) if task == "sponge_swap" else None
                times = stats.bootstrap([r["sim_s"] for r in rs if r["success"]], "median")
                use = usage(rs)
                paper = PAPER[(task, condition)]
                rows.append([task, condition, len(rs), s.cell(pct=True), prog.cell(pct=True) if prog else "–", times.cell(1),
                             use["tokens"].cell(pct=True), use["keys"].cell(pct=True), use["steps"].cell(pct=True),
                             f"{paper[0]:.1%}", f"{paper[1]:.1f}" if paper[1] else "–"])
                fig_rows.append([task, condition, "success", *s.row()])
                if prog:
                    fig_rows.append([task, condition, "progress", *prog.row()])
                fig_rows.append([task, condition, "median_completion_s", *times.row()])
            if auto and steer:
                tests.append(self._tests(task, auto, steer))
                per_user += self._per_user(task, auto, steer)
        tab = table(["task", "condition", "trials", "success [95 % CI] (n)", "stage progress", "median completion (s, sim; successes)",
                     "tokens forced / decoded", "time a key was held", "actions from steered chunks",
                     "paper success / progress", "paper median (s)"], rows)
        test_tab = table(["task", "score", "paired by seed", "per user (signed-rank over users)", "completion time",
                          "the paper's rank-sum on our trials (score; time)", "the paper"], tests)
        user_tab = table(["user", "reaction (s)", "wrong keys", "burst (s)", "expected speed (m/s)", "task", "steered trials",
                          "steered score", "autonomous, same seeds", "tokens forced", "key held"], per_user)
        fig = Figure(out / "user_study.png", "success (drawer) or stage progress (swap) per condition with 95 % intervals, "
                     "and completion times of the successful trials (sim seconds)")
        fig.data(["task", "condition", "metric", "value", "low", "high", "n"], fig_rows)
        write_csv(out / "user_study_users.csv", ["user", "reaction_s", "error_rate", "burst_s", "expected_speed", "task", "n",
                                                 "steered_score", "autonomous_score", "tokens_forced", "key_held"], per_user)
        self._draw(fig, groups)
        return "\n\n".join([tab, "**Tests** (two-sided; words follow the tests, p < 0.05):", test_tab, self._words(groups),
                            "**Per user** (each user's steered trials and the autonomous trials on the same seeds; data "
                            "`user_study_users.csv`):", user_tab, fig.markdown(), self._differ(records)])

    def _tests(self, task: str, auto: list[dict[str, Any]], steer: list[dict[str, Any]]) -> list[str]:
        pairs = pair(auto, steer, "seed")
        a, b = [score(x) for x, _ in pairs], [score(y) for _, y in pairs]
        paired = stats.mcnemar([bool(x) for x in a], [bool(y) for y in b]) if task == "drawer" else stats.signed_rank(a, b)
        users = self._user_differences(auto, steer)
        by_user = stats.signed_rank([0.0] * len(users), users)
        ta, tb = [r["sim_s"] for r in auto if r["success"]], [r["sim_s"] for r in steer if r["success"]]
        times = stats.mann_whitney(ta, tb)
        paper = f"{stats.paper_rank_sum(a, b).cell()}; {stats.paper_rank_sum(ta, tb).cell() if ta and tb else '–'}"
        return [task, "success" if task == "drawer" else "stage progress", paired.cell(), by_user.cell(), times.cell(), paper, PAPER_P[task]]

    @staticmethod
    def _user_differences(auto: list[dict[str, Any]], steer: list[dict[str, Any]]) -> list[float]:
        """Per user: mean steered score − mean autonomous score on that user's seeds."""
        out = []
        for (user,), rs in by(steer, "user").items():
            pairs = pair(rs, auto, "seed")
            if pairs:
                out.append(float(np.mean([score(s) for s, _ in pairs]) - np.mean([score(a) for _, a in pairs])))
        return out

    def _per_user(self, task: str, auto: list[dict[str, Any]], steer: list[dict[str, Any]]) -> list[list[Any]]:
        users = {u.id: u for u in population()}
        rows = []
        for (uid,), rs in by(steer, "user").items():
            u = users.get(uid)
            pairs = pair(rs, auto, "seed")
            use = usage(rs)
            rows.append([uid, *(fmt(getattr(u, k), 2) if u else "–" for k in RANGES), task, len(rs),
                         fmt(float(np.mean([score(s) for s in rs])), pct=True),
                         fmt(float(np.mean([score(a) for _, a in pairs])), pct=True) if pairs else "–",
                         fmt(use["tokens"].value, pct=True), fmt(use["keys"].value, pct=True)])
        return rows

    def _words(self, groups: dict[tuple, list[dict[str, Any]]]) -> str:
        parts = []
        for task in TASKS:
            auto, steer = groups.get((task, "autonomous"), []), groups.get((task, "steered"), [])
            if not (auto and steer):
                continue
            pairs = pair(auto, steer, "seed")
            a, b = [score(x) for x, _ in pairs], [score(y) for _, y in pairs]
            t = stats.mcnemar([bool(x) for x in a], [bool(y) for y in b]) if task == "drawer" else stats.signed_rank(a, b)
            what = "success" if task == "drawer" else "stage progress"
            ea, eb = stats.bootstrap(a), stats.bootstrap(b)
            if t.significant:
                verb = "raises" if eb.value > ea.value else "lowers"
                parts.append(f"{task}: steering {verb} {what} ({ea.cell(pct=True)} → {eb.cell(pct=True)}, {t.cell()})")
            else:
                parts.append(f"{task}: no difference in {what} is shown ({ea.cell(pct=True)} → {eb.cell(pct=True)}, {t.cell()})")
        return "**In words.** " + "; ".join(parts) + "." if parts else ""

    def _draw(self, fig: Figure, groups: dict[tuple, list[dict[str, Any]]]) -> None:
        keys = [(t, c) for t in TASKS for c in ("autonomous", "steered") if groups.get((t, c))]
        with fig as plt:
            f, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
            x = np.arange(len(keys))
            error_bars(a, list(x), [stats.bootstrap([score(r) for r in groups[k]]) for k in keys], "ours", "o")
            a.scatter([i + 0.15 for i in x], [PAPER[k][0] for k in keys], marker="s", label="paper")
            a.set_xticks(x, [f"{t}\n{c}" for t, c in keys], fontsize=7)
            a.set_ylim(-0.02, 1.05)
            a.set_ylabel("success (drawer) / progress (swap)")
            a.legend(fontsize=7)
            for i, k in enumerate(keys):
                ts = [r["sim_s"] for r in groups[k] if r["success"]]
                b.scatter(np.full(len(ts), i), ts)
            b.set_xticks(x, [f"{t}\n{c}" for t, c in keys], fontsize=7)
            b.set_ylabel("completion time (s, sim)")

    def _differ(self, records: list[dict[str, Any]]) -> str:
        ranges = ", ".join(f"{k} {lo:g}–{hi:g}" for k, (lo, hi) in RANGES.items())
        return protocol.where_we_differ([
            f"**Users.** Seven simulated users, not people: each is the oracle with its own settings drawn once from "
            f"{ranges} (seed {USER_SEED}; the per-user table lists them). The task's hint knows the plan (and, for the "
            "swap, remembers the start arrangement, as the paper's users did). Grasps and releases are the policy's, as "
            "in the paper: the six keys only move the tool. No practice trials. `user-sensitivity` varies reaction time "
            "and error rate.",
            "**Steered or teleoperated.** The table gives the tokens forced of those decoded, the time a key was held, and "
            "the actions that came from steered chunks: a task solved with keys held most of the time was teleoperated, "
            "not steered.",
            *protocol.common(records, self.n, "40 drawer trials a condition; the swap's not stated", PAPER_LIMITS)])
