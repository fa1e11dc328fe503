"""A batched decode gives every row the result `decode` gives it alone: on the fake model (the
scheduling: forced runs, rules, sampling, stops, rows joining and leaving) and on LeRobot's real
π0-FAST (padding: prompts of other lengths, ragged runs, rows appended at another cache length)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tokensteer_policy.batch import BatchDecoder, Looped, decode_batch
from tokensteer_policy.decoder import DecodeRequest, Sampling, decode_request
from tokensteer_policy.lerobot_backend import Pi0FastModel
from tokensteer_policy.testing import HashModel, constant_chunk, make_obs
from tokensteer_proto.messages import SteeringRule

from .test_steering import COEFF, GRAMMAR, STEER, VOCAB

TOL = 1e-5
"""Logits: the tiny random model's are O(1); the embedded policy's O(10), so 1e-4 there (as its other equivalence tests)."""
SOFT, ADAPTIVE = SteeringRule(kind="soft", beta=2.0, sigma=3.0), SteeringRule(kind="adaptive")


def assert_same(a, b, logits_tol: float | None = None) -> None:
    """Same tokens, forced positions, window, stop and passes; statistics equal (within `logits_tol`)."""
    assert (a.prefix_ids, a.text_ids, a.stop, a.window_start, a.window_width, a.rule) == \
           (b.prefix_ids, b.text_ids, b.stop, b.window_start, b.window_width, b.rule)
    assert a.forced.tolist() == b.forced.tolist()
    assert a.forward_passes == b.forward_passes and a.deferred_passes == b.deferred_passes
    assert sorted(a.allowed) == sorted(b.allowed) and all(np.array_equal(a.allowed[k], b.allowed[k]) for k in a.allowed)
    tol = dict(atol=logits_tol or 0, rtol=0)
    np.testing.assert_allclose(a.entropy_full, b.entropy_full, **tol)
    np.testing.assert_allclose(a.entropy_action, b.entropy_action, **tol)
    if a.logits is not None:
        torch.testing.assert_close(torch.stack(b.logits), torch.stack(a.logits), **tol)


def fake_requests() -> list[DecodeRequest]:
    sample = Sampling(mode="sample", temperature=1.3, top_p=0.9, seed=5)
    kw = dict(coefficients=COEFF, force_prefix=True)
    return [
        DecodeRequest("o0", STEER, b=0, w=3, max_len=30, constraint=GRAMMAR, **kw),
        DecodeRequest("o1", STEER, b=2, w=4, max_len=30, constraint=GRAMMAR, rule=SOFT, **kw),
        DecodeRequest("o2", STEER, b=0, w=6, max_len=30, constraint=GRAMMAR, rule=ADAPTIVE, **kw),
        DecodeRequest("o3", (), max_len=30, constraint=GRAMMAR, sampling=sample, **kw),
        DecodeRequest("o4", STEER, b=1, w=2, max_len=7, **kw),  # unconstrained, stops at max_len
        DecodeRequest("o5", STEER, b=0, w=12, max_len=30, constraint=GRAMMAR, keep_logits=True, **kw),
        DecodeRequest("o6", STEER, b=0, w=2, max_len=30, constraint=GRAMMAR, sampling=Sampling(mode="sample", seed=9, first=2), **kw),
    ]


def test_fake_rows_equal_their_single_decodes():
    reqs = fake_requests()
    got = decode_batch(HashModel(VOCAB, end_bias=-20.0), reqs)
    assert {r.stop for r in got} == {"end", "max_len"} and len({len(r.text_ids) for r in got}) > 2
    for r, g in zip(reqs, got, strict=True):
        assert_same(decode_request(HashModel(VOCAB, end_bias=-20.0), r), g)


def test_rows_join_between_passes_and_leave_when_they_end():
    class Counting(Looped):
        sizes: list[int] = []

        def extend_batch(self, state, runs):
            self.sizes.append(len(runs))
            return super().extend_batch(state, runs)

    model = Counting(HashModel(VOCAB, end_bias=-20.0))
    batch = BatchDecoder(model, max_rows=4)
    reqs = fake_requests()
    keys = [batch.add(r) for r in reqs[:5]]
    assert batch.running == 0 and len(batch) == 5
    out = dict(batch.step())
    assert batch.running == 4  # max_rows: the fifth waits
    late = batch.add(reqs[5], key="late")
    while len(batch):
        out.update(batch.step())
    assert max(model.sizes) == 4 and model.sizes[-1] < 4  # rows that ended left the batch
    for k, r in zip([*keys, late], reqs[:6], strict=True):
        assert_same(decode_request(HashModel(VOCAB, end_bias=-20.0), r), out[k])


def test_rows_join_a_running_batch_together_once_min_join_wait():
    class Prefills(Looped):
        sizes: list[int] = []

        def prefill_batch(self, observations):
            self.sizes.append(len(observations))
            return super().prefill_batch(observations)

    model = Prefills(HashModel(VOCAB, end_bias=-20.0))
    batch = BatchDecoder(model, min_join=2)
    reqs = fake_requests()
    out = {}
    first = batch.add(reqs[0])
    out.update(batch.step())  # nothing runs: one waiting row starts alone
    assert batch.running == 1 and model.sizes == [1]
    keys = [first, batch.add(reqs[1])]
    out.update(batch.step())
    assert model.sizes == [1] and batch.running + len(out) == 1  # one waits: it does not join yet
    keys.append(batch.add(reqs[2]))
    out.update(batch.step())
    assert model.sizes == [1, 2]  # two wait: they join together, in one prefill
    while len(batch):
        out.update(batch.step())
    for k, r in zip(keys, reqs[:3], strict=True):
        assert_same(decode_request(HashModel(VOCAB, end_bias=-20.0), r), out[k])
    with pytest.raises(ValueError, match="min_join"):
        BatchDecoder(model, min_join=0)


def test_a_cancelled_row_leaves_and_the_others_are_untouched():
    batch = BatchDecoder(HashModel(VOCAB, end_bias=-20.0))
    reqs = fake_requests()
    keys = [batch.add(r) for r in reqs[:4]]
    out = dict(batch.step())
    assert batch.running == 4 and batch.cancel(keys[1])  # running
    late = batch.add(reqs[4])
    assert batch.waiting == [late] and batch.cancel(late) and not batch.cancel(late)  # waiting; then unknown
    while len(batch):
        out.update(batch.step())
    assert sorted(out) == [keys[0], keys[2], keys[3]]
    for k in (0, 2, 3):
        assert_same(decode_request(HashModel(VOCAB, end_bias=-20.0), reqs[k]), out[keys[k]])


def test_a_bad_request_raises_on_add_and_changes_nothing():
    batch = BatchDecoder(HashModel(VOCAB))
    with pytest.raises(IndexError):
        batch.add(DecodeRequest("o", [VOCAB.fast_size + 3], b=0, w=1))
    with pytest.raises(ValueError):
        DecodeRequest("o", w=-1)
    assert len(batch) == 0 and batch.step() == []


# ---------------------------------------------------------------- LeRobot's π0-FAST (tiny, random)
@pytest.fixture(scope="module")
def coefficients(codec):
    from tokensteer_policy.steering import TokenCoefficients

    return TokenCoefficients(codec.token_bytes, codec.min_token)


INSTRUCTIONS = ["pick", "Pick up the block and place it in the bowl, then put the bowl back", "put the red block left"]


def real_requests(fast_tok, grammar, coefficients, n: int = 6, keep_logits: bool = True) -> list[DecodeRequest]:
    rules = [None, None, SOFT, ADAPTIVE, None, None]
    windows = [(0, 0), (0, 2), (1, 4), (0, 6), (2, 1), (0, 3)]
    out = []
    for i in range(n):
        b, w = windows[i % 6]
        out.append(DecodeRequest(
            make_obs(20 + i, instruction=INSTRUCTIONS[i % 3]), fast_tok.encode(constant_chunk(i)).tolist(), b=b, w=w,
            max_len=(60, 40, 12)[i % 3] if i != 4 else 9, constraint=grammar if i % 5 else None, force_prefix=True,
            rule=rules[i % 6], coefficients=coefficients, keep_logits=keep_logits,
            sampling=Sampling(mode="sample", seed=i, first=3) if i == 3 else Sampling()))
    return out


@pytest.mark.parametrize("layout", ["training", "lerobot", "openpi"])
def test_real_rows_equal_their_single_decodes(tiny_policy, state_stats, fast_tok, grammar, coefficients, layout):
    m = Pi0FastModel(tiny_policy, layout=layout, state_q01=state_stats[0], state_q99=state_stats[1])
    reqs = real_requests(fast_tok, grammar, coefficients)
    assert len({m.prepare(r.observation).tokens.shape[1] for r in reqs}) == 3  # prompts of three lengths
    got = decode_batch(m, reqs)
    assert len({len(g.text_ids) for g in got}) > 2
    for r, g in zip(reqs, got, strict=True):
        assert_same(decode_request(m, r), g, logits_tol=TOL)


def test_real_rows_joining_a_running_batch_and_deferred_statistics(tiny_policy, state_stats, fast_tok, grammar, coefficients):
    """Rows appended to a batch whose cache is longer (masked holes), and a finished row's statistics
    computed after it left the batch (its own rows of the batch's cache), equal the single decode."""
    m = Pi0FastModel(tiny_policy, layout="training", state_q01=state_stats[0], state_q99=state_stats[1])
    reqs = real_requests(fast_tok, grammar, coefficients, n=6, keep_logits=False)
    batch = BatchDecoder(m)
    out, keys = {}, []
    for r in reqs:  # one joins after every pass
        keys.append(batch.add(r))
        out.update(batch.step())
    while len(batch):
        out.update(batch.step())
    assert any(out[k].deferred_passes for k in keys)
    for k, r in zip(keys, reqs, strict=True):
        assert_same(decode_request(m, r), out[k], logits_tol=TOL)


def test_embedded_policy_rows_equal_their_single_decodes():
    from tokensteer_policy.engine import PolicyEngine
    from tokensteer_policy.settings import PolicySettings
    from tokensteer_proto import fast

    e = PolicyEngine.from_settings(PolicySettings(backend="embedded", device="cpu"))
    tok = fast.load_blob(e.tokenizer_files, time_horizon=e.horizon, action_dim=e.action_dim)
    side = (e.image_size or (64, 64))[0]
    reqs = [DecodeRequest(make_obs(i, side=side), tok.encode(constant_chunk(i, e.horizon, e.action_dim)).tolist(), b=i % 2,
                          w=(0, 2, 4, 6)[i], max_len=120, constraint=e.grammar, force_prefix=True, keep_logits=True,
                          rule=(None, ADAPTIVE, None, SOFT)[i], coefficients=e.coefficients) for i in range(4)]
    for r, g in zip(reqs, decode_batch(e.model, reqs), strict=True):
        assert_same(decode_request(e.model, r), g, logits_tol=10 * TOL)
