"""The steering decoder over LeRobot's real π0-FAST classes (tiny random weights, real loading path)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from tokensteer_policy.decoder import Sampling, decode
from tokensteer_policy.lerobot_backend import CheckpointError, Pi0FastModel, load_policy
from tokensteer_policy.testing import constant_chunk, make_obs
from tokensteer_policy.policy_dir import weights_file

TOL = 1e-4


def model(policy, stats, layout="training", **kw):
    return Pi0FastModel(policy, layout=layout, state_q01=stats[0], state_q99=stats[1], **kw)


def steering(fast_tok, seed=0):
    return fast_tok.encode(constant_chunk(seed)).tolist()


@pytest.mark.parametrize("constrained", [False, True])
@pytest.mark.parametrize("b,w", [(0, 0), (0, 2), (1, 3)])
def test_every_step_equals_training_forward(tiny_policy, state_stats, fast_tok, grammar, constrained, b, w):
    m = model(tiny_policy, state_stats)
    obs = make_obs(1)
    steer = steering(fast_tok, 1)
    r = decode(m, obs, steer, b=b, w=w, max_len=40, constraint=grammar if constrained else None,
               force_prefix=True, keep_logits=True)
    block = [m.bos_id, *r.prefix_ids, *r.text_ids]
    ref = m.teacher_forced_logits(obs, block)
    got = torch.stack(r.logits)
    assert got.shape == ref[: len(block) - 1].shape
    torch.testing.assert_close(got, ref[: len(block) - 1], atol=TOL, rtol=0)
    # forced positions hold the forced ids
    span = r.fast_ids.tolist()
    assert r.forced.sum() == r.window_width == min(w, len(steer) - b)
    assert span[b : b + r.window_width] == steer[b : b + r.window_width]
    # free positions are the greedy choice (masked when constrained)
    for i, f in enumerate(r.forced):
        if not f:
            row = r.logits[len(r.prefix_ids) + i]
            if not constrained:
                assert r.text_ids[i] == int(torch.argmax(row))


def test_one_pass_equals_step_by_step(tiny_policy, state_stats, fast_tok):
    class Stepwise(Pi0FastModel):
        passes = 0

        def extend(self, state, token_ids):
            type(self).passes += len(token_ids)
            return torch.cat([super(Stepwise, self).extend(state, [t]) for t in token_ids])

    steer = steering(fast_tok, 2)
    obs = make_obs(2)
    one = decode(model(tiny_policy, state_stats), obs, steer, b=0, w=6, max_len=30, force_prefix=True, keep_logits=True)
    step = Stepwise(tiny_policy, layout="training", state_q01=state_stats[0], state_q99=state_stats[1])
    two = decode(step, obs, steer, b=0, w=6, max_len=30, force_prefix=True, keep_logits=True)
    assert one.text_ids == two.text_ids
    assert one.forward_passes + 8 == 1 + Stepwise.passes  # BOS + prefix + 6 forced tokens in one pass
    torch.testing.assert_close(torch.stack(one.logits), torch.stack(two.logits), atol=TOL, rtol=0)


@pytest.mark.parametrize("seed", [0, 3])
def test_lerobot_layout_reproduces_lerobot_decode_exactly(tiny_policy, state_stats, seed):
    m = model(tiny_policy, state_stats, layout="lerobot")
    obs = make_obs(seed)
    r = decode(m, obs, w=0, max_len=60, constraint=None, force_prefix=False, keep_logits=True)
    ours = r.prefix_ids + r.text_ids
    seen: list[torch.Tensor] = []
    hook = m.lm_head.register_forward_hook(lambda _m, _i, out: seen.append(out.detach()[0, -1]))
    try:
        ref = m.lerobot_decode(obs, len(ours))
    finally:
        hook.remove()
    assert ours == ref[: len(ours)]
    assert all(torch.equal(a, b) for a, b in zip(r.logits, seen, strict=True))  # bit for bit


def test_bos_layout_differs_from_training(tiny_policy, state_stats):
    """LeRobot 0.6.1 decodes with BOS inside the bidirectional prompt block; its training forward
    puts BOS first in the causal action block. Same tokens, different logits."""
    obs = make_obs(4)
    lr = decode(model(tiny_policy, state_stats, "lerobot"), obs, max_len=20, force_prefix=True, keep_logits=True)
    tr = model(tiny_policy, state_stats, "training")
    block = [tr.bos_id, *lr.prefix_ids, *lr.text_ids]
    ref = tr.teacher_forced_logits(obs, block)[: len(block) - 1]
    gap = (torch.stack(lr.logits) - ref).abs().max().item()
    assert gap > 100 * TOL, gap


def test_constraint_makes_every_decode_valid(tiny_policy, state_stats, fast_tok, codec, grammar):
    m = model(tiny_policy, state_stats)
    steer = steering(fast_tok, 5)
    bad_free = 0
    runs = 0
    for seed in range(4):
        obs = make_obs(10 + seed)
        for b, w in ((0, 0), (0, 2), (2, 2)):
            s = Sampling(mode="sample", temperature=1.0, seed=seed)
            r = decode(m, obs, steer, b=b, w=w, max_len=100, constraint=grammar, sampling=s)
            assert r.well_formed == (True, None)
            d = codec.decode(r.action_fast_ids)
            assert d.valid, d.reason
            assert d.actions.shape == (10, 8) and np.isfinite(d.actions).all()
            free = decode(m, obs, steer, b=b, w=w, max_len=100, constraint=None, sampling=s, force_prefix=True)
            runs += 1
            bad_free += (not free.well_formed[0]) or (not codec.decode(free.action_fast_ids).valid)
    assert bad_free >= runs // 2  # the random model emits garbage when unconstrained


def test_strict_loading(tiny_ckpt, tmp_path):
    from safetensors.torch import load_file, save_file

    bad = tmp_path / "bad"
    shutil.copytree(tiny_ckpt.root, bad)
    weights = weights_file(bad)
    sd = load_file(weights)
    key = next(k for k in sd if "layers.0.mlp" in k)
    save_file({k: v for k, v in sd.items() if k != key}, weights)
    with pytest.raises(CheckpointError, match="missing"):
        load_policy(bad, tiny_ckpt.text_tokenizer, tiny_ckpt.fast_tokenizer, device="cpu")
    sd[key] = torch.zeros(3, 3)
    save_file(sd, weights)
    with pytest.raises(CheckpointError):
        load_policy(bad, tiny_ckpt.text_tokenizer, tiny_ckpt.fast_tokenizer, device="cpu")
    weights.unlink()
    with pytest.raises(CheckpointError, match=weights.name):
        load_policy(bad, tiny_ckpt.text_tokenizer, tiny_ckpt.fast_tokenizer, device="cpu")


def test_fast_mapping_and_chunks_agree_with_lerobot(tiny_policy, state_stats, fast_tok, codec, grammar):
    """Our FAST id <-> text id map is LeRobot's, and LeRobot's own detokenizer turns our constrained
    decode into the same (normalised) chunk our strict codec gives."""
    m = model(tiny_policy, state_stats)
    text = torch.as_tensor(m.vocab.fast_text_ids)
    assert torch.equal(tiny_policy._paligemma_tokens_to_act_tokens(text), torch.arange(m.vocab.fast_size))
    for seed in range(3):
        r = decode(m, make_obs(20 + seed), steering(fast_tok, seed), b=0, w=2, max_len=100, constraint=grammar,
                   sampling=Sampling(mode="sample", seed=seed))
        ours = codec.decode(r.action_fast_ids)
        assert ours.valid
        theirs = tiny_policy.detokenize_actions(torch.tensor(r.prefix_ids + r.text_ids), 10, 8)
        np.testing.assert_allclose(theirs.numpy(), ours.normalized, atol=1e-5)
        np.testing.assert_allclose(fast_tok.decode(r.action_fast_ids), ours.normalized, atol=1e-12)


def test_bfloat16_loads_strictly_and_decodes_valid_chunks(tiny_ckpt, state_stats, codec, grammar):
    pol = load_policy(tiny_ckpt.root, tiny_ckpt.text_tokenizer, tiny_ckpt.fast_tokenizer, device="cpu", dtype="bfloat16")
    m = model(pol, state_stats)
    assert m.bf16
    r = decode(m, make_obs(30), max_len=100, constraint=grammar)
    assert codec.decode(r.action_fast_ids).valid
    lr = model(pol, state_stats, "lerobot")
    r = decode(lr, make_obs(31), max_len=30, force_prefix=False)
    ours = r.prefix_ids + r.text_ids
    assert ours == lr.lerobot_decode(make_obs(31), len(ours))[: len(ours)]


def test_openpi_layout_equals_a_training_forward_without_the_second_bos(tiny_policy, state_stats, fast_tok, grammar):
    """openpi's layout: no BOS before `Action:`; the prompt's last position predicts `Action`. With
    contiguous positions (position_skip=0) it is the training forward of that block; openpi's own
    sampler skips one position after the prefill (the default), which changes every later logit."""
    m = model(tiny_policy, state_stats, "openpi", position_skip=0)
    assert m.vocab.start_ids == () and model(tiny_policy, state_stats, "openpi").position_skip == 1
    obs = make_obs(8)
    r = decode(m, obs, steering(fast_tok, 8), b=1, w=2, max_len=60, constraint=grammar, keep_logits=True)
    block = [*r.prefix_ids, *r.text_ids]
    ref = m.teacher_forced_logits(obs, block)  # row j predicts block[j+1]
    torch.testing.assert_close(torch.stack(r.logits[1:]), ref[: len(block) - 1], atol=TOL, rtol=0)
    skip = model(tiny_policy, state_stats, "openpi")
    (s0, first0), (s1, first1) = m.prefill(obs), skip.prefill(obs)
    torch.testing.assert_close(first1, first0, atol=0, rtol=0)  # the prefill is the same
    assert (skip.extend(s1, block[:6]) - m.extend(s0, block[:6])).abs().max() > 1e-3  # the decoded positions are not


def test_prompt_follows_openpi_and_the_state_normalisation(tiny_policy):
    q01, q99 = np.zeros(8), np.ones(8)
    state = np.array([-0.5, 0.0, 0.5, 1.0, 1.5, 0.26, 0.76, 0.5])
    lerobot_like = Pi0FastModel(tiny_policy, state_q01=q01, state_q99=q99, state_clip=False)
    p = lerobot_like.prompt("Pick_up the Block", state)
    bins = np.digitize(state * 2 - 1, bins=np.linspace(-1, 1, 257)[:-1]) - 1
    assert p == f"Task: pick up the block, State: {' '.join(map(str, bins))};\n"
    assert p.split("State: ")[1].split()[0] == "-1"  # below q01, as LeRobot and openpi write it
    clipped = Pi0FastModel(tiny_policy, state_q01=q01, state_q99=q99).prompt("x", state)
    assert clipped.split("State: ")[1].split()[0] == "0"
    ms = Pi0FastModel(tiny_policy, state_mean=np.full(8, 0.5), state_std=np.full(8, 0.5), state_clip=False)
    assert ms.prompt("x", state) == p.replace("pick up the block", "x")
