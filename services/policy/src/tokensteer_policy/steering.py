"""Steering rules: how the steering tokens z~ enter the window [b, b+w) of a decode.

Each is a `Rule` of the decode chain (`rules.py`), chosen per request by a `SteeringRule` config
(proto), like b and w:

| rule | window position i | outside |
|---|---|---|
| `fixed` (the paper's TS) | forced to z~_i (a Dirac point mass) | the policy |
| `soft` | p(z) * q(z given z~_i)^beta over FAST tokens (beta -> inf: fixed; 0: the policy) | the policy |
| `adaptive` | the policy's token, unless it contradicts z~_i (other coefficient count, or signs outside a dead band): then z~_i | the policy |

The window is truncated to the steering tokens there are. Every rule plans the grammar as if its
whole window were forced, so a free token before it leaves room for it (`plan`).
"""

from __future__ import annotations

from functools import lru_cache
from typing import ClassVar, Sequence

import numpy as np

from tokensteer_proto.fast import coefficients_from_bytes
from tokensteer_proto.messages import SteeringRule

from .model import Vocab
from .rules import Candidates, Rule

FIXED = SteeringRule()


class TokenCoefficients:
    """The quantised DCT coefficients each FAST token writes (its characters, shifted by min_token).

    A token that is not whole characters (a special token, or a byte-level piece of a 2-byte
    character) writes no coefficient of its own: `lengths` is 0 for it."""

    def __init__(self, token_bytes: Sequence[bytes], min_token: int) -> None:
        codes: list[np.ndarray] = []
        for bs in token_bytes:
            try:
                codes.append(coefficients_from_bytes(bs, int(min_token)))
            except UnicodeDecodeError:
                codes.append(np.zeros(0, dtype=np.int64))
        self.lengths = np.array([len(c) for c in codes], dtype=np.int64)
        width = max(1, int(self.lengths.max(initial=0)))
        self.codes = np.zeros((len(codes), width), dtype=np.float64)
        for t, c in enumerate(codes):
            self.codes[t, : len(c)] = c
        self._kernel = lru_cache(maxsize=1024)(self._kernel_uncached)

    @property
    def size(self) -> int:
        return int(self.lengths.size)

    def of(self, token: int) -> np.ndarray:
        """The coefficients FAST id `token` writes."""
        return self.codes[token, : self.lengths[token]]

    def agree(self, token: int, steer: int, deadband: float = 0.0) -> bool:
        """`token` writes as many coefficients as `steer`, each of the same sign, a coefficient within
        +-deadband counting as zero (so zero agrees only with zero)."""
        n = int(self.lengths[steer])
        if n == 0 or not 0 <= token < self.size or int(self.lengths[token]) != n:
            return token == steer
        sign = lambda c: np.where(np.abs(c) <= deadband, 0, np.sign(c))  # noqa: E731
        return bool(np.array_equal(sign(self.codes[token, :n]), sign(self.codes[steer, :n])))

    def log_kernel(self, steer: int, sigma: float) -> np.ndarray:
        """log q(z | z~ = steer) over FAST ids, up to a constant: -d^2 / (2 sigma^2), with
        d^2 = sum over the coefficients both write of their squared differences + sigma^2 per
        coefficient only one of them writes. Tokens that write none get -inf (and if `steer`
        writes none, q is a point mass on it). Read-only, cached."""
        return self._kernel(int(steer), float(sigma))

    def _kernel_uncached(self, steer: int, sigma: float) -> np.ndarray:
        n = int(self.lengths[steer])
        out = np.full(self.size, -np.inf)
        if n == 0:
            out[steer] = 0.0
        else:
            width = self.codes.shape[1]
            both = np.arange(width)[None, :] < np.minimum(self.lengths, n)[:, None]
            target = np.zeros(width)
            target[:n] = self.codes[steer, :n]
            d2 = np.where(both, (self.codes - target) ** 2, 0.0).sum(1) + sigma**2 * np.abs(self.lengths - n)
            has = self.lengths > 0
            out[has] = -d2[has] / (2 * sigma**2)
        out.flags.writeable = False
        return out


class Window(Rule):
    """The paper's Token Steering, and the base of every steering rule: the window [b, b+w) of the
    steering tokens (FAST ids), truncated to them, each position forced to z~_i."""

    kind: ClassVar[str] = "fixed"
    compares: ClassVar[bool] = False
    """The rule compares tokens' coefficients (it needs `TokenCoefficients`)."""

    def __init__(self, vocab: Vocab, steering_ids: Sequence[int], b: int, w: int, config: SteeringRule = FIXED,
                 coefficients: TokenCoefficients | None = None) -> None:
        if b < 0 or w < 0:
            raise ValueError("b, w must be >= 0")
        self.vocab, self.config, self.coefficients = vocab, config, coefficients
        self.text = vocab.to_text(steering_ids)  # IndexError for an id outside the FAST vocabulary
        self.fast = [int(t) for t in steering_ids]
        width = max(0, min(w, len(self.fast) - b)) if w > 0 else 0
        self.start, self.width = (b if width > 0 else 0), width
        self._planned = tuple(self.fast[self.start : self.start + self.width])

    def in_window(self, a: int) -> bool:
        return self.start <= a < self.start + self.width

    def plan(self, a: int) -> tuple[tuple[int, ...], int]:
        """For the grammar at a free position a: the window's tokens, if it is still ahead, and the free
        tokens before it."""
        if a < self.start and self.width:
            return self._planned, self.start - a - 1
        return (), 0

    def window(self) -> tuple[int, int]:
        """(start, width) of the positions this rule acted on in this decode."""
        return self.start, self.width

    def force(self, a: int) -> int | None:
        return self.text[a] if self.in_window(a) else None


class SoftWindow(Window):
    """Window position i is decoded from p(z) * q(z | z~_i)^beta (`TokenCoefficients.log_kernel`), by
    the request's sampler (greedy: its mode), within the grammar; beta = 0 leaves the policy alone."""

    kind = "soft"
    compares = True

    def apply(self, a: int, cand: Candidates) -> None:
        if self.config.beta == 0 or cand.token is not None or not self.in_window(a):
            return
        cand.bias = self.config.beta * self.coefficients.log_kernel(self.fast[a], self.config.sigma)

    force = Rule.force  # nothing is forced


class AdaptiveWindow(Window):
    """The policy proposes every window position (grammar, sampler); its token stands where it agrees
    with z~_i (same coefficient count and signs outside the dead band, `TokenCoefficients.agree`),
    else z~_i is forced. With
    `tau`, the window closes at the first agreeing position whose entropy (the policy's own
    distribution over the action range) is below tau: the policy has committed."""

    kind = "adaptive"
    compares = True
    after_sampler = True

    def apply(self, a: int, cand: Candidates) -> None:
        if cand.token is None or not self.in_window(a):
            return
        steer = self.fast[a]
        if self.coefficients.agree(self.vocab.to_fast(cand.token), steer, self.config.deadband):
            tau = self.config.tau
            if tau is not None and _entropy(cand.action()) < tau:
                self.width = a - self.start + 1
            return
        cand.decide(self.text[a], forced=True)

    force = Rule.force  # every window position is reviewed with the model's logits


def _entropy(logits: np.ndarray) -> float:
    z = logits.astype(np.float64)
    z = z - z.max()
    p = np.exp(z)
    s = p.sum()
    return float(np.log(s) - (p * z).sum() / s)


RULES: dict[str, type[Window]] = {}


def register(cls: type[Window]) -> type[Window]:
    """Add a steering rule under its `kind` (a duplicate kind is an error)."""
    if cls.kind in RULES:
        raise ValueError(f"steering rule {cls.kind!r} is already registered ({RULES[cls.kind].__name__})")
    RULES[cls.kind] = cls
    return cls


for _cls in (Window, SoftWindow, AdaptiveWindow):
    register(_cls)


def steering_rule(vocab: Vocab, steering_ids: Sequence[int], b: int, w: int, config: SteeringRule | None = None,
                  coefficients: TokenCoefficients | None = None) -> Window:
    """The rule `config` names (default: fixed) over the window [b, b+w) of `steering_ids`."""
    config = config or FIXED
    cls = RULES.get(config.kind)
    if cls is None:
        raise ValueError(f"unknown steering rule {config.kind!r}; known: {', '.join(sorted(RULES))}")
    rule = cls(vocab, steering_ids, b, w, config, coefficients)
    if rule.width and cls.compares and coefficients is None:
        raise ValueError(f"the {config.kind} steering rule needs the FAST tokens' coefficients (TokenCoefficients)")
    if coefficients is not None and coefficients.size != vocab.fast_size:
        raise ValueError(f"coefficients cover {coefficients.size} FAST ids, the model has {vocab.fast_size}")
    return rule
