"""What one decode returns: tokens, forced mask, window, timings, and the statistics of the model's
own distributions, computed only when asked for (after the chunk is out)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
import torch

from tokensteer_proto.messages import SteeringRule

if TYPE_CHECKING:
    from .decoder import _Feed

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
