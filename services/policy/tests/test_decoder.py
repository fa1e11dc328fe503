"""The decoding rule on a fake model whose logits are a fixed function of the token history."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tokensteer_policy.decoder import END_FAST_ID, GREEDY, Sampling, decode
from tokensteer_policy.grammar import FastGrammar
from tokensteer_policy.model import Vocab
from tokensteer_policy.testing import HashModel

V = 64
FAST = 40
END, BOS, PREFIX = 3, 1, (5, 6)


class FakeModel(HashModel):
    """`HashModel` (logits depend only on the history, so one-pass and step-by-step feeding must
    agree) over this file's small vocabulary."""

    def __init__(self, start=(BOS,), end_bias: float = 0.0) -> None:
        super().__init__(Vocab(size=V, fast_text_ids=np.arange(V - 1, V - 1 - FAST, -1), end_id=END,
                               prefix_ids=PREFIX, start_ids=tuple(start)), end_bias=end_bias)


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
    m1 = FakeModel()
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


@pytest.mark.parametrize("constrained", [False, True])
def test_sampling_only_the_first_tokens_is_greedy_after(constrained):
    g = FastGrammar.from_counts(np.ones(FAST, dtype=int), 12) if constrained else None
    kw = dict(max_len=30, constraint=g, force_prefix=True)
    greedy = decode(FakeModel(end_bias=-50.0), "o", **kw)
    k = 3
    sampled = [decode(FakeModel(end_bias=-50.0), "o", sampling=Sampling("sample", 2.0, seed=s, first=k), **kw) for s in range(8)]
    assert any(r.text_ids[:k] != greedy.text_ids[:k] for r in sampled)  # the first k really are sampled
    for r in sampled:
        # the rest is what greedy decoding gives once those k tokens are fixed (forced as a window)
        if all(f >= 0 for f in r.fast_ids[:k]):
            rest = decode(FakeModel(end_bias=-50.0), "o", r.fast_ids[:k].tolist(), b=0, w=k, **kw)
            assert rest.text_ids == r.text_ids
    # first=0 samples nothing: exactly the greedy decode
    assert decode(FakeModel(end_bias=-50.0), "o", sampling=Sampling("sample", seed=1, first=0), **kw).text_ids == greedy.text_ids
    with pytest.raises(ValueError):
        Sampling("sample", first=-1)


def test_sampling_only_an_episodes_first_chunks():
    rule = Sampling("sample", 2.0, seed=0, first=2, chunks=2)
    assert [rule.for_chunk(i) for i in range(4)] == [rule, rule, GREEDY, GREEDY]
    assert Sampling("sample").for_chunk(10**6).mode == "sample"  # chunks=None: every chunk
    with pytest.raises(ValueError):
        Sampling("sample", chunks=0)


@pytest.mark.parametrize("b,w", [(0, 0), (0, 2), (1, 2), (2, 3), (4, 1)])
@pytest.mark.parametrize("seed", range(6))
def test_constraint_gives_exact_coefficient_count(b, w, seed):
    rng = np.random.default_rng(seed)
    counts = rng.integers(1, 5, FAST)
    counts[rng.integers(0, FAST, 3)] = 0  # tokens that decode to nothing are never chosen
    n = 20
    g = FastGrammar.from_counts(counts, n)
    # a steering sequence that itself decodes to exactly n coefficients
    steer, tot = [], 0
    while tot < n:
        cand = [t for t in range(FAST) if 1 <= counts[t] <= n - tot and g.reach[tot + counts[t], 0]]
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
        FastGrammar.from_counts(np.array([2, 4, 0]), 5)
    g = FastGrammar.from_counts(np.array([2, 3]), 7)
    ok, end_ok = g.allowed((0, 0))
    assert ok.tolist() == [True, True] and not end_ok
    ok, end_ok = g.allowed((5, 0))
    assert ok.tolist() == [True, False] and not end_ok
    ok, end_ok = g.allowed((6, 0))
    assert not ok.any() and not end_ok
    ok, end_ok = g.allowed((7, 0))
    assert not ok.any() and end_ok
    # a forced token worth 3 is still ahead: this + 3 + rest = 7
    ok, _ = g.allowed((0, 0), forced_ahead=[1])
    assert ok.tolist() == [True, False]  # 2 + 3 + 2; 3 + 3 + 1 is impossible
    ok, _ = g.allowed((0, 0), forced_ahead=[1], free_before_window=1)
    assert ok.tolist() == [True, False]  # 2 + 2 + 3 only
    ok, end_ok = g.allowed((2, 0), forced_ahead=[1])
    assert ok.tolist() == [True, False] and not end_ok


def _byte_level_fast(seed: int = 0):
    """A byte-level BPE over FAST-like text whose characters need 1 or 2 UTF-8 bytes (as the
    public FAST tokenizer: ByteLevel BPE, coefficients shifted by min_token up to ~700)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    rng = np.random.default_rng(seed)
    texts = ["".join(chr(int(c)) for c in rng.choice([100, 110, 126, 127, 128, 129, 200, 255, 300, 700], size=20)) for _ in range(300)]
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=400, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(texts, trainer=trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tok, clean_up_tokenization_spaces=False), texts


def test_byte_level_tokens_split_characters_and_the_grammar_still_guarantees_the_count():
    from tokensteer_policy.action_codec import ActionCodec, token_bytes
    from tokensteer_proto.messages import NormStats
    from tokensteer_proto.normalize import Normalizer

    bpe, texts = _byte_level_fast()
    size = len(bpe)
    # per-token character counts do not add up: some tokens hold half a character
    assert any(bpe.decode([i]) == "\ufffd" for i in range(size))
    n = 20

    class Proc:
        bpe_tokenizer, min_token, scale, vocab_size = bpe, 0, 10.0, size

    codec = ActionCodec(Proc, 4, 5, Normalizer("identity", NormStats(), 5))
    assert len(token_bytes(bpe, size)) == size
    g = codec.grammar()
    assert g.valid[1].any() and not np.array_equal(g.valid[0], g.valid[1])  # continuation-only tokens exist

    def ByteModel():
        return HashModel(Vocab(size=size + 10, fast_text_ids=np.arange(size + 9, 9, -1), end_id=3, prefix_ids=PREFIX,
                               start_ids=(BOS,)))

    bad_unconstrained = 0
    for seed in range(12):
        steer = bpe(texts[seed])["input_ids"]
        for b, w in ((0, 0), (0, 2), (1, 2)):
            m = ByteModel()
            s = Sampling(mode="sample", seed=seed)
            r = decode(m, ("o", seed), steer, b=b, w=w, max_len=60, constraint=g, sampling=s)
            assert r.well_formed == (True, None), r.stop
            d = codec.decode(r.action_fast_ids)
            assert d.valid, d.reason
            assert len(bpe.decode(r.action_fast_ids)) == n
            free = decode(ByteModel(), ("o", seed), steer, b=b, w=w, max_len=60, constraint=None, sampling=s, force_prefix=True)
            bad_unconstrained += not (free.well_formed[0] and codec.decode(free.action_fast_ids).valid)
    assert bad_unconstrained > 0
