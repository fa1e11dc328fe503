"""Entropy after steering (Fig. 3 and the appendix's token-diversity figure).

Twenty `scattered_blocks` scenes × four directions, "pick up the block", w = 2, b = 0, 1 m/s:
the first chunk of each episode is decoded with the same two steering tokens per direction (the
arm starts at the same pose), and the policy's decode trace gives the tokens it generated after
them and, per position, the entropy of its own distribution over the action tokens
(`DecodeTrace.entropy_action`, before the grammar mask).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .base import Experiment, Figure, fmt, table
from .steering import DIRECTIONS, POLICY_NOTE
from .trials import Trial, control, steer_script

W = 2


class EntropyExperiment(Experiment):
    name = "entropy"
    title = "Entropy after steering (Fig. 3)"
    paper_ref = "Fig. 3, appendix Fig."
    cell = "scenes per direction"
    default_trials = 20
    paper_trials = 20
    default_seed_base = 20_000
    default_max_steps = 1
    """One control step: the first chunk is all this experiment looks at."""

    def trials(self) -> list[Trial]:
        return [Trial(key=f"{d}/s{self.seed_base + i}", task="scattered_blocks", seed=self.seed_base + i,
                      max_steps=self.max_steps, control=control(True, 0, W), user=steer_script(d, 1.0, 1.0),
                      tags={"direction": d, "scene": i}, keep_traces=1)
                for d in DIRECTIONS for i in range(self.n)]

    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        firsts = [(r, r["traces"][0]) for r in records if r.get("traces")]
        firsts = [(r, t) for r, t in firsts if sum(t["forced"]) > 0]
        if not firsts:
            return "No steered first chunk was recorded."
        longest = max(len(t["ids"]) for _, t in firsts)
        ent = np.full((len(firsts), longest), np.nan)
        ids = np.full((len(firsts), longest), np.nan)
        for i, (_, t) in enumerate(firsts):
            ent[i, : len(t["entropy_action"])] = t["entropy_action"]
            ids[i, : len(t["ids"])] = t["ids"]
        free = ent[:, W:]  # positions after the window (the end marker included)
        counts = np.sum(np.isfinite(free), axis=0)
        mean = np.nanmean(np.where(counts[None, :] > 0, free, 0.0), axis=0) if free.size else np.zeros(0)
        rows = []
        for j in range(min(free.shape[1], 12)):
            col = free[:, j][np.isfinite(free[:, j])]
            if col.size:
                rows.append([W + j + 1, col.size, fmt(float(col.mean())), fmt(float(col.std())),
                             fmt(float(np.percentile(col, 10))), fmt(float(np.percentile(col, 90)))])
        tab = table(["token position (1 = first)", "chunks", "entropy mean (nats)", "sd", "p10", "p90"], rows)
        distinct = {d: len({tuple(t["ids"]) for r, t in firsts if r["tags"]["direction"] == d}) for d in DIRECTIONS}
        per_dir = {d: sum(1 for r, _ in firsts if r["tags"]["direction"] == d) for d in DIRECTIONS}
        div = table(["direction", "scenes", "distinct token sequences after the same steering prefix"],
                    [[d, per_dir[d], distinct[d]] for d in DIRECTIONS])
        fig = Figure(out / "entropy.png", "(a) the first chunk's FAST ids (rows: scene × direction; the first "
                     f"{W} columns are the forced steering tokens); (b) per-position entropy after the window: mean, 10–90 % band")
        with fig as plt:
            f, (a, b) = plt.subplots(1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": [1.3, 1]})
            shown = np.ma.masked_invalid(np.where(ids < 0, np.nan, ids))
            a.imshow(shown, aspect="auto", interpolation="nearest", cmap="viridis")
            a.axvline(W - 0.5, color="white", lw=1)
            for k in range(1, len(DIRECTIONS)):  # rows are grouped by direction
                a.axhline(sum(per_dir[d] for d in DIRECTIONS[:k]) - 0.5, color="white", lw=1)
            a.set_xlabel("action-token position")
            a.set_ylabel(" / ".join(DIRECTIONS) + " (scenes)")
            xs = np.arange(W + 1, W + 1 + free.shape[1])
            lo = [np.nanpercentile(free[:, j], 10) if counts[j] else np.nan for j in range(free.shape[1])]
            hi = [np.nanpercentile(free[:, j], 90) if counts[j] else np.nan for j in range(free.shape[1])]
            keep = counts >= max(3, len(firsts) // 4)
            b.fill_between(xs[keep], np.array(lo)[keep], np.array(hi)[keep], alpha=0.3)
            b.plot(xs[keep], mean[keep], "o-")
            b.set_xlabel("action-token position (after the window)")
            b.set_ylabel("entropy (nats)")
        first = mean[0] if mean.size else None
        later = float(np.nanmax(mean[1:][keep[1:]])) if mean.size > 1 and keep[1:].any() else None
        words = (f"**Where we differ.** The paper: the entropy of the token right after the two injected ones is "
                 f"small, rises over the next tokens, and falls late in the chunk, and the sequences stay diverse. Here "
                 f"the first free token's mean entropy is {fmt(first)} nats and the highest later mean is {fmt(later)} "
                 f"nats; distinct continuations per direction: {', '.join(f'{d} {distinct[d]}/{per_dir[d]}' for d in DIRECTIONS)}. "
                 "Entropy is over the policy's own distribution on the action tokens (the grammar mask is applied after). "
                 + POLICY_NOTE)
        return "\n\n".join([tab, div, fig.markdown(), words])
