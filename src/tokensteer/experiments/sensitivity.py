"""How much the user study's steered result depends on the simulated user: reaction time × error rate.

The user study's tasks, steered (w = 4, 0.5 m/s a press), by one simulated user per grid cell
(`users.SENSITIVITY`: reaction 0.2 / 0.4 / 0.8 s × wrong keys 0 / 5 / 15 %, burst and speed at
their ranges' middles), every cell on the same seeds. A result that holds only for a quick and
faultless user says more about the user model than about steering.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from . import protocol, stats
from .base import Experiment, Figure, by, table
from .trials import Trial, control
from .user_study import PAPER_LIMITS, PAPER_MAX_STEPS, SPEED, TASKS, W, score, usage
from .users import SENSITIVITY, grid_user, middle


class UserSensitivityExperiment(Experiment):
    name = "user-sensitivity"
    title = "The user study's sensitivity to the simulated user (reaction time × error rate)"
    paper_ref = "Table 2 (no counterpart)"
    cell = "per task and grid cell"
    default_trials = 1
    paper_trials = 2
    """No paper count: two seeds a cell keep the nine cells × two tasks under the user study's own cost."""
    default_seed_base = 40_000
    """The user study's seeds: cell results pair with its autonomous trials."""
    tasks = TASKS
    paper_limits = PAPER_MAX_STEPS

    def protocol(self) -> dict[str, Any]:
        return {"w": W, "magnitude": SPEED, "grid": SENSITIVITY, "fixed": middle()}

    def trials(self) -> list[Trial]:
        out = []
        for task in TASKS:
            for reaction in SENSITIVITY["reaction_s"]:
                for errors in SENSITIVITY["error_rate"]:
                    user = grid_user(reaction, errors)
                    for i in range(self.n):
                        seed = self.seed_base + i
                        out.append(Trial(key=f"{task}/{user.id}/s{seed}", task=task, seed=seed, max_steps=self.limit(task),
                                         control=control(True, 0, W), user=user.plan(SPEED),
                                         tags={"task": task, "reaction_s": reaction, "error_rate": errors, "user": user.id}))
        return out

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        cells = by(records, "task", "reaction_s", "error_rate")
        parts, fig_rows = [], []
        errors = SENSITIVITY["error_rate"]
        for task in TASKS:
            rows = []
            for reaction in SENSITIVITY["reaction_s"]:
                row: list[Any] = [f"{reaction:g} s"]
                for e in errors:
                    rs = cells.get((task, reaction, e), [])
                    est = stats.bootstrap([score(r) for r in rs]) if task == "sponge_swap" else stats.rate([r["success"] for r in rs])
                    use = usage(rs)
                    row.append(f"{est.cell(pct=True)}; tokens {use['tokens'].cell(pct=True)}, keys {use['keys'].cell(pct=True)}")
                    fig_rows.append([task, reaction, e, *est.row(), use["tokens"].value, use["keys"].value])
                rows.append(row)
            rs = [r for r in records if r["task"] == task]
            trends = [stats.trend([r["tags"][k] for r in rs], [score(r) for r in rs]) for k in ("reaction_s", "error_rate")]
            what = "success" if task == "drawer" else "stage progress"
            parts.append(f"**{task}** — steered {what} [95 % CI] (n); tokens forced of those decoded; time a key was held. "
                         f"Trend of {what} on reaction time: {trends[0].cell()}; on the error rate: {trends[1].cell()}.\n\n"
                         + table(["reaction time \\ wrong keys", *(f"{e:.0%}" for e in errors)], rows))
        fig = Figure(out / "user_sensitivity.png", "steered score per reaction time and error rate (each task's own panel)")
        fig.data(["task", "reaction_s", "error_rate", "value", "low", "high", "n", "tokens_forced", "key_held"], fig_rows)
        with fig as plt:
            f, axes = plt.subplots(1, len(TASKS), figsize=(4.5 * len(TASKS), 3.4), squeeze=False)
            for ax, task in zip(axes[0], TASKS):
                grid = [[next((row[3] for row in fig_rows if row[:3] == [task, r, e]), float("nan")) for e in errors]
                        for r in SENSITIVITY["reaction_s"]]
                im = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis")
                ax.set_xticks(range(len(errors)), [f"{e:.0%}" for e in errors])
                ax.set_yticks(range(len(SENSITIVITY["reaction_s"])), [f"{r:g} s" for r in SENSITIVITY["reaction_s"]])
                ax.set_xlabel("wrong keys")
                ax.set_ylabel("reaction time")
                ax.set_title(task, fontsize=9)
                f.colorbar(im, ax=ax)
        differ = protocol.where_we_differ([
            "**No counterpart in the paper**: its seven people were not varied. Each cell is one simulated user "
            f"(burst {middle()['burst_s']:g} s, expected speed {middle()['expected_speed']:g} m/s).",
            *protocol.common(records, self.n, "–", PAPER_LIMITS)])
        return "\n\n".join([*parts, fig.markdown(), differ])
