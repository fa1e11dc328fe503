"""The steering rules pinned to their definitions: fixed (the paper), soft (beta), adaptive (sign review)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tokensteer_policy.decoder import Sampling, decode
from tokensteer_policy.grammar import FastGrammar
from tokensteer_policy.model import Vocab
from tokensteer_policy.steering import RULES, TokenCoefficients, Window, register, steering_rule
from tokensteer_policy.testing import HashModel
from tokensteer_proto.messages import SteeringRule

MIN_TOKEN = -20
SINGLE = list(range(-20, 10))  # FAST ids 0..29 write one coefficient each, -20..9
PAIRS = [(0, 0), (3, 0), (-3, 0), (5, -2), (-5, 2), (8, 1), (-8, -1), (0, 2), (2, 2), (-2, -2)]  # ids 30..39
CODES = [[c] for c in SINGLE] + [list(p) for p in PAIRS]
TOKEN_BYTES = [b"".join(chr(c - MIN_TOKEN).encode() for c in cs) for cs in CODES]
FAST = len(CODES)
N_COEFF = 12
VOCAB = Vocab(size=64, fast_text_ids=np.arange(63, 63 - FAST, -1), end_id=3, prefix_ids=(5, 6), start_ids=(1,))
COEFF = TokenCoefficients(TOKEN_BYTES, MIN_TOKEN)
GRAMMAR = FastGrammar(TOKEN_BYTES, N_COEFF)


def ids_for(codes: list[int]) -> list[int]:
    """The FAST ids writing `codes`, one coefficient a token."""
    return [SINGLE.index(c) for c in codes]


STEER = ids_for([8, -5, 3, 0, 2, -1, 0, 0, 0, 0, 0, 0])  # a steering chunk: 12 coefficients


def run(rule=None, b=0, w=3, model=None, **kw):
    model = model or HashModel(VOCAB, end_bias=-20.0)
    return decode(model, "obs", STEER, b=b, w=w, rule=rule, coefficients=COEFF, force_prefix=True, max_len=30, **kw)


def test_token_coefficients_read_the_tokens():
    assert COEFF.of(SINGLE.index(-3)).tolist() == [-3] and COEFF.of(33).tolist() == [5, -2]
    assert COEFF.agree(SINGLE.index(4), SINGLE.index(8)) and not COEFF.agree(SINGLE.index(-4), SINGLE.index(8))
    assert COEFF.agree(SINGLE.index(0), SINGLE.index(0)) and not COEFF.agree(SINGLE.index(1), SINGLE.index(0))
    assert not COEFF.agree(35, SINGLE.index(8))  # (8, 1): two coefficients where the steering token writes one
    assert COEFF.agree(36, 39) and not COEFF.agree(34, 39)  # (-8, -1) and (-2, -2) agree; (-5, 2) does not
    # a dead band: small coefficients count as zero, so 1 does not agree with 8, and -1 agrees with 0
    assert not COEFF.agree(SINGLE.index(1), SINGLE.index(8), deadband=2) and COEFF.agree(SINGLE.index(1), SINGLE.index(8))
    assert COEFF.agree(SINGLE.index(-1), SINGLE.index(0), deadband=2) and not COEFF.agree(SINGLE.index(-1), SINGLE.index(0))
    k = COEFF.log_kernel(SINGLE.index(8), sigma=2.0)
    assert k[SINGLE.index(8)] == 0.0 and k.argmax() == SINGLE.index(8)
    assert k[SINGLE.index(5)] == pytest.approx(-9 / 8)  # d^2 = 3^2
    assert k[35] == pytest.approx(-(0 + 4) / 8)  # (8, 1): same first coefficient, one more coefficient: + sigma^2
    broken = TokenCoefficients([b"\xc3", b"a"], 0)  # half a 2-byte character writes no coefficient
    assert broken.lengths.tolist() == [0, 1]
    assert broken.log_kernel(0, 1.0).tolist() == [0.0, -np.inf]  # q is a point mass on such a steering token


@pytest.mark.parametrize("constrained", [False, True])
@pytest.mark.parametrize("sampling", [Sampling(), Sampling("sample", temperature=1.5, seed=3)])
@pytest.mark.parametrize("b,w", [(0, 2), (1, 3)])
def test_soft_at_beta_zero_is_the_free_decode(constrained, sampling, b, w):
    g = GRAMMAR if constrained else None
    soft = run(SteeringRule(kind="soft", beta=0.0), b=b, w=w, constraint=g, sampling=sampling)
    free = run(None, b=0, w=0, constraint=g, sampling=sampling)
    assert soft.text_ids == free.text_ids and not soft.forced.any()
    assert soft.rule.kind == "soft" and (soft.window_start, soft.window_width) == (b, w)


@pytest.mark.parametrize("constrained", [False, True])
@pytest.mark.parametrize("b,w", [(0, 1), (0, 4), (1, 2), (2, 3)])
@pytest.mark.parametrize("seed", range(3))
def test_soft_as_beta_grows_is_token_steering_token_for_token(constrained, b, w, seed):
    g = GRAMMAR if constrained else None
    model = lambda: HashModel(VOCAB, end_bias=-20.0, scale=3.0 + seed)  # noqa: E731
    fixed = run(None, b=b, w=w, constraint=g, model=model())
    soft = run(SteeringRule(kind="soft", beta=1e9, sigma=4.0), b=b, w=w, constraint=g, model=model())
    assert soft.text_ids == fixed.text_ids
    assert fixed.forced.sum() == w and not soft.forced.any()  # soft chose the steering tokens, none was forced


@pytest.mark.parametrize("beta,sigma", [(1.0, 4.0), (4.0, 2.0)])
def test_soft_window_positions_are_the_mode_of_policy_times_kernel(beta, sigma):
    r = run(SteeringRule(kind="soft", beta=beta, sigma=sigma), b=0, w=4, constraint=GRAMMAR, keep_logits=True)
    n_pre = len(r.prefix_ids)
    moved = 0
    for i in range(4):
        logits = r.logits[n_pre + i][torch.as_tensor(VOCAB.fast_text_ids)].double().numpy()
        allowed = r.allowed[i] if i in r.allowed else VOCAB.fast_text_ids
        ok = np.isin(VOCAB.fast_text_ids, allowed)
        score = np.where(ok, logits + beta * COEFF.log_kernel(STEER[i], sigma), -np.inf)
        assert r.fast_ids[i] == int(np.argmax(score))
        moved += int(np.argmax(np.where(ok, logits, -np.inf)) != r.fast_ids[i])
    assert moved > 0  # the kernel changed some choice: the test exercises the tilt


def test_soft_pulls_the_window_toward_the_steering_coefficients_as_beta_grows():
    def distance(beta):
        total = 0.0
        for seed in range(8):
            r = run(SteeringRule(kind="soft", beta=beta, sigma=3.0), b=0, w=3, constraint=GRAMMAR,
                    model=HashModel(VOCAB, end_bias=-20.0, scale=2.0 + 0.1 * seed))
            total += sum(abs(COEFF.of(t)[0] - COEFF.of(s)[0]) for t, s in zip(r.action_fast_ids[:3], STEER))
        return total

    d = [distance(beta) for beta in (0.0, 0.5, 2.0, 8.0, 1e6)]
    assert d == sorted(d, reverse=True) and d[0] > d[-1] == 0


def agreeing_bias(sign: int) -> np.ndarray:
    """A strong preference for tokens whose single coefficient has `sign` (so the policy agrees, or not)."""
    return np.array([8.0 if len(c) == 1 and np.sign(c[0]) == sign else 0.0 for c in CODES])


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("deadband", [0.0, 2.5])
def test_adaptive_forces_exactly_where_the_policy_contradicts_the_steering_token(seed, deadband):
    model = lambda: HashModel(VOCAB, end_bias=-20.0, scale=3.0 + seed)  # noqa: E731
    r = run(SteeringRule(kind="adaptive", deadband=deadband), b=0, w=6, constraint=GRAMMAR, model=model())
    assert r.rule.kind == "adaptive" and r.window_width == 6
    for i in range(6):
        # the policy's own choice given what came before (a greedy decode with positions < i as decoded)
        before = decode(model(), "obs", r.action_fast_ids[:i], b=0, w=i, force_prefix=True, max_len=30,
                        constraint=GRAMMAR, keep_logits=True)
        proposal = before.fast_ids[i] if i < len(before.fast_ids) else None
        agrees = COEFF.agree(int(proposal), STEER[i], deadband)
        assert r.forced[i] == (not agrees)
        assert r.fast_ids[i] == (proposal if agrees else STEER[i])
    assert not r.forced[6:].any()


def test_adaptive_is_token_steering_when_the_policy_always_disagrees_and_free_when_it_agrees():
    against = HashModel(VOCAB, end_bias=-20.0, fast_bias=agreeing_bias(-1))
    # STEER starts 8, -5, 3: a policy that wants negative coefficients disagrees at 0 and 2, agrees at 1
    r = run(SteeringRule(kind="adaptive", deadband=0), b=0, w=3, constraint=GRAMMAR, model=against)
    assert r.forced[:3].tolist() == [True, False, True]
    negative = lambda: HashModel(VOCAB, end_bias=-20.0, fast_bias=agreeing_bias(-1))  # noqa: E731
    fixed_like = run(SteeringRule(kind="adaptive", deadband=0), b=0, w=1, constraint=GRAMMAR, model=negative())
    fixed = run(None, b=0, w=1, constraint=GRAMMAR, model=negative())
    assert fixed_like.text_ids == fixed.text_ids and fixed_like.forced.tolist() == fixed.forced.tolist()
    agree = run(SteeringRule(kind="adaptive", deadband=0), b=0, w=1, constraint=GRAMMAR,
                model=HashModel(VOCAB, end_bias=-20.0, fast_bias=agreeing_bias(1)))
    free = run(None, w=0, constraint=GRAMMAR, model=HashModel(VOCAB, end_bias=-20.0, fast_bias=agreeing_bias(1)))
    assert agree.text_ids == free.text_ids and not agree.forced.any()


def test_adaptive_with_tau_closes_the_window_once_the_policy_agrees_and_is_sure():
    model = lambda: HashModel(VOCAB, end_bias=-20.0, fast_bias=agreeing_bias(-1))  # noqa: E731
    open_ = run(SteeringRule(kind="adaptive", deadband=0), b=0, w=3, constraint=GRAMMAR, model=model())
    closed = run(SteeringRule(kind="adaptive", deadband=0, tau=100.0), b=0, w=3, constraint=GRAMMAR, model=model())
    assert open_.forced[:3].tolist() == [True, False, True]
    assert closed.forced[:3].tolist() == [True, False, False] and closed.window_width == 2
    never = run(SteeringRule(kind="adaptive", deadband=0, tau=0.0), b=0, w=3, constraint=GRAMMAR, model=model())
    assert never.text_ids == open_.text_ids and never.window_width == 3


def test_rules_are_registered_once_and_need_what_they_compare():
    assert sorted(RULES) == ["adaptive", "fixed", "soft"]
    with pytest.raises(ValueError, match="already registered"):
        register(Window)
    with pytest.raises(ValueError, match="known: adaptive, fixed, soft"):
        steering_rule(VOCAB, STEER, 0, 2, SteeringRule.model_construct(kind="nope"))
    with pytest.raises(ValueError, match="needs the FAST tokens' coefficients"):
        decode(HashModel(VOCAB), "obs", STEER, b=0, w=2, rule=SteeringRule(kind="soft"))
    plain = decode(HashModel(VOCAB, end_bias=-20.0), "obs", (), w=0, rule=SteeringRule(kind="soft"), max_len=5)
    assert plain.rule is None and plain.window_width == 0  # nothing to steer: no coefficients needed


def test_steering_rule_text_round_trips():
    for text in ("fixed", "soft:beta=4,sigma=3", "adaptive:deadband=3", "adaptive:deadband=0,tau=0.5"):
        assert SteeringRule.parse(text).text() == text
    assert SteeringRule.parse("soft") == SteeringRule(kind="soft")
    assert SteeringRule.parse("soft:beta=2;sigma=3") == SteeringRule(kind="soft", beta=2, sigma=3)
    from tokensteer_proto.messages import SteeringControl

    assert SteeringControl.now("t", 1, rule="adaptive:tau=1").rule == SteeringRule(kind="adaptive", tau=1.0)
    for bad in ("soft:beta", "soft:gamma=1", "wobbly", "soft:beta=-1"):
        with pytest.raises(ValueError):
            SteeringRule.parse(bad)
