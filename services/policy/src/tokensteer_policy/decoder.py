"""The Token Steering decoding rule, independent of the model.

Action-token positions i in [b, b+w) (counted after the fixed prefix such as `Action: `) are
forced to the steering tokens z~_i; every other position is sampled from the model. Known
tokens (start tokens, the forced prefix, a steering run) are fed in one forward pass.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np
import torch

from .grammar import FastGrammar
from .model import ActionTokenModel

END_FAST_ID = -1
"""Trace id of the end-of-action marker (FAST ids are >= 0)."""
TEXT_FAST_ID = -2
"""Trace id of any non-action token inside the action span (only possible unconstrained)."""


@dataclass(frozen=True)
class Sampling:
    """How free tokens are chosen."""

    mode: Literal["greedy", "sample"] = "greedy"
    temperature: float = 1.0
    top_p: float = 1.0
    seed: int | None = None
    first: int | None = None
    """With mode "sample": sample only the first `first` action-span positions, greedy after
    (None: every position). Sampling the chunk's first, lowest-frequency tokens picks a mode of a
    multi-modal policy; greedy afterwards keeps the rest of the chunk its most likely completion."""
    chunks: int | None = None
    """With mode "sample": sample only an episode's first `chunks` chunks, greedy after (None: all)."""

    def __post_init__(self) -> None:
        if self.mode not in ("greedy", "sample"):
            raise ValueError(f"sampling mode must be greedy or sample, got {self.mode!r}")
        if not self.temperature > 0 or not 0 < self.top_p <= 1:
            raise ValueError("temperature must be > 0 and top_p in (0, 1]")
        if self.first is not None and self.first < 0:
            raise ValueError("first must be >= 0 (or None for every position)")
        if self.chunks is not None and self.chunks < 1:
            raise ValueError("chunks must be >= 1 (or None for every chunk)")

    def for_chunk(self, index: int) -> "Sampling":
        """The rule for an episode's `index`-th chunk (greedy past `chunks`)."""
        return GREEDY if self.chunks is not None and index >= self.chunks else self

    def at(self, position: int) -> "Sampling":
        """The rule for action-span `position` (greedy past `first`)."""
        if self.mode == "sample" and self.first is not None and position >= self.first:
            return GREEDY
        return self


GREEDY = Sampling()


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
    window_start: int
    window_width: int
    """The window actually forced (shorter than asked when the steering tokens ran out)."""
    stop: Literal["end", "max_len", "dead_end"]
    prefix_ok: bool
    prefill_ms: float
    per_token_ms: float
    total_ms: float
    step_ms: list[float] = field(default_factory=list)
    forward_passes: int = 0
    logits: list[torch.Tensor] | None = None
    """With `keep_logits`: the logits that predicted each position, prefix first."""
    span_rows: torch.Tensor | None = field(default=None, repr=False)
    """[n, V] the logits that predicted each span position (statistics are computed from them lazily)."""
    allowed: dict[int, np.ndarray] = field(default_factory=dict, repr=False)
    """Span position -> the ids the constraint allowed there."""
    action_idx: torch.Tensor | None = field(default=None, repr=False)
    top_k: int = 5
    _stats: tuple[np.ndarray, ...] | None = field(default=None, repr=False)

    def _computed(self) -> tuple[np.ndarray, ...]:
        """(entropy_action, entropy_full, masked_mass, top_ids, top_probs), computed once, after the
        decode, so that statistics never delay the chunk."""
        if self._stats is None:
            n = len(self.text_ids)
            if n == 0 or self.span_rows is None:
                z = np.zeros(0)
                self._stats = (z, z, z, np.zeros((0, self.top_k), np.int64), np.zeros((0, self.top_k)))
            else:
                ent_a, ent_f, tops, topp, probs = _stats(self.span_rows, self.action_idx, self.top_k)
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


def _choose(logits: torch.Tensor, sampling: Sampling, gen: torch.Generator | None) -> int:
    """Pick the next id from the whole vocabulary."""
    if sampling.mode == "greedy":
        return int(torch.argmax(logits))
    probs = torch.softmax(logits.detach().double().cpu() / sampling.temperature, dim=-1)  # the generator is on the CPU
    if sampling.top_p < 1.0:
        probs = torch.from_numpy(_top_p(probs.numpy(), sampling.top_p))
    return int(torch.multinomial(probs, 1, generator=gen))


def _top_p(probs: np.ndarray, top_p: float) -> np.ndarray:
    order = np.argsort(-probs, kind="stable")
    sp = probs[order]
    keep = np.cumsum(sp) - sp < top_p
    keep[0] = True
    out = np.zeros_like(probs)
    out[order[keep]] = sp[keep]
    return out / out.sum()


def _choose_allowed(act: np.ndarray, ok: np.ndarray, sampling: Sampling, rng: np.random.Generator) -> int:
    """Pick a FAST id among `ok` from the action-range logits `act` (renormalised over `ok`)."""
    idx = np.flatnonzero(ok)
    if sampling.mode == "greedy":
        return int(idx[np.argmax(act[idx])])
    z = act[idx].astype(np.float64) / sampling.temperature
    p = np.exp(z - z.max())
    p /= p.sum()
    if sampling.top_p < 1.0:
        p = _top_p(p, sampling.top_p)
    return int(idx[rng.choice(idx.size, p=p)])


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
) -> DecodeResult:
    """Decode one action span with positions [b, b+w) forced to `steering_ids` (FAST ids).

    `max_len` bounds the action span (end marker included). `constraint` (a FastGrammar over the
    model's FAST ids) masks free tokens so the span decodes to exactly its H*D coefficients.
    `force_prefix` (default: True when constrained) feeds the fixed prefix instead of sampling it.
    """
    if b < 0 or w < 0 or max_len < 1:
        raise ValueError("b, w must be >= 0 and max_len >= 1")
    vocab = model.vocab
    if constraint is not None and len(constraint.token_bytes) != vocab.fast_size:
        raise ValueError(f"constraint covers {len(constraint.token_bytes)} FAST ids, the model has {vocab.fast_size}")
    force_prefix = constraint is not None if force_prefix is None else force_prefix
    steer = vocab.to_text(steering_ids)
    w_eff = max(0, min(w, len(steer) - b)) if w > 0 else 0
    b_eff = b if w_eff > 0 else 0
    forced_fast = [int(t) for t in steering_ids[b_eff : b_eff + w_eff]]
    gstate = (0, 0)  # grammar state: (coefficients completed, UTF-8 bytes pending)
    seed = sampling.seed if sampling.seed is not None else int(time.time_ns() % 2**62)
    gen = torch.Generator().manual_seed(seed) if sampling.mode == "sample" else None
    rng = np.random.default_rng(seed)
    action_idx = torch.as_tensor(vocab.fast_text_ids)
    action_idx_dev: dict[torch.device, torch.Tensor] = {}

    t0 = time.perf_counter()
    state, last = model.prefill(observation)
    prefill_ms = (time.perf_counter() - t0) * 1e3
    passes = 1

    n_prefix = len(vocab.prefix_ids)
    # rows[s]: logits predicting generated position s (s = 0 is the first prefix token)
    rows: dict[int, torch.Tensor] = {}
    pending: list[int] = list(vocab.start_ids)
    pending_first = -len(pending)  # generated position of pending[0]
    if not pending:
        rows[0] = last[-1] if last.dim() > 1 else last
    seq: list[int] = []
    kinds: list[str] = []
    masks: dict[int, np.ndarray] = {}  # generated position -> allowed ids (constrained free steps)
    step_ms: list[float] = []
    stop: Literal["end", "max_len", "dead_end"] = "max_len"
    broken = False  # a forced token the grammar cannot accept (the chunk will be invalid)
    total_len = n_prefix + max_len

    def flush() -> None:
        nonlocal pending, pending_first, passes
        if not pending:
            return
        out = model.extend(state, pending)
        passes += 1
        for j in range(out.shape[0]):
            rows[pending_first + j + 1] = out[j]
        pending = []

    pos = 0
    while pos < total_len:
        ts = time.perf_counter()
        a = pos - n_prefix  # action-span index
        forced_tok: int | None = None
        if a < 0 and force_prefix:
            forced_tok = vocab.prefix_ids[pos]
        elif a >= 0 and b_eff <= a < b_eff + w_eff:
            forced_tok = steer[a]
        if forced_tok is not None:
            if not pending:
                pending_first = pos
            pending.append(forced_tok)
            seq.append(forced_tok)
            kinds.append("prefix" if a < 0 else "forced")
            if a >= 0 and constraint is not None and not broken:
                nxt = constraint.step(gstate, forced_fast[a - b_eff])
                broken = nxt is None
                gstate = nxt if nxt is not None else gstate
            pos += 1
            step_ms.append((time.perf_counter() - ts) * 1e3)
            continue
        flush()
        logits = rows[pos]
        if constraint is not None and a >= 0 and broken:
            stop = "dead_end"
            break
        if constraint is not None and a >= 0:
            ahead = forced_fast[max(0, a - b_eff + 1):] if a < b_eff + w_eff else []
            k_before = max(0, b_eff - a - 1) if ahead else 0
            steps_left = max_len - a - 1
            ok, end_ok = constraint.allowed(gstate, ahead, k_before, steps_left)
            if end_ok:  # exactly H*D reached: only the end marker (no token adds zero coefficients)
                tok = vocab.end_id
                masks[pos] = np.array([vocab.end_id])
            elif ok.any():
                dev = logits.device
                if dev not in action_idx_dev:
                    action_idx_dev[dev] = action_idx.to(dev)
                act = logits.index_select(0, action_idx_dev[dev]).float().cpu().numpy()
                tok = int(vocab.fast_text_ids[_choose_allowed(act, ok, sampling.at(a), rng)])
                masks[pos] = vocab.fast_text_ids[ok]
            else:
                stop = "dead_end"
                break
        else:
            tok = _choose(logits, sampling.at(a), gen)  # prefix positions (a < 0) keep the rule
        seq.append(tok)
        kinds.append("prefix" if a < 0 else "free")
        step_ms.append((time.perf_counter() - ts) * 1e3)
        pos += 1
        if tok == vocab.end_id and (a >= 0 or not force_prefix):
            stop = "end"
            break
        if a >= 0 and constraint is not None and tok != vocab.end_id and not broken:
            nxt = constraint.step(gstate, vocab.to_fast(tok))
            broken = nxt is None
            gstate = nxt if nxt is not None else gstate
        pending_first = pos - 1
        pending = [tok]
    if any(s not in rows for s in range(len(seq))):
        flush()
    total_ms = (time.perf_counter() - t0) * 1e3

    n_pre = min(n_prefix, len(seq))
    prefix = seq[:n_pre]
    span = seq[n_pre:]
    prefix_ok = prefix == list(vocab.prefix_ids) and (stop != "end" or n_pre == n_prefix)
    n = len(span)
    fast = np.array(
        [END_FAST_ID if t == vocab.end_id else (vocab.to_fast(t) if vocab.to_fast(t) >= 0 else TEXT_FAST_ID) for t in span],
        dtype=np.int64,
    )
    n_steps = max(1, len(seq))
    return DecodeResult(
        prefix_ids=prefix,
        text_ids=span,
        fast_ids=fast,
        forced=np.array([k == "forced" for k in kinds[n_pre:]], dtype=bool),
        window_start=b_eff,
        window_width=w_eff,
        stop=stop,
        prefix_ok=prefix_ok,
        prefill_ms=prefill_ms,
        per_token_ms=(total_ms - prefill_ms) / n_steps,
        total_ms=total_ms,
        step_ms=step_ms,
        forward_passes=passes,
        logits=[rows[s] for s in range(len(seq))] if keep_logits else None,
        span_rows=torch.stack([rows[n_pre + i] for i in range(n)]) if n else None,
        allowed={p - n_pre: m for p, m in masks.items() if p >= n_pre},
        action_idx=action_idx,
        top_k=top_k,
    )
