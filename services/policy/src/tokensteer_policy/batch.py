"""Batched Token Steering decoding: many decodes share each model pass, each with its own rules.

Iteration-level batching in the shape of vLLM's scheduler (the Orca paper): rows join the running
batch between passes (`BatchDecoder.add`; the newcomers' prefill is one batched pass, their state is
appended to the batch's) and leave it as soon as they end (their rows are dropped from the batch's
state, so a finished row stops costing work). Every row is a `decoder._Row` with its own chain of
rules (`rules.make_chain`: its steering ids, window, steering rule, sampling and seed, grammar state,
max_len and stop); the batch only decides when the model runs. A row's result is the one `decode`
gives for the same request: the same passes over the same tokens, padded (right-padding with each
row's own position ids and masks, `lerobot_batch.py`), so its tokens are identical under greedy
decoding and its logits equal within float tolerance (`tests/test_batch.py`).
"""

from __future__ import annotations

import time
from typing import Any, Hashable, Iterable, Sequence

import torch

from .decoder import DecodeRequest, DecodeResult, _Feed, _Row
from .model import ActionTokenModel, BatchedActionTokenModel

__all__ = ["BatchDecoder", "Looped", "batched", "decode_batch"]


class Looped:
    """The batched calls of any `ActionTokenModel`, one row after another: the same results, no
    speed-up (for models without batched passes, such as the tests' fakes)."""

    def __init__(self, model: ActionTokenModel) -> None:
        self.model = model
        self.vocab = model.vocab

    def prefill(self, observation: Any) -> tuple[Any, torch.Tensor]:
        return self.model.prefill(observation)

    def extend(self, state: Any, token_ids: Sequence[int]) -> torch.Tensor:
        return self.model.extend(state, token_ids)

    def prefill_batch(self, observations: Sequence[Any]) -> tuple[list[Any], torch.Tensor]:
        states, lasts = [], []
        for obs in observations:
            state, last = self.model.prefill(obs)
            states.append(state)
            lasts.append(last[-1] if last.dim() > 1 else last)
        return states, torch.stack(lasts)

    def extend_batch(self, state: list[Any], runs: Sequence[Sequence[int]]) -> list[torch.Tensor]:
        return [self.model.extend(s, run) if len(run) else torch.zeros((0, self.vocab.size)) for s, run in zip(state, runs, strict=True)]

    def select(self, state: list[Any], rows: Sequence[int]) -> list[Any]:
        return [state[i] for i in rows]

    def concat(self, first: list[Any], second: list[Any]) -> list[Any]:
        return [*first, *second]

    def row(self, state: list[Any], i: int) -> Any:
        return state[i]


def batched(model: ActionTokenModel) -> BatchedActionTokenModel:
    """The model itself when it runs batched passes, else its `Looped` form."""
    return model if hasattr(model, "prefill_batch") else Looped(model)  # type: ignore[return-value]


class BatchDecoder:
    """Decodes that share model passes; rows join with `add` and come back from `step` as they end.

    `step()` admits the rows added since the last step (one batched prefill; at most `max_rows` in
    flight), runs one model pass for every row waiting on one (the rows' pending tokens: a forced run
    for some, one token for others), lets every row decide the positions it can, and hands back the
    rows that ended.
    """

    def __init__(self, model: ActionTokenModel, max_rows: int | None = None, min_join: int = 1) -> None:
        if max_rows is not None and max_rows < 1:
            raise ValueError("max_rows must be >= 1 (or None for no bound)")
        if min_join < 1:
            raise ValueError("min_join must be >= 1")
        self.model = batched(model)
        self.max_rows = max_rows
        self.min_join = min_join
        """Rows join a running batch only once this many wait (they share one prefill); with no row
        running, any waiting row starts."""
        self._state: Any = None
        self._rows: list[tuple[Hashable, _Row]] = []
        self._waiting: list[tuple[Hashable, _Row]] = []
        self._next = 0

    def add(self, request: DecodeRequest, key: Hashable | None = None) -> Hashable:
        """Queue a decode (its rules are built now: a bad request raises here and changes nothing);
        it joins at the next `step`. Returns its key (`key`, or a running number)."""
        if key is None:
            key, self._next = self._next, self._next + 1
        self._waiting.append((key, _Row(self.model.vocab, request)))
        return key

    def __len__(self) -> int:
        """Decodes in flight or waiting to join."""
        return len(self._rows) + len(self._waiting)

    @property
    def running(self) -> int:
        """Rows in the batch now."""
        return len(self._rows)

    @property
    def waiting(self) -> list[Hashable]:
        """The keys of the decodes added and not yet in the batch, oldest first."""
        return [key for key, _ in self._waiting]

    def cancel(self, key: Hashable) -> bool:
        """Drop a decode, waiting or running (its result never comes; the other rows are untouched);
        False when no decode has that key."""
        for i, (k, _) in enumerate(self._waiting):
            if k == key:
                del self._waiting[i]
                return True
        for i, (k, _) in enumerate(self._rows):
            if k == key:
                keep = [j for j in range(len(self._rows)) if j != i]
                self._rows = [self._rows[j] for j in keep]
                self._state = self.model.select(self._state, keep) if keep else None
                return True
        return False

    def step(self) -> list[tuple[Hashable, DecodeResult]]:
        """Admit the rows added since the last step (one batched prefill), run one model pass for every
        row waiting on one, and hand back the decodes that ended."""
        done: list[tuple[Hashable, DecodeResult]] = []
        room = self.max_rows is None or len(self._rows) < self.max_rows
        if self._waiting and room and (not self._rows or len(self._waiting) >= self.min_join):
            self._admit(done)
        if self._rows:
            runs = [row.feed.due(row.completion) for _, row in self._rows]
            outs = self.model.extend_batch(self._state, runs)
            for (_, row), run, out in zip(self._rows, runs, outs, strict=True):
                if run:
                    row.feed.fed(out)
            self._advance(0, done)
        return done

    def _admit(self, done: list[tuple[Hashable, DecodeResult]]) -> None:
        room = len(self._waiting) if self.max_rows is None else self.max_rows - len(self._rows)
        new, self._waiting = self._waiting[:room], self._waiting[room:]
        t0 = time.perf_counter()
        state, last = self.model.prefill_batch([row.req.observation for _, row in new])
        prefill_ms = (time.perf_counter() - t0) * 1e3
        for i, (_, row) in enumerate(new):
            row.start(_Feed(self.model, None, last[i]), t0, prefill_ms)
        first = len(self._rows)
        self._state = state if not self._rows else self.model.concat(self._state, state)
        self._rows += new
        self._advance(first, done)

    def _advance(self, first: int, done: list[tuple[Hashable, DecodeResult]]) -> None:
        """Let rows `first..` decide what they can; hand back and drop those that ended."""
        keep = list(range(first))
        for i in range(first, len(self._rows)):
            key, row = self._rows[i]
            if not row.done:
                row.advance()
            if not row.done or (row.completion is not None and not row.feed.has(row.completion)):
                keep.append(i)  # waits for a pass (or for the rows its result needs)
                continue
            if row.feed.pending:  # fed later, alone, only if the statistics ask
                row.feed.state, row.feed.model = self.model.row(self._state, i), self.model
            done.append((key, row.result()))
        if len(keep) < len(self._rows):
            self._rows = [self._rows[i] for i in keep]
            self._state = self.model.select(self._state, keep) if keep else None


def decode_batch(model: ActionTokenModel, requests: Iterable[DecodeRequest], max_rows: int | None = None) -> list[DecodeResult]:
    """Decode every request, sharing the model's passes; results in the requests' order, each the
    one `decode` gives for that request alone."""
    batch = BatchDecoder(model, max_rows)
    keys = [batch.add(r) for r in requests]
    out: dict[Hashable, DecodeResult] = {}
    while len(batch):
        out.update(batch.step())
    return [out[k] for k in keys]
