"""The decoding rule on a fake model whose logits are a fixed function of the token history."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from tokensteer_policy.decoder import END_FAST_ID, Sampling, decode
from tokensteer_policy.grammar import FastGrammar
from tokensteer_policy.model import Vocab

V = 64
FAST = 40
END, BOS, PREFIX = 3, 1, (5, 6)


class FakeModel:
    """Logits depend only on the history, so one-pass and step-by-step feeding must agree."""

    def __init__(self, start=(BOS,), end_bias: float = 0.0) -> None:
        self.vocab = Vocab(size=V, fast_text_ids=np.arange(V - 1, V - 1 - FAST, -1), end_id=END,
                           prefix_ids=PREFIX, start_ids=tuple(start))
        self.end_bias = end_bias
        self.calls: list[int] = []

    def _logits(self, history: tuple[int, ...]) -> torch.Tensor:
        seed = int.from_bytes(hashlib.sha256(repr(history).encode()).digest()[:8], "little")
        z = torch.randn(V, generator=torch.Generator().manual_seed(seed)) * 3
        z[END] += self.end_bias
        return z

    def prefill(self, observation):
        state = {"h": (observation,)}
        return state, self._logits(state["h"])

    def extend(self, state, token_ids):
        self.calls.append(len(token_ids))
        out = []
        for t in token_ids:
            state["h"] = state["h"] + (int(t),)
            out.append(self._logits(state["h"]))
        return torch.stack(out)


def test_window_forced_and_rest_from_model():
    m = FakeModel(end_bias=-50.0)
    steer = [7, 8, 9, 10, 11]
    r = decode(m, "obs", steer, b=1, w=3, max_len=30, force_prefix=True)
    assert r.forced.tolist()[:5] == [False, True, True, True, False]
    assert r.fast_ids[1:4].tolist() == [8, 9, 10]
    # free positions are the argmax of the model given the history
    hist = ("obs", BOS, *r.prefix_ids)
    for i, t in enumerate(r.text_ids):
        if not r.forced[i]:
            assert t == int(torch.argmax(m._logits(hist)))
        hist = hist + (t,)


def test_forced_run_is_one_forward_pass():
    m = FakeModel(end_bias=-50.0)
    r = decode(m, "obs", list(range(10)), b=0, w=6, max_len=12, force_prefix=True)
    # start + prefix + 6 steering tokens go in one pass, then one token per pass
    assert m.calls[0] == 1 + len(PREFIX) + 6
    assert all(c == 1 for c in m.calls[1:])
    assert r.window_width == 6 and r.forced.sum() == 6


def test_one_pass_equals_step_by_step_entropies():
    m1, m2 = FakeModel(), FakeModel()
    r1 = decode(m1, "o", [4, 5, 6, 7], b=0, w=4, max_len=20, force_prefix=True)

    class StepModel(FakeModel):
        def extend(self, state, token_ids):
            return torch.cat([super(StepModel, self).extend(state, [t]) for t in token_ids])

    r2 = decode(StepModel(), "o", [4, 5, 6, 7], b=0, w=4, max_len=20, force_prefix=True)
    assert r1.text_ids == r2.text_ids
    np.testing.assert_allclose(r1.entropy_full, r2.entropy_full)
    np.testing.assert_allclose(r1.entropy_action, r2.entropy_action)


def test_window_beyond_steering_is_truncated_and_w0_is_plain():
    m = FakeModel()
    r = decode(m, "o", [1, 2], b=1, w=5, max_len=10)
    assert r.window_width == 1 and r.forced.sum() == 1
    plain = decode(FakeModel(), "o", [1, 2], b=0, w=0, max_len=10)
    assert not plain.forced.any()


def test_sampling_is_seeded():
    s = Sampling(mode="sample", temperature=1.5, top_p=0.9, seed=3)
    a = decode(FakeModel(), "o", max_len=15, sampling=s)
    b = decode(FakeModel(), "o", max_len=15, sampling=s)
    c = decode(FakeModel(), "o", max_len=15, sampling=Sampling(mode="sample", temperature=1.5, seed=4))
    assert a.text_ids == b.text_ids
    assert a.text_ids != c.text_ids


@pytest.mark.parametrize("b,w", [(0, 0), (0, 2), (1, 2), (2, 3), (4, 1)])
@pytest.mark.parametrize("seed", range(6))
def test_constraint_gives_exact_coefficient_count(b, w, seed):
    rng = np.random.default_rng(seed)
    counts = rng.integers(1, 5, FAST)
    counts[rng.integers(0, FAST, 3)] = 0  # tokens that decode to nothing are never chosen
    n = 20
    g = FastGrammar(counts, n)
    # a steering sequence that itself decodes to exactly n coefficients
    steer, tot = [], 0
    while tot < n:
        cand = [t for t in range(FAST) if 1 <= counts[t] <= n - tot and g.reach[n - tot - counts[t]]]
        t = int(rng.choice(cand))
        steer.append(t)
        tot += counts[t]
    mode = Sampling(mode="sample", seed=seed) if seed % 2 else Sampling()
    r = decode(FakeModel(end_bias=-5.0 if seed % 3 else 5.0), "o", steer, b=b, w=w, max_len=60, constraint=g, sampling=mode)
    assert r.well_formed == (True, None)
    ids = r.action_fast_ids
    assert sum(int(counts[t]) for t in ids) == n
    assert r.fast_ids[-1] == END_FAST_ID
    assert (r.masked_mass >= 0).all() and (r.masked_mass <= 1).all()
    assert r.masked_mass[r.forced].sum() == 0
    if r.window_width:
        assert ids[r.window_start : r.window_start + r.window_width] == steer[b : b + r.window_width]


def test_unconstrained_can_be_malformed_and_is_reported():
    r = decode(FakeModel(end_bias=-50.0), "o", max_len=8)
    assert r.stop == "max_len"
    assert r.well_formed[0] is False


def test_grammar_refuses_impossible_budget():
    with pytest.raises(ValueError):
        FastGrammar(np.array([2, 4, 0]), 5)
    g = FastGrammar(np.array([2, 3]), 7)
    ok, end_ok = g.allowed(7)
    assert ok.tolist() == [True, True] and not end_ok
    ok, end_ok = g.allowed(2)
    assert ok.tolist() == [True, False] and not end_ok
    ok, end_ok = g.allowed(1)
    assert not ok.any() and not end_ok
    ok, end_ok = g.allowed(0)
    assert not ok.any() and end_ok
    # exactly one more free token before the window, window worth 0 here: 5 = 2 + 3 or 3 + 2
    ok, _ = g.allowed(5, free_before_window=1)
    assert ok.tolist() == [True, True]
    ok, _ = g.allowed(4, free_before_window=1)  # 2 + 2 only
    assert ok.tolist() == [True, False]
