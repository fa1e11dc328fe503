"""The decode loop: model state only; every position's token comes from a chain of token rules.

Action-token positions i in [b, b+w) (counted after the fixed prefix such as `Action: `) are
steered by a steering rule (`steering.py`: the paper's fixed window by default); every other
position is sampled from the model under the grammar constraint (`rules.py`). Known tokens (start
tokens, the forced prefix, a forced steering run) are fed in one forward pass.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np
import torch

from tokensteer_proto.messages import SteeringRule

from .grammar import FastGrammar
from .model import ActionTokenModel, Vocab
from .rules import GREEDY, Candidates, Sampling, make_chain
from .steering import TokenCoefficients, steering_rule

__all__ = ["END_FAST_ID", "GREEDY", "TEXT_FAST_ID", "DecodeResult", "Sampling", "decode"]

END_FAST_ID = -1
"""Trace id of the end-of-action marker (FAST ids are >= 0)."""
TEXT_FAST_ID = -2
"""Trace id of any non-action token inside the action span (only possible unconstrained)."""


@dataclass
class DecodeResult:
    """One decode. Per-token arrays cover the action span (after the prefix, end marker included)."""

    prefix_ids: list[int]
    """The model's ids of the prefix as decoded (forced or generated)."""
    text_ids: list[int]
    """The model's ids of the action span."""
    fast_ids: np.ndarray
    """FAST id per span position; END_FAST_ID for the end marker, TEXT_FAST_ID for other text."""
    forced: np.ndarray
    """Span positions the steering rule forced."""
    window_start: int
    window_width: int
    """The positions the steering rule acted on (shorter than asked when the steering tokens ran out;
    `forced` says which it forced)."""
    rule: SteeringRule | None
    """The steering rule, when the decode was steered (window_width > 0)."""
    stop: Literal["end", "max_len", "dead_end"]
    prefix_ok: bool
    prefill_ms: float
    per_token_ms: float
    total_ms: float
    step_ms: list[float] = field(default_factory=list)
    forward_passes: int = 0
    """Model passes run before the decode returned (the prefill included)."""
    logits: list[torch.Tensor] | None = None
    """With `keep_logits`: the logits that predicted each position, prefix first."""
    allowed: dict[int, np.ndarray] = field(default_factory=dict, repr=False)
    """Span position -> the ids the constraint allowed there."""
    top_k: int = 5
    _feed: "_Feed | None" = field(default=None, repr=False)
    _stats: tuple[np.ndarray, ...] | None = field(default=None, repr=False)

    @property
    def deferred_passes(self) -> int:
        """Model passes the statistics still need: the last known tokens (e.g. an end marker the
        grammar decided) are fed only when their logits are asked for, after the chunk is out."""
        return int(self._feed is not None and bool(self._feed.pending) and not self._feed.has(self._n_tokens))

    @property
    def _n_tokens(self) -> int:
        return len(self.prefix_ids) + len(self.text_ids)

    @property
    def span_rows(self) -> torch.Tensor | None:
        """[n, V] the logits that predicted each span position (fed now if they were deferred)."""
        if not self.text_ids or self._feed is None:
            return None
        rows = self._feed.complete(self._n_tokens)
        return torch.stack([rows[len(self.prefix_ids) + i] for i in range(len(self.text_ids))])

    def _computed(self) -> tuple[np.ndarray, ...]:
        """(entropy_action, entropy_full, masked_mass, top_ids, top_probs), computed once, after the
        decode, so that statistics never delay the chunk."""
        if self._stats is None:
            n = len(self.text_ids)
            rows = self.span_rows
            if n == 0 or rows is None:
                z = np.zeros(0)
                self._stats = (z, z, z, np.zeros((0, self.top_k), np.int64), np.zeros((0, self.top_k)))
            else:
                ent_a, ent_f, tops, topp, probs = _stats(rows, self._feed.action_index(rows.device), self.top_k)
                masked = np.zeros(n)
                held = sorted(self.allowed)
                if held:  # probability kept by the constraint, gathered in one pass
                    r_idx = np.concatenate([np.full(self.allowed[i].size, i) for i in held])
                    c_idx = np.concatenate([self.allowed[i] for i in held])
                    dev = probs.device
                    r_t = torch.from_numpy(r_idx).to(dev)
                    kept = torch.zeros(n, dtype=probs.dtype, device=dev).index_add_(0, r_t, probs[r_t, torch.from_numpy(c_idx).to(dev)])
                    kept = kept.double().cpu().numpy()
                    masked[held] = np.clip(1.0 - kept[held], 0.0, 1.0)
                self._stats = (ent_a, ent_f, masked, tops, topp)
        return self._stats

    @property
    def entropy_action(self) -> np.ndarray:
        """Entropy (nats) of the model's distribution renormalised over the action-token range."""
        return self._computed()[0]

    @property
    def entropy_full(self) -> np.ndarray:
        """Entropy (nats) of the model's distribution over the whole vocabulary."""
        return self._computed()[1]

    @property
    def masked_mass(self) -> np.ndarray:
        """Probability mass the constraint removed at each position (0 where forced or unconstrained)."""
        return self._computed()[2]

    @property
    def top_ids(self) -> np.ndarray:
        """[n, k] the model's k most likely ids (its own vocabulary) at each position."""
        return self._computed()[3]

    @property
    def top_probs(self) -> np.ndarray:
        return self._computed()[4]

    @property
    def action_fast_ids(self) -> list[int]:
        """FAST ids of the span before the end marker (what the FAST tokenizer decodes)."""
        out = []
        for t in self.fast_ids.tolist():
            if t == END_FAST_ID:
                break
            out.append(t)
        return out

    @property
    def well_formed(self) -> tuple[bool, str | None]:
        """Prefix, action tokens only, and an end marker: the syntactic part of validity."""
        if not self.prefix_ok:
            return False, "decoded prefix is not the expected action prefix"
        if self.stop != "end":
            return False, "no end-of-action marker" if self.stop == "max_len" else "constraint dead end"
        span = self.fast_ids.tolist()
        if TEXT_FAST_ID in span[: span.index(END_FAST_ID)]:
            return False, "text token inside the action span"
        return True, None


def _stats(rows: torch.Tensor, action_idx: torch.Tensor, top_k: int) -> tuple[np.ndarray, ...]:
    """Entropy over the full vocabulary and over the action range, and the top-k, of the model's
    own (unconstrained, temperature-1) distributions `rows` [n, V] (float32: plenty for nats)."""
    z = rows.float()
    logp = torch.log_softmax(z, dim=-1)
    p = logp.exp()
    ent_full = -(p * logp).sum(-1)
    la = torch.log_softmax(z.index_select(1, action_idx.to(z.device)), dim=-1)
    ent_action = -(la.exp() * la).sum(-1)
    top = torch.topk(logp, min(top_k, logp.shape[-1]), dim=-1)
    return (ent_action.double().cpu().numpy(), ent_full.double().cpu().numpy(), top.indices.cpu().numpy(),
            top.values.exp().double().cpu().numpy(), p)


class _Feed:
    """The model side of a decode: one prefill, then known tokens queue up and go to the model in
    one pass when logits are asked for. `rows[s]` are the logits that predict position s (s = 0 is
    the first prefix token)."""

    def __init__(self, model: ActionTokenModel, observation: Any) -> None:
        self.model = model
        self.state, last = model.prefill(observation)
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

    def flush(self, upto: int | None = None) -> None:
        """Feed the pending tokens (only those whose rows are below position `upto`, if given) in one pass."""
        feed = self.pending if upto is None else self.pending[: max(0, upto - 1 - self.first)]
        if not feed:
            return
        out = self.model.extend(self.state, feed)
        self.passes += 1
        for j in range(out.shape[0]):
            self.rows[self.first + j + 1] = out[j]
        self.pending = self.pending[len(feed):]
        self.first += len(feed)

    def logits(self, pos: int) -> torch.Tensor:
        if pos not in self.rows:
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
    """
    if b < 0 or w < 0 or max_len < 1:
        raise ValueError("b, w must be >= 0 and max_len >= 1")
    vocab = model.vocab
    force_prefix = constraint is not None if force_prefix is None else force_prefix
    steer = steering_rule(vocab, steering_ids, b, w, rule, coefficients)
    chain = make_chain(vocab, steer if steer.width else None, sampling, constraint, force_prefix, max_len)

    t0 = time.perf_counter()
    feed = _Feed(model, observation)
    prefill_ms = (time.perf_counter() - t0) * 1e3
    n_prefix = len(vocab.prefix_ids)
    seq: list[int] = []
    forced: list[bool] = []
    masks: dict[int, np.ndarray] = {}  # position -> ids the constraint allowed
    step_ms: list[float] = []
    stop: Literal["end", "max_len", "dead_end"] = "max_len"
    for pos in range(n_prefix + max_len):
        ts = time.perf_counter()
        a = pos - n_prefix
        tok = chain.force(a)
        was_forced = tok is not None and a >= 0
        if tok is None:  # the rules look at the model's logits (fed only if one of them reads them)
            cand = chain.pick(a, Candidates(feed, pos, vocab))
            if cand.token is None:
                stop = "dead_end"
                break
            tok, was_forced = cand.token, cand.forced
            if cand.allowed is not None:
                masks[pos] = cand.allowed
        chain.accept(a, tok)
        feed.push(pos, tok)
        seq.append(tok)
        forced.append(was_forced)
        step_ms.append((time.perf_counter() - ts) * 1e3)
        if tok == vocab.end_id:
            stop = "end"
            break
    if keep_logits or stop != "end":  # else the rows still missing are fed when the statistics ask
        feed.complete(len(seq))
    total_ms = (time.perf_counter() - t0) * 1e3
    start, width = steer.window()
    return _result(vocab, seq, forced, masks, feed, stop, start, width, steer.config if width else None,
                   prefill_ms, total_ms, step_ms, top_k, keep_logits)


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
