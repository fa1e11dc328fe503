"""The policy service's batching across episodes: which inference queries decode together, and when.

Every query is a row of one `BatchDecoder` (each row its own steering, window, rule, sampling and
stop: the reply is the one a decode alone gives). A query that arrives while rows are decoding joins
the running batch at the next pass; one that finds the batch idle waits up to `window_s` for others
(they share one prefill), or less once `max_rows` wait. The deadlines hold per episode: at most
`max_rows` rows share a pass (the rest wait their turn, oldest first), an episode has at most one
decode in flight (a newer observation of it supersedes the older, which its sim has given up on),
and a query that waited `max_wait_s` for a row is dropped undecoded, as the unbatched service drops
one that waited behind a slow decode. A requester asking for many episodes at once thus costs the
others at most `max_rows` rows of a pass, never a queue they wait behind.
"""

from __future__ import annotations

import time
from typing import Callable, Hashable

from .batch import BatchDecoder
from .decoder import DecodeRequest, DecodeResult
from .model import ActionTokenModel


class InferBatch:
    """Decodes of many episodes sharing the model's passes (`add`, then `step` when `wait_s()` is 0)."""

    def __init__(self, model: ActionTokenModel, window_s: float, max_rows: int, max_wait_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if window_s < 0 or max_rows < 1 or (max_wait_s is not None and max_wait_s <= 0):
            raise ValueError("window_s must be >= 0, max_rows >= 1 and max_wait_s > 0 (or None)")
        self.model = model
        self.window_s, self.max_rows, self.max_wait_s = window_s, max_rows, max_wait_s
        self._clock = clock
        self._decoder = BatchDecoder(model, max_rows=max_rows)
        self._arrived: dict[Hashable, float] = {}
        self._episode: dict[Hashable, str] = {}
        self._of_episode: dict[str, Hashable] = {}

    def __len__(self) -> int:
        """Decodes running or waiting."""
        return len(self._decoder)

    @property
    def running(self) -> int:
        """Rows in the pass now."""
        return self._decoder.running

    def add(self, key: Hashable, request: DecodeRequest, episode: str, arrived: float | None = None) -> Hashable | None:
        """Queue the decode of `episode`'s newest observation (a bad request raises here and changes
        nothing); returns the key of the episode's older decode it supersedes (dropped), if any."""
        self._decoder.add(request, key)
        old = self._of_episode.get(episode)
        if old is not None:
            self._forget(old)
            self._decoder.cancel(old)
        self._arrived[key] = self._clock() if arrived is None else arrived
        self._episode[key], self._of_episode[episode] = episode, key
        return old

    def wait_s(self) -> float | None:
        """Seconds until `step` is due: 0 now, None when nothing waits or runs."""
        if self._decoder.running:
            return 0.0
        waiting = self._decoder.waiting
        if not waiting:
            return None
        if len(waiting) >= self.max_rows:
            return 0.0
        return max(0.0, self._arrived[waiting[0]] + self.window_s - self._clock())

    def stale(self) -> list[Hashable]:
        """Drop the waiting decodes that waited longer than `max_wait_s` for a row; their keys."""
        if self.max_wait_s is None:
            return []
        now = self._clock()
        old = [k for k in self._decoder.waiting if now - self._arrived[k] > self.max_wait_s]
        for k in old:
            self._decoder.cancel(k)
            self._forget(k)
        return old

    def step(self) -> list[tuple[Hashable, DecodeResult]]:
        """One pass: admit waiting rows (up to `max_rows` in all), decode one position of every
        running row; the decodes that ended."""
        done = self._decoder.step()
        for key, _ in done:
            self._forget(key)
        return done

    def clear(self) -> list[Hashable]:
        """Drop every decode (e.g. after a failed pass); their keys."""
        keys = list(self._arrived)
        self._decoder = BatchDecoder(self.model, max_rows=self.max_rows)  # a failed pass may have left its state half-made
        self._arrived.clear()
        self._episode.clear()
        self._of_episode.clear()
        return keys

    def _forget(self, key: Hashable) -> None:
        self._arrived.pop(key, None)
        episode = self._episode.pop(key, None)
        if episode is not None and self._of_episode.get(episode) == key:
            del self._of_episode[episode]
