"""Grammar-constrained FAST decoding: only token sequences that decode to exactly H x D coefficients.

A FAST chunk is a string of H*D characters (one per quantised DCT coefficient). Tokens are byte
strings: their UTF-8 text for a character-level BPE, the raw bytes for a byte-level BPE (the
public FAST tokenizer is byte-level, so one token may end in the middle of a 2-byte character
and a per-token character count would not add up). The grammar therefore tracks the UTF-8 state
`(characters completed, continuation bytes pending)` and allows a token only when the bytes stay
valid UTF-8 (overlong and surrogate lead bytes excluded, so every accepted sequence decodes
strictly) and the state can still end at exactly `(H*D, 0)` — after exactly `k` more free tokens
and the forced steering run when a window is still ahead (forced tokens count toward the budget).
Tokens that add no bytes (special tokens) are never allowed.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

P = 4  # pending continuation bytes: 0..3
State = tuple[int, int]


def _lead(byte: int) -> int:
    """Continuation bytes a lead byte announces; -1 if it may not start a character here."""
    if byte < 0x80:
        return 0
    if 0xC2 <= byte <= 0xDF:
        return 1
    if 0xE1 <= byte <= 0xEC or 0xEE <= byte <= 0xEF:  # E0/ED need second-byte rules: excluded
        return 2
    if 0xF1 <= byte <= 0xF3:  # F0/F4 likewise
        return 3
    return -1


def transitions(token_bytes: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """valid, delta, pout, each [P, V]: feeding token t in pending state p is valid, completes
    delta[p, t] characters and leaves pout[p, t] continuation bytes pending."""
    v = len(token_bytes)
    valid = np.zeros((P, v), dtype=bool)
    delta = np.zeros((P, v), dtype=np.int64)
    pout = np.zeros((P, v), dtype=np.int64)
    for t, bs in enumerate(token_bytes):
        if not bs:
            continue
        for p0 in range(P):
            p, n, ok = p0, 0, True
            for byte in bs:
                if p > 0:
                    if byte & 0xC0 != 0x80:
                        ok = False
                        break
                    p -= 1
                    n += p == 0
                else:
                    need = _lead(byte)
                    if need < 0:
                        ok = False
                        break
                    p = need
                    n += need == 0
            valid[p0, t], delta[p0, t], pout[p0, t] = ok, n, p
    return valid, delta, pout


class FastGrammar:
    """Which FAST tokens may come next so that the chunk ends at exactly `n_coeff` characters."""

    def __init__(self, token_bytes: Sequence[bytes], n_coeff: int) -> None:
        if n_coeff < 1 or not token_bytes:
            raise ValueError("need tokens and a positive n_coeff")
        self.n_coeff = int(n_coeff)
        self.token_bytes = [bytes(b) for b in token_bytes]
        self.valid, self.delta, self.pout = transitions(self.token_bytes)
        # character-level view for callers that want it (tokens that are whole characters)
        whole = self.valid[0] & (self.pout[0] == 0) & ~self.valid[1:].any(0)
        self.counts = np.where(whole, self.delta[0], 0)
        self._moves = self._group()
        self.reach, self.min_tokens = self._reach()
        if not self.reach[0, 0]:
            raise ValueError(f"no token sequence decodes to exactly {n_coeff} coefficients")
        self._window = lru_cache(maxsize=256)(self._window_uncached)
        self._mask = lru_cache(maxsize=4096)(self._mask_uncached)

    @classmethod
    def from_counts(cls, counts: np.ndarray, n_coeff: int) -> FastGrammar:
        """Character-additive tokens: token t decodes to `counts[t]` ASCII characters."""
        return cls([b"a" * int(c) for c in np.asarray(counts)], n_coeff)

    def _group(self) -> list[list[tuple[int, int]]]:
        """Distinct (delta, pout) moves available from each pending state."""
        out = []
        for p in range(P):
            ok = self.valid[p]
            out.append(sorted({(int(d), int(q)) for d, q in zip(self.delta[p, ok], self.pout[p, ok])}))
        return out

    def _back(self, target: np.ndarray) -> np.ndarray:
        """One token back: states from which some single token reaches `target` [N+1, P]."""
        n = self.n_coeff
        out = np.zeros_like(target)
        for p in range(P):
            for d, q in self._moves[p]:
                if d <= n:
                    out[: n + 1 - d, p] |= target[d:, q]
        return out

    def _reach(self) -> tuple[np.ndarray, np.ndarray]:
        """reach[c, p]: (N, 0) reachable from (c, p); min_tokens[c, p]: fewest tokens to get there."""
        n = self.n_coeff
        big = np.iinfo(np.int64).max // 4
        best = np.full((n + 1, P), big, dtype=np.int64)
        best[n, 0] = 0
        frontier = np.zeros((n + 1, P), dtype=bool)
        frontier[n, 0] = True
        steps = 0
        while frontier.any() and steps < 8 * (n + 1):
            steps += 1
            prev = self._back(frontier) & (best == big)
            best[prev] = steps
            frontier = prev
        reach = best < big
        return reach, best

    def step(self, state: State, token: int) -> State | None:
        """The state after `token`, or None if it breaks the grammar."""
        c, p = state
        if not self.valid[p, token]:
            return None
        c2 = c + int(self.delta[p, token])
        return (c2, int(self.pout[p, token])) if c2 <= self.n_coeff else None

    def _window_uncached(self, forced: tuple[int, ...], k: int) -> np.ndarray:
        """G[c, p]: from (c, p), exactly k free tokens, then `forced`, then anything, end at (N, 0)."""
        n = self.n_coeff
        g = np.zeros((n + 1, P), dtype=bool)
        for c in range(n + 1):
            for p in range(P):
                s: State | None = (c, p)
                for t in forced:
                    s = self.step(s, t)
                    if s is None:
                        break
                g[c, p] = s is not None and bool(self.reach[s])
        for _ in range(k):
            g = self._back(g)
        return g

    def allowed(self, state: State, forced_ahead: Sequence[int] = (), free_before_window: int = 0,
                steps_left: int | None = None) -> tuple[np.ndarray, bool]:
        """Mask over FAST ids for the next free token, and whether the end marker may come now.

        forced_ahead: the forced steering tokens still to come (after `free_before_window` more
            free tokens following this one). steps_left: tokens that may follow this one
            (forced ones and the end marker included)."""
        m = self.mask(state, tuple(int(t) for t in forced_ahead), int(free_before_window), steps_left)
        return m.ok, m.end_ok

    def mask(self, state: State, forced_ahead: tuple[int, ...] = (), free_before_window: int = 0,
             steps_left: int | None = None) -> Mask:
        """`allowed` as a Mask (with the allowed ids listed). Masks are cached per (state, forced_ahead,
        free_before_window): a chunk's states recur from chunk to chunk, so a decode mostly looks them up."""
        base, need, need_max = self._mask(state, forced_ahead, free_before_window)
        if steps_left is None or forced_ahead or steps_left >= need_max:
            return base
        ok = base.ok & (need <= steps_left)  # near max_len: too few steps left for some tokens
        return Mask(ok, np.flatnonzero(ok), base.end_ok)

    def _mask_uncached(self, state: State, forced: tuple[int, ...], k: int) -> tuple[Mask, np.ndarray, int]:
        """The mask without the steps_left bound, the fewest steps each token needs after it, and their max."""
        c, p = state
        end_ok = (c, p) == (self.n_coeff, 0) and not forced
        target = self._window(forced, k) if forced else self.reach
        c2 = c + self.delta[p]
        fits = self.valid[p] & (c2 <= self.n_coeff)
        idx = np.minimum(c2, self.n_coeff)
        ok = fits & target[idx, self.pout[p]]
        need = self.min_tokens[idx, self.pout[p]] + 1
        ids = np.flatnonzero(ok)
        for a in (ok, need, ids):
            a.flags.writeable = False  # shared through the cache
        return Mask(ok, ids, end_ok), need, int(need[ids].max()) if ids.size else 0


@dataclass(frozen=True)
class Mask:
    """Which FAST ids may come next (`ok`, and the same as a sorted id list `ids`), and whether the
    end marker may come now."""

    ok: np.ndarray
    ids: np.ndarray
    end_ok: bool
