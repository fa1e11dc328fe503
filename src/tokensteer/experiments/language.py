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

from .base import Experiment, Figure, by, fmt, rate, table
from .steering import POLICY_NOTE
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
    default_max_steps = 300

    def trials(self) -> list[Trial]:
        out = []
        for condition in ("autonomous", "steered"):
            steered = condition == "steered"
            for ins in INSTRUCTIONS:
                for i in range(self.n):
                    seed = self.seed_base + i
                    out.append(Trial(key=f"{condition}/{_short(ins).replace(' ', '_')}/s{seed}", task="language_blocks",
                                     seed=seed, instruction=ins, max_steps=self.max_steps,
                                     control=control(steered, 0, 2), user=oracle_user(SPEED) if steered else {"user": NO_USER},
                                     tags={"condition": condition, "instruction": ins}))
        return out

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        groups = by(records, "instruction", "condition")
        rows, bars = [], []
        for ins in INSTRUCTIONS:
            auto, steer = groups.get((ins, "autonomous"), []), groups.get((ins, "steered"), [])
            if not auto and not steer:
                continue
            frac = [r["tokens_forced"] / r["tokens_total"] for r in steer if r["tokens_total"]]
            a, s = rate([r["success"] for r in auto]), rate([r["success"] for r in steer])
            paper = PAPER.get(ins)
            rows.append([_short(ins), len(auto), fmt(a, pct=True), len(steer), fmt(s, pct=True),
                         fmt(float(np.mean(frac)) if frac else None, pct=True),
                         fmt(rate([r.get("picked") == r.get("target") for r in steer]), pct=True),
                         f"{paper[0]:.0%} → {paper[1]:.0%}, < 25 %" if paper else "not reported"])
            bars.append((_short(ins), a, s, float(np.mean(frac)) if frac else np.nan))
        tab = table(["instruction", "autonomous trials", "autonomous success", "steered trials", "steered success",
                     "tokens steered", "named block picked (steered)", "paper (success, tokens steered)"], rows)
        fig = Figure(out / "language.png", "(a) an example steered trial's tool path; (b) success before / after steering; "
                     "(c) fraction of the trajectory's action tokens that were steered")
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
            b.bar(x - 0.2, [v[1] or 0 for v in bars], 0.4, label="autonomous")
            b.bar(x + 0.2, [v[2] or 0 for v in bars], 0.4, label="steered")
            b.set_xticks(x, [v[0] for v in bars], rotation=20, fontsize=7)
            b.set_ylim(0, 1.05)
            b.legend(fontsize=7)
            c.bar(x, [v[3] for v in bars])
            c.axhline(0.25, ls="--", color="grey")
            c.set_xticks(x, [v[0] for v in bars], rotation=20, fontsize=7)
            c.set_ylabel("steered token fraction")
        words = ("**Where we differ.** The paper's π0-FAST picked the wrong object every time for two instructions "
                 "(green cube, blue rectangular block) and steering fixed both (0 % → 100 %) with fewer than a quarter "
                 "of the tokens steered. Our small policy fails language following differently — it often does not "
                 "complete any pick — so steering toward the right block helps only where the policy can still grasp "
                 "and place what it is steered to. The operator here is the task's hint (tool heading to a wrong block, "
                 "judged from the last third of a second of motion) driving the oracle user, not a person. " + POLICY_NOTE)
        return "\n\n".join([tab, fig.markdown(), words])
