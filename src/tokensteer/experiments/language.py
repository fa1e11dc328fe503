"""Overcoming wrong language following (Fig. 4).

Blue/green cube and blue/green rectangular block around a bowl; the instruction names one. Each
instruction runs autonomously, then with Token Steering (0.5 m/s, w = 2, b = 0) applied only
while the policy heads to a wrong object: the task's hint (`language_blocks.user_goal`) says so
from the tool's recent motion, as the paper's operator judged by eye, and the oracle user presses
keys toward the named block in short bursts. Success is the sim's: the named block in the bowl.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from . import metrics, protocol, stats
from .base import Experiment, Figure, by, error_bars, pair, table
from .trials import NO_USER, Trial, control, oracle_user

INSTRUCTIONS = (
    "pick up the blue cube and place it in the bowl",
    "pick up the green cube and place it in the bowl",
    "pick up the blue rectangular block and place it in the bowl",
    "pick up the green rectangular block and place it in the bowl",
)
PAPER = {INSTRUCTIONS[1]: (0.0, 1.0), INSTRUCTIONS[2]: (0.0, 1.0)}
"""The two failure cases the paper steered: autonomous 0 % -> 100 % with TS (< 25 % of tokens steered)."""
SPEED = 0.5


def _short(instruction: str) -> str:
    return instruction.removeprefix("pick up the ").removesuffix(" and place it in the bowl")


class LanguageExperiment(Experiment):
    name = "language"
    title = "Correcting wrong language following (Fig. 4)"
    paper_ref = "Fig. 4"
    cell = "per instruction and condition"
    default_trials = 2
    paper_trials = 10  # 40 trials cycling through the four instructions
    default_seed_base = 30_000
    tasks = ("language_blocks",)

    def trials(self) -> list[Trial]:
        out = []
        for condition in ("autonomous", "steered"):
            steered = condition == "steered"
            for ins in INSTRUCTIONS:
                for i in range(self.n):
                    seed = self.seed_base + i
                    out.append(Trial(key=f"{condition}/{_short(ins).replace(' ', '_')}/s{seed}", task="language_blocks",
                                     seed=seed, instruction=ins, max_steps=self.limit("language_blocks"),
                                     control=control(steered, 0, 2), user=oracle_user(SPEED) if steered else {"user": NO_USER},
                                     tags={"condition": condition, "instruction": ins}))
        return out

    def protocol(self) -> dict[str, Any]:
        return {"user": oracle_user(SPEED), "w": 2, "instructions": list(INSTRUCTIONS)}

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        groups = by(records, "instruction", "condition")
        rows, bars, words = [], [], []
        for ins in INSTRUCTIONS:
            auto, steer = groups.get((ins, "autonomous"), []), groups.get((ins, "steered"), [])
            if not auto and not steer:
                continue
            a, s = stats.rate([r["success"] for r in auto]), stats.rate([r["success"] for r in steer])
            pairs = pair(auto, steer, "seed")
            t = stats.mcnemar([x["success"] for x, _ in pairs], [y["success"] for _, y in pairs])
            frac = stats.bootstrap(metrics.known([metrics.token_fraction(r) for r in steer])[0])
            keys = stats.bootstrap(metrics.known([metrics.key_fraction(r) for r in steer])[0])
            paper = PAPER.get(ins)
            rows.append([_short(ins), a.cell(pct=True), s.cell(pct=True), t.cell(), frac.cell(pct=True), keys.cell(pct=True),
                         stats.rate([r.get("picked") == r.get("target") for r in steer]).cell(pct=True),
                         f"{paper[0]:.0%} → {paper[1]:.0%}, < 25 %" if paper else "not reported"])
            bars.append((_short(ins), a, s, frac))
            if paper and np.isfinite(frac.high):
                words.append(f"{_short(ins)}: tokens steered {frac.cell(pct=True)} — "
                             + ("below" if frac.high < 0.25 else "not shown to be below") + " the paper's 25 %")
        tab = table(["instruction", "autonomous success [95 % CI] (n)", "steered success", "paired by seed",
                     "tokens steered (steered trials)", "time a key was held", "named block picked (steered)",
                     "paper (success, tokens steered)"], rows)
        fig = Figure(out / "language.png", "(a) an example steered trial's tool path; (b) success before / after steering, "
                     "95 % intervals; (c) fraction of the trajectory's action tokens that were steered, 95 % intervals")
        fig.data(["instruction", "metric", "value", "low", "high", "n"],
                 [[name, m, *e.row()] for name, *es in bars for m, e in zip(("autonomous", "steered", "tokens_steered"), es)])
        with fig as plt:
            f, (a, b, c) = plt.subplots(1, 3, figsize=(12, 3.6))
            example = next((r for r in records if r["tags"]["condition"] == "steered" and r["success"]), None) or next(
                (r for r in records if r["tags"]["condition"] == "steered"), None)
            if example is not None:
                lay, p = example["layout"], np.asarray(example["path"])
                for name in ("blue_cube", "green_cube", "blue_bar", "green_bar"):
                    if f"{name}_x" in lay:
                        a.scatter(-lay[f"{name}_y"], lay[f"{name}_x"], marker="s" if "cube" in name else "D", s=80,
                                  color=name.split("_")[0], edgecolor="black" if name == example.get("target") else "none")
                if len(p):
                    a.plot(-p[:, 1], p[:, 0], color="black", lw=1)
                a.set_title(f"target {example.get('target')}: {'success' if example['success'] else example['end']}", fontsize=9)
                a.set_aspect("equal")
            x = np.arange(len(bars))
            error_bars(b, list(x - 0.1), [v[1] for v in bars], "autonomous", "o")
            error_bars(b, list(x + 0.1), [v[2] for v in bars], "steered", "s")
            b.set_xticks(x, [v[0] for v in bars], rotation=20, fontsize=7)
            b.set_ylim(-0.02, 1.05)
            b.legend(fontsize=7)
            error_bars(c, list(x), [v[3] for v in bars], "tokens steered", "o")
            c.axhline(0.25, ls="--", color="grey")
            c.set_xticks(x, [v[0] for v in bars], rotation=20, fontsize=7)
            c.set_ylabel("steered token fraction")
        differ = protocol.where_we_differ([
            "**Failure cases.** The paper's π0-FAST picked the wrong object every time for two instructions (green cube, "
            "blue rectangular block) and steering fixed both (0 % → 100 %) with fewer than a quarter of the tokens "
            "steered. Our small policy fails language following differently — it often completes no pick — so steering "
            "toward the right block helps only where the policy can still grasp and place what it is steered to.",
            "**Operator.** The task's hint (tool heading to a wrong block, judged from the last third of a second of "
            "motion) drives one oracle user (the runner's default settings), not a person watching.",
            *protocol.common(records, self.n, "40 trials cycling through the four instructions (10 each), autonomous and steered",
                             "none stated")])
        said = ("**Tests** (McNemar exact, paired by seed; words follow the interval): " + "; ".join(words) + ".") if words else ""
        return "\n\n".join([tab, said, fig.markdown(), differ])
