"""Grammar-constrained FAST decoding: only token sequences that decode to exactly H x D coefficients.

Each FAST token decodes to a known number of DCT coefficients (`counts[t]`, one per character
of its string). Given the coefficients still to produce, a token is allowed when what remains
after it can still be completed exactly — with exactly `k` more free tokens first when a forced
steering window is still ahead (its tokens count toward the budget too). Tokens that decode to
nothing are never allowed (they could loop forever). The exact-completion tables are small
dynamic programmes over coefficient counts (0..H*D), computed once per constraint and cached.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


class FastGrammar:
    """Which FAST tokens may come next so that the chunk ends at exactly `n_coeff` coefficients."""

    def __init__(self, counts: np.ndarray, n_coeff: int) -> None:
        counts = np.asarray(counts, dtype=np.int64)
        if counts.ndim != 1 or counts.size == 0 or counts.min() < 0:
            raise ValueError("counts must be a non-empty 1-D array of non-negative ints")
        if n_coeff < 1:
            raise ValueError("n_coeff must be positive")
        self.counts = counts
        self.n_coeff = int(n_coeff)
        self._usable = counts >= 1
        self._sizes = sorted({int(c) for c in counts[self._usable] if c <= n_coeff})
        if not self._sizes:
            raise ValueError("no FAST token decodes to between 1 and n_coeff coefficients")
        n = self.n_coeff
        reach = np.zeros(n + 1, dtype=bool)  # reach[r]: r coefficients can be made by >= 0 tokens
        reach[0] = True
        min_tok = np.full(n + 1, np.iinfo(np.int64).max // 2, dtype=np.int64)
        min_tok[0] = 0
        for r in range(1, n + 1):
            for c in self._sizes:
                if c > r:
                    break
                if reach[r - c]:
                    reach[r] = True
                    min_tok[r] = min(min_tok[r], min_tok[r - c] + 1)
        self.reach = reach
        self.min_tokens = min_tok
        if not reach[n]:
            raise ValueError(f"no token sequence decodes to exactly {n} coefficients")
        self._feasible = lru_cache(maxsize=512)(self._feasible_uncached)

    def _exact(self, k: int) -> np.ndarray:
        """exact[x]: x coefficients can be made by exactly k tokens."""
        cur = np.zeros(self.n_coeff + 1, dtype=bool)
        cur[0] = True
        for _ in range(k):
            nxt = np.zeros_like(cur)
            for c in self._sizes:
                nxt[c:] |= cur[: self.n_coeff + 1 - c]
            cur = nxt
        return cur

    def _feasible_uncached(self, k: int) -> np.ndarray:
        """feasible[r]: r = (exactly k tokens) + (any number of tokens)."""
        if k == 0:
            return self.reach
        ex = self._exact(k)
        out = np.zeros(self.n_coeff + 1, dtype=bool)
        for x in np.flatnonzero(ex):
            out[x:] |= self.reach[: self.n_coeff + 1 - x]
        return out

    def allowed(self, remaining: int, free_before_window: int = 0, steps_left: int | None = None) -> tuple[np.ndarray, bool]:
        """Mask over FAST ids for the next free token, and whether the end marker is allowed.

        remaining: coefficients still to produce by free tokens (H*D minus those already
            produced minus those the forced window still to come will produce).
        free_before_window: free tokens that must still follow this one before the window.
        steps_left: tokens that may still follow this one (max length), end marker included.
        """
        if remaining < 0:
            return np.zeros(self.counts.size, dtype=bool), False
        end_ok = remaining == 0 and free_before_window == 0
        after = remaining - self.counts
        ok = self._usable & (after >= 0)
        feas = self._feasible(int(free_before_window))
        idx = np.clip(after, 0, self.n_coeff)
        ok &= feas[idx]
        if steps_left is not None and free_before_window == 0:
            ok &= self.min_tokens[idx] + 1 <= steps_left
        return ok, end_ok
