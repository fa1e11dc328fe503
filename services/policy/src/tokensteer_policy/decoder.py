"""The decode loop: model state only; every position's token comes from a chain of token rules.

Action-token positions i in [b, b+w) (counted after the fixed prefix such as `Action: `) are
steered by a steering rule (`steering.py`: the paper's fixed window by default); every other
position is sampled from the model under the grammar constraint (`rules.py`). Known tokens (start
tokens, the forced prefix, a forced steering run) are fed in one forward pass.

`_Row` is the loop of one decode; `decode` runs one row against its own model state, and a
batched decode (`batch.py`) runs many rows, each its own `_Row` and chain, against one batched
model state.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal, Sequence

import numpy as np
import torch

from tokensteer_proto.messages import SteeringRule

from .grammar import FastGrammar
from .model import ActionTokenModel, Vocab
from .result import END_FAST_ID, TEXT_FAST_ID, DecodeResult
from .rules import GREEDY, Candidates, Sampling, make_chain
from .steering import TokenCoefficients, steering_rule

__all__ = ["END_FAST_ID", "GREEDY", "TEXT_FAST_ID", "DecodeRequest", "DecodeResult", "Sampling", "decode"]


@dataclass(frozen=True)
class DecodeRequest:
    """One decode's arguments (those of `decode` after the model): what a batched decode gets per row."""

    observation: Any
    steering_ids: Sequence[int] = ()
    """FAST ids of the steering tokens (positions [b, b+w) are steered toward them)."""
    b: int = 0
    w: int = 0
    sampling: Sampling = GREEDY
    max_len: int = 256
    """Most tokens in the action span (end marker included)."""
    constraint: FastGrammar | None = None
    force_prefix: bool | None = None
    """Feed the fixed prefix instead of sampling it (default: True when constrained)."""
    top_k: int = 5
    keep_logits: bool = False
    rule: SteeringRule | None = None
    """The steering rule (default: the paper's fixed window, forced)."""
    coefficients: TokenCoefficients | None = None
    """The FAST tokens' DCT coefficients, which the soft and adaptive rules compare."""

    def __post_init__(self) -> None:
        if self.b < 0 or self.w < 0 or self.max_len < 1:
            raise ValueError("b, w must be >= 0 and max_len >= 1")
        object.__setattr__(self, "steering_ids", tuple(int(t) for t in self.steering_ids))


class Pending(Exception):
    """A rule asked for logits that need a model pass the batch has not run yet (the row waits)."""


class _Feed:
    """The model side of one decode: one prefill, then known tokens queue up and go to the model in
    one pass when logits are asked for. `rows[s]` are the logits that predict position s (s = 0 is
    the first prefix token). With `state` None the row lives in a batch: logits it lacks raise
    `Pending`, and the batch feeds `due()` and hands the output to `fed()`."""

    def __init__(self, model: ActionTokenModel, state: Any, last: torch.Tensor) -> None:
        self.model = model
        self.state = state
        self.passes = 1
        self.rows: dict[int, torch.Tensor] = {}
        self.pending: list[int] = list(model.vocab.start_ids)
        self.first = -len(self.pending)  # position of pending[0]
        if not self.pending:
            self.rows[0] = last[-1] if last.dim() > 1 else last
        self._index: dict[torch.device, torch.Tensor] = {}

    def push(self, pos: int, token: int) -> None:
        if not self.pending:
            self.first = pos
        self.pending.append(token)

    def due(self, upto: int | None = None) -> list[int]:
        """The pending tokens the next pass feeds (only those whose rows are below position `upto`, if given)."""
        return self.pending if upto is None else self.pending[: max(0, upto - 1 - self.first)]

    def fed(self, out: torch.Tensor) -> None:
        """The model's rows `out` [n, V] for the first n pending tokens, just fed in one pass."""
        n = out.shape[0]
        for j in range(n):
            self.rows[self.first + j + 1] = out[j]
        self.pending = self.pending[n:]
        self.first += n
        self.passes += 1

    def flush(self, upto: int | None = None) -> None:
        """Feed the pending tokens (only those whose rows are below position `upto`, if given) in one pass."""
        feed = self.due(upto)
        if feed:
            self.fed(self.model.extend(self.state, feed))

    def logits(self, pos: int) -> torch.Tensor:
        if pos not in self.rows:
            if self.state is None:
                raise Pending(pos)
            self.flush()
        return self.rows[pos]

    def has(self, n: int) -> bool:
        """The logits of positions 0..n-1 are all there."""
        return all(s in self.rows for s in range(n))

    def complete(self, n: int) -> dict[int, torch.Tensor]:
        """Rows for positions 0..n-1, feeding what they still need (the decode is over: nothing follows)."""
        if not self.has(n):
            self.flush(upto=n)
        return self.rows

    def action_index(self, device: torch.device) -> torch.Tensor:
        """The model ids of the FAST range, on `device`."""
        if device not in self._index:
            self._index[device] = torch.as_tensor(self.model.vocab.fast_text_ids).to(device)
        return self._index[device]


class _Row:
    """One decode in progress: its own chain of rules (`make_chain`, the one place steering is
    decided) and the tokens so far. `advance` decides positions until the span ends or a position
    needs logits its feed has not computed (a batch's row then waits for the next pass)."""

    def __init__(self, vocab: Vocab, req: DecodeRequest) -> None:
        self.vocab, self.req = vocab, req
        force_prefix = req.constraint is not None if req.force_prefix is None else req.force_prefix
        self.steer = steering_rule(vocab, req.steering_ids, req.b, req.w, req.rule, req.coefficients)
        self.chain = make_chain(vocab, self.steer if self.steer.width else None, req.sampling, req.constraint,
                                force_prefix, req.max_len)
        self.n_prefix = len(vocab.prefix_ids)
        self.seq: list[int] = []
        self.forced: list[bool] = []
        self.masks: dict[int, np.ndarray] = {}  # position -> ids the constraint allowed
        self.step_ms: list[float] = []
        self.stop: Literal["end", "max_len", "dead_end"] = "max_len"
        self.done = False
        self.feed: _Feed | None = None
        self.t0 = self.prefill_ms = 0.0
        self._ts: float | None = None  # when the position being decided was first tried

    def start(self, feed: _Feed, t0: float, prefill_ms: float) -> None:
        """The prefill is done (`feed` holds its logits); `t0` is when the decode began."""
        self.feed, self.t0, self.prefill_ms = feed, t0, prefill_ms

    def advance(self) -> bool:
        """Decide positions until the decode ends (True) or one needs a model pass first (False)."""
        vocab, chain, feed = self.vocab, self.chain, self.feed
        while not self.done:
            pos = len(self.seq)
            if pos >= self.n_prefix + self.req.max_len:
                self.done = True
                break
            if self._ts is None:
                self._ts = time.perf_counter()
            a = pos - self.n_prefix
            tok = chain.force(a)
            was_forced = tok is not None and a >= 0
            if tok is None:  # the rules look at the model's logits (fed only if one of them reads them)
                try:
                    cand = chain.pick(a, Candidates(feed, pos, vocab))
                except Pending:
                    return False
                if cand.token is None:
                    self.stop, self.done = "dead_end", True
                    break
                tok, was_forced = cand.token, cand.forced
                if cand.allowed is not None:
                    self.masks[pos] = cand.allowed
            chain.accept(a, tok)
            feed.push(pos, tok)
            self.seq.append(tok)
            self.forced.append(was_forced)
            self.step_ms.append((time.perf_counter() - self._ts) * 1e3)
            self._ts = None
            if tok == vocab.end_id:
                self.stop, self.done = "end", True
        return True

    @property
    def completion(self) -> int | None:
        """Once the decode is done: the positions whose logits the result needs now (all of them with
        `keep_logits`, or when the span did not end); None: the rest are fed only if the statistics
        ask, after the chunk is out (and None while the decode goes on)."""
        return len(self.seq) if self.done and (self.req.keep_logits or self.stop != "end") else None

    def result(self) -> DecodeResult:
        total_ms = (time.perf_counter() - self.t0) * 1e3
        start, width = self.steer.window()
        return _result(self.vocab, self.seq, self.forced, self.masks, self.feed, self.stop, start, width,
                       self.steer.config if width else None, self.prefill_ms, total_ms, self.step_ms,
                       self.req.top_k, self.req.keep_logits)


def decode(
    model: ActionTokenModel,
    observation: Any,
    steering_ids: Sequence[int] = (),
    b: int = 0,
    w: int = 0,
    sampling: Sampling = Sampling(),
    max_len: int = 256,
    constraint: FastGrammar | None = None,
    force_prefix: bool | None = None,
    top_k: int = 5,
    keep_logits: bool = False,
    rule: SteeringRule | None = None,
    coefficients: TokenCoefficients | None = None,
) -> DecodeResult:
    """Decode one action span with positions [b, b+w) steered toward `steering_ids` (FAST ids) by
    `rule` (default: the paper's fixed window, forced).

    `max_len` bounds the action span (end marker included). `constraint` (a FastGrammar over the
    model's FAST ids) masks free tokens so the span decodes to exactly its H*D coefficients.
    `force_prefix` (default: True when constrained) feeds the fixed prefix instead of sampling it.
    `coefficients` (the FAST tokens' DCT coefficients) is what the soft and adaptive rules compare.
    Many observations at once: `batch.decode_batch` (same result per row).
    """
    return decode_request(model, DecodeRequest(observation, steering_ids, b, w, sampling, max_len, constraint,
                                               force_prefix, top_k, keep_logits, rule, coefficients))


def decode_request(model: ActionTokenModel, req: DecodeRequest) -> DecodeResult:
    """`decode` of one request, alone (what `batch.decode_batch` gives for its row)."""
    row = _Row(model.vocab, req)
    t0 = time.perf_counter()
    feed = _Feed(model, *model.prefill(req.observation))
    row.start(feed, t0, (time.perf_counter() - t0) * 1e3)
    row.advance()
    if row.completion is not None:  # else the rows still missing are fed when the statistics ask
        feed.complete(row.completion)
    return row.result()


def _result(vocab: Vocab, seq: list[int], forced: list[bool], masks: dict[int, np.ndarray], feed: _Feed, stop: str,
            start: int, width: int, rule: SteeringRule | None, prefill_ms: float, total_ms: float,
            step_ms: list[float], top_k: int, keep_logits: bool) -> DecodeResult:
    n_pre = min(len(vocab.prefix_ids), len(seq))
    prefix, span = seq[:n_pre], seq[n_pre:]
    prefix_ok = prefix == list(vocab.prefix_ids) and (stop != "end" or n_pre == len(vocab.prefix_ids))
    fast = np.array([vocab.to_fast(t) for t in span], dtype=np.int64)
    other = fast < 0
    fast[other] = np.where(np.array(span, dtype=np.int64)[other] == vocab.end_id, END_FAST_ID, TEXT_FAST_ID)
    return DecodeResult(
        prefix_ids=prefix,
        text_ids=span,
        fast_ids=fast,
        forced=np.array(forced[n_pre:], dtype=bool),
        window_start=start,
        window_width=width,
        rule=rule,
        stop=stop,
        prefix_ok=prefix_ok,
        prefill_ms=prefill_ms,
        per_token_ms=(total_ms - prefill_ms) / max(1, len(seq)),
        total_ms=total_ms,
        step_ms=step_ms,
        forward_passes=feed.passes,
        logits=[feed.rows[s] for s in range(len(seq))] if keep_logits else None,
        allowed={p - n_pre: m for p, m in masks.items() if p >= n_pre},
        top_k=top_k,
        _feed=feed,
    )
