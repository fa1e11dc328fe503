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

    def __post_init__(self) -> None:
        if self.mode not in ("greedy", "sample"):
            raise ValueError(f"sampling mode must be greedy or sample, got {self.mode!r}")
        if not self.temperature > 0 or not 0 < self.top_p <= 1:
            raise ValueError("temperature must be > 0 and top_p in (0, 1]")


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
    entropy_action: np.ndarray
    entropy_full: np.ndarray
    masked_mass: np.ndarray
    top_ids: np.ndarray
    """[n, k] the model's k most likely ids (its own vocabulary) at each position."""
    top_probs: np.ndarray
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


def _entropy(logp: torch.Tensor) -> float:
    p = logp.exp()
    return float(-(p * torch.where(p > 0, logp, torch.zeros_like(logp))).sum())


class _Stats:
    """Per-position statistics of the model's own (unconstrained, temperature 1) distribution."""

    def __init__(self, action_idx: torch.Tensor, top_k: int) -> None:
        self.action_idx = action_idx
        self.top_k = top_k

    def __call__(self, logits: torch.Tensor) -> tuple[float, float, list[int], list[float], torch.Tensor]:
        logp = torch.log_softmax(logits.double(), dim=-1)
        ent_full = _entropy(logp)
        ent_action = _entropy(torch.log_softmax(logp[self.action_idx], dim=-1))
        k = min(self.top_k, logp.numel())
        top = torch.topk(logp, k)
        return ent_action, ent_full, top.indices.tolist(), top.values.exp().tolist(), logp


def _choose(logits: torch.Tensor, allowed: torch.Tensor | None, sampling: Sampling, gen: torch.Generator | None) -> int:
    if sampling.mode == "greedy":
        if allowed is None:
            return int(torch.argmax(logits))
        return int(torch.argmax(torch.where(allowed, logits.float(), torch.tensor(-math.inf))))
    z = logits.double() / sampling.temperature
    if allowed is not None:
        z = torch.where(allowed, z, torch.tensor(-math.inf, dtype=z.dtype))
    probs = torch.softmax(z, dim=-1)
    if sampling.top_p < 1.0:
        sp, si = torch.sort(probs, descending=True)
        keep = torch.cumsum(sp, 0) - sp < sampling.top_p
        keep[0] = True
        filt = torch.zeros_like(probs)
        filt[si[keep]] = sp[keep]
        probs = filt / filt.sum()
    return int(torch.multinomial(probs, 1, generator=gen))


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
    if constraint is not None and constraint.counts.size != vocab.fast_size:
        raise ValueError(f"constraint covers {constraint.counts.size} FAST ids, the model has {vocab.fast_size}")
    force_prefix = constraint is not None if force_prefix is None else force_prefix
    steer = vocab.to_text(steering_ids)
    w_eff = max(0, min(w, len(steer) - b)) if w > 0 else 0
    b_eff = b if w_eff > 0 else 0
    forced_fast = [int(t) for t in steering_ids[b_eff : b_eff + w_eff]]
    counts = constraint.counts if constraint is not None else None
    gen = None
    if sampling.mode == "sample":
        gen = torch.Generator().manual_seed(sampling.seed if sampling.seed is not None else int(time.time_ns() % 2**62))
    action_idx = torch.as_tensor(vocab.fast_text_ids)
    stats = _Stats(action_idx, top_k)
    allowed_buf = torch.zeros(vocab.size, dtype=torch.bool)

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
    masked: list[float] = []
    step_ms: list[float] = []
    stop: Literal["end", "max_len", "dead_end"] = "max_len"
    used = 0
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
            masked.append(0.0)
            if a >= 0 and counts is not None:
                used += int(counts[forced_fast[a - b_eff]])
            pos += 1
            step_ms.append((time.perf_counter() - ts) * 1e3)
            continue
        flush()
        logits = rows[pos]
        allowed = None
        mass = 0.0
        if constraint is not None and a >= 0:
            ahead = sum(int(counts[t]) for t in forced_fast[max(0, a - b_eff + 1):]) if a < b_eff + w_eff else 0
            k_before = max(0, b_eff - a - 1) if w_eff > 0 and a < b_eff else 0
            n_forced_ahead = w_eff if a < b_eff else 0
            steps_left = max_len - a - 1 - n_forced_ahead
            ok, end_ok = constraint.allowed(constraint.n_coeff - used - ahead, k_before, steps_left)
            allowed_buf.zero_()
            allowed_buf[action_idx[torch.from_numpy(ok)]] = True
            allowed_buf[vocab.end_id] = end_ok
            if not bool(allowed_buf.any()):
                stop = "dead_end"
                break
            allowed = allowed_buf
            p = torch.softmax(logits.double(), dim=-1)
            mass = float(1.0 - p[allowed].sum())
        tok = _choose(logits, allowed, sampling, gen)
        seq.append(tok)
        kinds.append("prefix" if a < 0 else "free")
        masked.append(max(0.0, mass))
        step_ms.append((time.perf_counter() - ts) * 1e3)
        pos += 1
        if tok == vocab.end_id and (a >= 0 or not force_prefix):
            stop = "end"
            break
        if a >= 0 and counts is not None:
            f = vocab.to_fast(tok)
            used += int(counts[f]) if f >= 0 else 0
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
    ent_a, ent_f, tops, topp = np.zeros(n), np.zeros(n), np.zeros((n, top_k), np.int64), np.zeros((n, top_k))
    for i in range(n):
        ea, ef, ti, tp = stats(rows[n_pre + i])[:4]
        ent_a[i], ent_f[i] = ea, ef
        tops[i, : len(ti)], topp[i, : len(tp)] = ti, tp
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
        entropy_action=ent_a,
        entropy_full=ent_f,
        masked_mass=np.array(masked[n_pre:], dtype=np.float64),
        top_ids=tops,
        top_probs=topp,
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
    )
