"""The interface the steering decoder needs from an autoregressive action-token model."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np
import torch


@dataclass(frozen=True)
class Vocab:
    """Where the action tokens live in a model's vocabulary."""

    size: int
    """Width of the logits (the model's full vocabulary)."""
    fast_text_ids: np.ndarray
    """`fast_text_ids[t]` is the model's id of FAST token t (len = FAST vocabulary)."""
    end_id: int
    """The end-of-action marker (`|`)."""
    prefix_ids: tuple[int, ...] = ()
    """Fixed text that opens every action span (`Action: `); window indices count after it."""
    start_ids: tuple[int, ...] = ()
    """Tokens fed causally right after the prefill, before the prefix (BOS in LeRobot's training layout)."""
    _to_fast: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        ids = np.asarray(self.fast_text_ids, dtype=np.int64)
        if ids.ndim != 1 or ids.size == 0 or ids.min() < 0 or ids.max() >= self.size:
            raise ValueError(f"fast_text_ids must be a non-empty 1-D array of ids in [0, {self.size})")
        if np.unique(ids).size != ids.size:
            raise ValueError("fast_text_ids must be distinct")
        special = {self.end_id, *self.prefix_ids, *self.start_ids}
        if any(not 0 <= i < self.size for i in special) or special & set(ids.tolist()):
            raise ValueError("end, prefix and start ids must be in the vocabulary and outside the action range")
        to_fast = np.full(self.size, -1, dtype=np.int64)
        to_fast[ids] = np.arange(ids.size)
        object.__setattr__(self, "fast_text_ids", ids)
        object.__setattr__(self, "_to_fast", to_fast)

    @property
    def fast_size(self) -> int:
        return int(self.fast_text_ids.size)

    def to_text(self, fast_ids: Sequence[int]) -> list[int]:
        """FAST ids -> the model's ids. Raises IndexError for an id outside the FAST vocabulary."""
        out = []
        for t in fast_ids:
            if not 0 <= int(t) < self.fast_size:
                raise IndexError(f"FAST id {t} outside [0, {self.fast_size})")
            out.append(int(self.fast_text_ids[int(t)]))
        return out

    def to_fast(self, text_id: int) -> int:
        """The model's id -> FAST id, or -1 when it is not an action token."""
        return int(self._to_fast[text_id]) if 0 <= text_id < self.size else -1


class ActionTokenModel(Protocol):
    """An autoregressive model over a vocabulary that contains FAST action tokens."""

    vocab: Vocab
    """Token layout (action range, end marker, fixed prefix, start tokens)."""

    def prefill(self, observation: Any) -> tuple[Any, torch.Tensor]:
        """Encode the observation (images, prompt) once. Returns a decoding state (e.g. a KV
        cache) and the logits `[V]` at the last prefill position (they predict the first token
        after the prefill)."""
        ...

    def extend(self, state: Any, token_ids: Sequence[int]) -> torch.Tensor:
        """Append one or several known tokens to `state` in ONE forward pass (causal among
        themselves). Returns logits `[len(token_ids), V]`: row j predicts the token after
        `token_ids[j]`, so the last row predicts the next token."""
        ...


class BatchedActionTokenModel(ActionTokenModel, Protocol):
    """An `ActionTokenModel` that also runs many decodes' passes at once (`batch.py`). A batched
    state holds B rows; row i's logits must equal those the single-row calls give (float tolerance)."""

    def prefill_batch(self, observations: Sequence[Any]) -> tuple[Any, torch.Tensor]:
        """Encode B observations in one pass. Returns the batched state and the logits `[B, V]` at
        each row's last prefill position."""
        ...

    def extend_batch(self, state: Any, runs: Sequence[Sequence[int]]) -> list[torch.Tensor]:
        """Append `runs[i]` (any length, empty included) to row i, all rows in ONE pass. Returns
        `[len(runs[i]), V]` per row, as `extend` would for that row alone."""
        ...

    def select(self, state: Any, rows: Sequence[int]) -> Any:
        """The state of `rows` only, in that order (finished rows leave the batch)."""
        ...

    def concat(self, first: Any, second: Any) -> Any:
        """One state holding the rows of `first`, then those of `second` (rows join a running batch)."""
        ...

    def row(self, state: Any, i: int) -> Any:
        """Row i as a single-row state that `extend` accepts (it may share memory with `state`, which
        the batch never changes in place)."""
        ...
