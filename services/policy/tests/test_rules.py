"""Each token rule on its own (no decode loop): prefix, window, grammar, sampler, chain."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tokensteer_policy.grammar import FastGrammar
from tokensteer_policy.model import Vocab
from tokensteer_policy.rules import Candidates, Chain, Grammar, Prefix, Rule, Sampler, Sampling, make_chain, top_p
from tokensteer_policy.steering import Window

V, FAST, END = 16, 6, 3
VOCAB = Vocab(size=V, fast_text_ids=np.arange(V - 1, V - 1 - FAST, -1), end_id=END, prefix_ids=(5, 6), start_ids=(1,))


class Rows:
    """A feed whose logits are given; records which positions were read (each read would be a model pass)."""

    def __init__(self, rows: dict[int, torch.Tensor]) -> None:
        self.rows, self.read = rows, []

    def logits(self, pos: int) -> torch.Tensor:
        self.read.append(pos)
        return self.rows[pos]

    def action_index(self, device):
        return torch.as_tensor(VOCAB.fast_text_ids)


def cand(logits, pos=0) -> tuple[Candidates, Rows]:
    feed = Rows({pos: torch.as_tensor(logits, dtype=torch.float32)})
    return Candidates(feed, pos, VOCAB), feed


def fast_logits(values) -> torch.Tensor:
    """Full-vocabulary logits whose FAST range holds `values` (by FAST id); others very unlikely."""
    z = torch.full((V,), -30.0)
    z[torch.as_tensor(VOCAB.fast_text_ids)] = torch.as_tensor(values, dtype=torch.float32)
    return z


def test_prefix_forces_the_prefix_only():
    rule = Prefix(VOCAB)
    assert [rule.force(a) for a in (-2, -1, 0, 5)] == [5, 6, None, None]


def test_window_forces_its_positions_truncated_to_the_steering_tokens():
    rule = Window(VOCAB, [0, 1, 2, 3], b=1, w=5)
    assert rule.window() == (1, 3)
    assert [rule.force(a) for a in range(5)] == [None, *VOCAB.to_text([1, 2, 3]), None]
    assert rule.plan(0) == ((1, 2, 3), 0) and rule.plan(4) == ((), 0)
    assert Window(VOCAB, [0, 1], b=3, w=2).window() == (0, 0)  # nothing left to force
    with pytest.raises(IndexError):
        Window(VOCAB, [FAST], b=0, w=1)


def test_grammar_decides_the_end_marker_without_the_model():
    g = FastGrammar.from_counts(np.array([1, 2, 1, 1, 3, 0]), 3)
    rule = Grammar(g, VOCAB, max_len=10)
    c, feed = cand(fast_logits(np.zeros(FAST)))
    rule.apply(0, c)
    assert c.token is None and c.fast.tolist() == [0, 1, 2, 3, 4]  # id 5 adds nothing: never allowed
    assert c.allowed.tolist() == VOCAB.fast_text_ids[[0, 1, 2, 3, 4]].tolist()
    rule.accept(0, int(VOCAB.fast_text_ids[4]))  # 3 coefficients: complete
    c, feed = cand(fast_logits(np.zeros(FAST)), pos=1)
    rule.apply(1, c)
    assert c.token == END and c.allowed.tolist() == [END] and feed.read == []  # no model pass needed


def test_grammar_leaves_room_for_the_window_ahead_and_dead_ends_on_a_broken_forced_token():
    g = FastGrammar.from_counts(np.array([1, 2, 1, 1, 3, 0]), 4)
    plan = Window(VOCAB, [0, 1], b=1, w=1).plan  # a 2-coefficient token is forced at position 1
    rule = Grammar(g, VOCAB, max_len=10, plan=plan)
    c, _ = cand(fast_logits(np.zeros(FAST)))
    rule.apply(0, c)
    assert c.fast.tolist() == [0, 1, 2, 3]  # 3 + 2 > 4: id 4 would leave no room
    rule.accept(0, int(VOCAB.fast_text_ids[4]))  # taken anyway (as a forced token could be)
    rule.accept(1, int(VOCAB.fast_text_ids[1]))
    assert rule.broken
    c, _ = cand(fast_logits(np.zeros(FAST)), pos=2)
    rule.apply(2, c)
    assert c.fast.size == 0  # a dead end: no candidate


def test_sampler_greedy_over_the_vocabulary_and_over_kept_fast_ids():
    z = torch.randn(V, generator=torch.Generator().manual_seed(0))
    c, _ = cand(z)
    Sampler(Sampling()).apply(0, c)
    assert c.token == int(torch.argmax(z))
    c, _ = cand(fast_logits([5.0, 4.0, 3.0, 2.0, 1.0, 0.0]))
    c.keep(np.array([2, 4]))
    Sampler(Sampling()).apply(0, c)
    assert c.token == int(VOCAB.fast_text_ids[2])


def test_sampler_adds_the_bias_unless_it_rules_out_every_candidate():
    c, _ = cand(fast_logits([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    c.bias = np.array([0.0, 5.0, 0.0, 0.0, 0.0, 0.0])
    Sampler(Sampling()).apply(0, c)
    assert c.token == int(VOCAB.fast_text_ids[1])
    c, _ = cand(fast_logits([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    c.keep(np.array([0, 2]))
    c.bias = np.array([0.0, 0.0, -np.inf, 0.0, 0.0, 0.0])
    Sampler(Sampling()).apply(0, c)
    assert c.token == int(VOCAB.fast_text_ids[0])  # bias -inf on 2 only: 0 stays the choice
    c, _ = cand(fast_logits([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    c.keep(np.array([0, 2]))
    c.bias = np.full(FAST, -np.inf)
    Sampler(Sampling()).apply(0, c)
    assert c.token == int(VOCAB.fast_text_ids[2])  # all ruled out: the bias is ignored


def test_sampler_samples_reproducibly_first_n_then_greedy():
    z = fast_logits(np.zeros(FAST))
    s = Sampling("sample", temperature=1.0, seed=7, first=2)
    picks = []
    for seed_run in range(2):
        sampler = Sampler(s)
        run = []
        for a in range(4):
            c, _ = cand(z, pos=a)
            c.keep(np.arange(FAST))
            sampler.apply(a, c)
            run.append(c.token)
        picks.append(run)
    assert picks[0] == picks[1]  # same seed, same draws
    assert picks[0][2:] == [int(VOCAB.fast_text_ids[0])] * 2  # greedy past `first` (ties: the first id)
    many = {Sampler(Sampling("sample", seed=k)) for k in range(20)}
    seen = set()
    for sampler in many:
        c, _ = cand(z)
        c.keep(np.arange(FAST))
        sampler.apply(0, c)
        seen.add(c.token)
    assert len(seen) > 2


def test_top_p_keeps_the_smallest_set_with_the_mass():
    p = np.array([0.5, 0.3, 0.15, 0.05])
    np.testing.assert_allclose(top_p(p, 0.7), [0.5 / 0.8, 0.3 / 0.8, 0, 0])
    np.testing.assert_allclose(top_p(p, 0.01), [1, 0, 0, 0])


def test_chain_asks_rules_in_order_and_only_their_hooks():
    calls = []

    class Forcer(Rule):
        def force(self, a):
            calls.append(("force", a))
            return 9 if a == 0 else None

    class Decider(Rule):
        def apply(self, a, cand):
            calls.append(("apply", a))
            cand.decide(4)

        def accept(self, a, token):
            calls.append(("accept", a, token))

    chain = Chain([Forcer(), Decider()])
    assert chain.force(0) == 9 and chain.force(1) is None
    c, feed = cand(torch.zeros(V), pos=1)
    assert chain.pick(1, c).token == 4 and feed.read == []
    chain.accept(1, 4)
    assert calls == [("force", 0), ("force", 1), ("apply", 1), ("accept", 1, 4)]
    # the default chain: prefix, steering, grammar, sampler; a reviewing steering rule after the sampler
    g = FastGrammar.from_counts(np.ones(FAST, dtype=int), 4)
    names = [type(r).__name__ for r in make_chain(VOCAB, Window(VOCAB, [0], 0, 1), Sampling(), g, True, 10).rules]
    assert names == ["Prefix", "Window", "Grammar", "Sampler"]

    class Reviewer(Window):
        after_sampler = True

    names = [type(r).__name__ for r in make_chain(VOCAB, Reviewer(VOCAB, [0], 0, 1), Sampling(), None, False, 10).rules]
    assert names == ["Sampler", "Reviewer"]
