"""Token rules: the decoder asks a chain of small rules for the token at every position.

The decode loop (`decoder.decode`) owns only the model state (prefill, extend, known tokens fed in
one pass). At every position it asks a `Chain`, in the shape of llama.cpp's sampler chain
(`llama_sampler_chain_add`) and transformers' `LogitsProcessorList`; each rule is one small object:

- `force(a)`: the token at span index `a` when it is known without the model (the prompt prefix, a
  fixed steering window), else None. Known tokens queue up and reach the model in one pass.
- `apply(a, cand)`: at a position the model predicts, narrow (`cand.keep`), tilt (`cand.bias`),
  pick or override (`cand.token`) the candidates; every rule sees what the rules before it did.
- `accept(a, token)`: the token the position got, forced or not, for rules that keep state.

`a` counts action-span positions (0 is the first token after the prefix `Action: `; the prefix
has a < 0). `make_chain` orders them: prefix, steering, grammar, sampler (a steering rule that
reviews the sampler's pick, `Rule.after_sampler`, goes last).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, ClassVar, Literal, Protocol, Sequence

import numpy as np
import torch

from .grammar import FastGrammar
from .model import Vocab

EMPTY = np.zeros(0, dtype=np.int64)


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


class Candidates:
    """The model's logits at one position and what the rules have made of them so far. The logits
    are fed to the model only when a rule reads them (`logits`, `action`): a position the rules
    decide without them (the end marker the grammar leaves as the only token) costs no pass."""

    __slots__ = ("_feed", "_pos", "vocab", "_logits", "_act", "fast", "bias", "token", "forced", "allowed")

    def __init__(self, feed: Feed, pos: int, vocab: Vocab) -> None:
        self._feed, self._pos, self.vocab = feed, pos, vocab
        self._logits: torch.Tensor | None = None
        self._act: np.ndarray | None = None
        self.fast: np.ndarray | None = None
        """FAST ids still in play, sorted (None: any token of the vocabulary; empty: none, a dead end)."""
        self.bias: np.ndarray | None = None
        """[fast_size] log-weights a steering rule adds to the action logits (None: none)."""
        self.token: int | None = None
        """The model id this position gets, once a rule has picked it."""
        self.forced = False
        """The token was forced by a steering rule rather than chosen by the policy."""
        self.allowed: np.ndarray | None = None
        """Model ids the constraint allowed here (recorded for the trace's masked mass)."""

    @property
    def logits(self) -> torch.Tensor:
        """[V] the model's own logits at this position."""
        if self._logits is None:
            self._logits = self._feed.logits(self._pos)
        return self._logits

    def action(self) -> np.ndarray:
        """The model's logits over the FAST range, float32, indexed by FAST id (computed once)."""
        if self._act is None:
            row = self.logits
            if row.dtype == torch.float32 and row.device.type == "cpu":  # numpy indexes a CPU row faster than torch
                self._act = row.numpy()[self.vocab.fast_text_ids]
            else:
                self._act = row.index_select(0, self._feed.action_index(row.device)).float().cpu().numpy()
        return self._act

    def keep(self, fast_ids: np.ndarray) -> None:
        """Narrow the candidates to the sorted FAST ids `fast_ids`."""
        self.fast = fast_ids if self.fast is None else self.fast[np.isin(self.fast, fast_ids)]

    def decide(self, token: int, forced: bool = False) -> None:
        self.token, self.forced = int(token), forced


class Feed(Protocol):
    """Where candidates get the model's logits (the decode loop's model state)."""

    def logits(self, pos: int) -> torch.Tensor: ...

    def action_index(self, device: torch.device) -> torch.Tensor: ...


class Rule:
    """One step of the chain; override the hooks the rule needs (the chain calls only those)."""

    after_sampler: ClassVar[bool] = False
    """True for a rule that reviews the sampler's pick (it goes after the sampler)."""

    def force(self, a: int) -> int | None:
        """The model id at span index `a` if this rule knows it without the model, else None."""
        return None

    def apply(self, a: int, cand: Candidates) -> None:
        """Shape or decide the candidates at `a` (the model's logits are in `cand`). In a batched
        decode the chain may be asked again for the same position once the model's pass has run
        (reading `cand.logits` there raises `decoder.Pending` until it has): change the rule's own
        state only after reading the logits, or in `accept`."""

    def accept(self, a: int, token: int) -> None:
        """Position `a` got `token` (a model id)."""


class Chain:
    """Rules in order; the decode loop knows only this."""

    def __init__(self, rules: Sequence[Rule]) -> None:
        self.rules = list(rules)
        hooked = lambda name: [r for r in self.rules if getattr(type(r), name) is not getattr(Rule, name)]  # noqa: E731
        self._force, self._apply, self._accept = hooked("force"), hooked("apply"), hooked("accept")

    def force(self, a: int) -> int | None:
        for rule in self._force:
            tok = rule.force(a)
            if tok is not None:
                return tok
        return None

    def pick(self, a: int, cand: Candidates) -> Candidates:
        for rule in self._apply:
            rule.apply(a, cand)
        return cand

    def accept(self, a: int, token: int) -> None:
        for rule in self._accept:
            rule.accept(a, token)


class Prefix(Rule):
    """The fixed text that opens every action span (`Action: `), forced (else the policy writes it)."""

    def __init__(self, vocab: Vocab) -> None:
        self.ids = vocab.prefix_ids
        self.n = len(vocab.prefix_ids)

    def force(self, a: int) -> int | None:
        return self.ids[a + self.n] if a < 0 else None


Plan = Callable[[int], tuple[tuple[int, ...], int]]
"""Span index -> (FAST ids a steering window will force later, free tokens before them)."""


def no_plan(a: int) -> tuple[tuple[int, ...], int]:
    return (), 0


class Grammar(Rule):
    """Only FAST tokens after which exactly H x D coefficients can still be completed (leaving room
    for a steering window still ahead, `plan`), and the end marker once they are. A forced token the
    grammar cannot accept ends the decode at the next free position (a dead end)."""

    def __init__(self, grammar: FastGrammar, vocab: Vocab, max_len: int, plan: Plan = no_plan) -> None:
        if len(grammar.token_bytes) != vocab.fast_size:
            raise ValueError(f"constraint covers {len(grammar.token_bytes)} FAST ids, the model has {vocab.fast_size}")
        self.grammar, self.vocab, self.max_len, self.plan = grammar, vocab, max_len, plan
        self.state = (0, 0)
        self.broken = False
        self._end = np.array([vocab.end_id])

    def apply(self, a: int, cand: Candidates) -> None:
        if a < 0 or cand.token is not None:
            return
        if self.broken:
            cand.fast = EMPTY
            return
        ahead, k = self.plan(a)
        m = self.grammar.mask(self.state, ahead, k, self.max_len - a - 1)
        if m.end_ok:  # exactly H*D reached: only the end marker (no token adds zero coefficients)
            cand.allowed = self._end
            cand.decide(self.vocab.end_id)
            return
        cand.keep(m.ids)
        cand.allowed = self.vocab.fast_text_ids[m.ids]

    def accept(self, a: int, token: int) -> None:
        if a < 0 or self.broken or token == self.vocab.end_id:
            return
        fast = self.vocab.to_fast(token)
        nxt = self.grammar.step(self.state, fast) if fast >= 0 else None
        self.broken = nxt is None
        if nxt is not None:
            self.state = nxt


def top_p(probs: np.ndarray, p: float) -> np.ndarray:
    """The smallest set of most likely entries holding mass p, renormalised (nucleus sampling)."""
    order = np.argsort(-probs, kind="stable")
    sp = probs[order]
    keep = np.cumsum(sp) - sp < p
    keep[0] = True
    out = np.zeros_like(probs)
    out[order[keep]] = sp[keep]
    return out / out.sum()


class Sampler(Rule):
    """Picks the token among the candidates: greedy, or sampled (temperature, top-p), per `Sampling`
    (first-N positions; `for_chunk` is applied by the caller). Over the whole vocabulary it samples
    with a torch generator, over FAST candidates with a numpy one, both seeded with `sampling.seed`."""

    def __init__(self, sampling: Sampling) -> None:
        self.sampling = sampling
        self.seed = sampling.seed if sampling.seed is not None else int(time.time_ns() % 2**62)
        self._gen: torch.Generator | None = None
        self._rng: np.random.Generator | None = None

    def apply(self, a: int, cand: Candidates) -> None:
        if cand.token is not None:
            return
        s = self.sampling.at(a)
        if cand.fast is None and cand.bias is None:
            cand.decide(self._from_vocabulary(cand.logits, s))
        elif cand.fast is None or cand.fast.size:
            cand.decide(cand.vocab.fast_text_ids[self._from_fast(cand, s)])

    def _from_vocabulary(self, logits: torch.Tensor, s: Sampling) -> int:
        if s.mode == "greedy":
            return int(torch.argmax(logits))
        if self._gen is None:
            self._gen = torch.Generator().manual_seed(self.seed)
        probs = torch.softmax(logits.detach().double().cpu() / s.temperature, dim=-1)  # the generator is on the CPU
        if s.top_p < 1.0:
            probs = torch.from_numpy(top_p(probs.numpy(), s.top_p))
        return int(torch.multinomial(probs, 1, generator=self._gen))

    def _from_fast(self, cand: Candidates, s: Sampling) -> int:
        """A FAST id among the candidates, from the action logits (+ bias) renormalised over them."""
        act = cand.action()
        idx = cand.fast if cand.fast is not None else np.arange(act.size)
        z = act[idx]
        if cand.bias is not None:
            tilted = z.astype(np.float64) + cand.bias[idx]
            if np.isfinite(tilted).any():  # a bias that rules out every candidate says nothing here
                z = tilted
        if s.mode == "greedy":
            return int(idx[np.argmax(z)])
        z = z.astype(np.float64) / s.temperature
        p = np.exp(z - z.max())
        p /= p.sum()
        if s.top_p < 1.0:
            p = top_p(p, s.top_p)
        if self._rng is None:
            self._rng = np.random.default_rng(self.seed)
        return int(idx[self._rng.choice(idx.size, p=p)])


def make_chain(vocab: Vocab, steering: Rule | None, sampling: Sampling, constraint: FastGrammar | None,
               force_prefix: bool, max_len: int) -> Chain:
    """The chain of one decode: prefix (when forced), steering, grammar (when constrained), sampler."""
    plan = getattr(steering, "plan", no_plan)
    rules: list[Rule | None] = [
        Prefix(vocab) if force_prefix else None,
        steering if steering is not None and not steering.after_sampler else None,
        Grammar(constraint, vocab, max_len, plan) if constraint is not None else None,
        Sampler(sampling),
        steering if steering is not None and steering.after_sampler else None,
    ]
    return Chain([r for r in rules if r is not None])
