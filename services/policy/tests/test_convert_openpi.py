"""The openpi → LeRobot converter against openpi's own numbers (`shared/fixtures/openpi_pi0fast_tiny`).

The fixture is a tiny π0-FAST built, run and decoded by openpi's JAX code; its README says what each
array is. Here: its checkpoint converts and loads strictly; the converted model's image embeddings
and teacher-forced logits equal openpi's (float32, atol 1e-4); the decoder in openpi's layout
reproduces openpi's 256 greedy ids exactly (and, with contiguous positions, the other sequence the
fixture records); the service builds openpi's prompt ids from the raw observation; Token Steering
forces and decodes on the converted model as on the tiny stand-in.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tokensteer_policy.decoder import decode  # noqa: E402
from tokensteer_policy.rules import Sampling  # noqa: E402


@pytest.fixture(scope="module")
def ref(openpi_fixture):
    return np.load(openpi_fixture / "reference.npz")


@pytest.fixture(scope="module")
def raw(openpi_fixture):
    return np.load(openpi_fixture / "inputs.npz"), json.loads((openpi_fixture / "inputs.json").read_text())


@pytest.fixture(scope="module")
def engine(converted_openpi):
    from tokensteer_policy.engine import PolicyEngine
    from tokensteer_policy.settings import PolicySettings

    return PolicyEngine.from_settings(PolicySettings(backend="checkpoint", policy_dir=converted_openpi.dst, device="cpu"))


@pytest.fixture(scope="module")
def core(engine):
    return engine.model.core


def _images(raw_inputs, device="cpu"):
    """openpi's three camera slots as the model sees them: exterior, a black image, wrist; x/255·2−1."""
    ext, wrist = raw_inputs["exterior_image_1_left"], raw_inputs["wrist_image_left"]
    out = []
    for img in (ext, np.zeros_like(ext), wrist):
        t = torch.from_numpy(img.astype(np.float32) / 255.0 * 2.0 - 1.0).permute(2, 0, 1)[None].to(device)
        out.append(t)
    return out, [torch.ones(1, dtype=torch.bool) for _ in out]


def test_fixture_converts_and_loads_strictly(converted_openpi, engine):
    from tokensteer_policy.source import read_source

    r = converted_openpi
    assert r.tensors == 44 and r.loaded_strictly and not r.full_size and r.disk_dtypes == ["float32"]
    assert r.parameters == 8_263_776 + 257_152 * 32  # openpi's count + the untied lm_head
    src = read_source(r.checkpoint)
    assert (src.kind, src.layout, src.position_skip, src.standin_tokenizers) == ("openpi", "openpi", 1, True)
    model = engine.model  # loaded through the service's strict loader (verify_weights)
    assert (model.layout, model.position_skip, model.state_clip) == ("openpi", 1, False)
    pg = model.core.paligemma_with_expert.paligemma
    assert torch.equal(pg.lm_head.weight, pg.model.language_model.embed_tokens.weight)  # openpi's tied embedding


def test_stats_carry_openpi_quantile_epsilon(converted_openpi, openpi_fixture):
    theirs = json.loads((openpi_fixture / "assets/droid/norm_stats.json").read_text())["norm_stats"]
    ours = json.loads((converted_openpi.checkpoint / "stats.json").read_text())
    for o, t in (("action", "actions"), ("observation.state", "state")):
        np.testing.assert_array_equal(ours[o]["q01"], theirs[t]["q01"])
        np.testing.assert_allclose(np.subtract(ours[o]["q99"], theirs[t]["q99"]), 1e-6, rtol=1e-6)


def test_prompt_and_state_bins_from_the_raw_observation_are_openpis(engine, ref, raw):
    from tokensteer_proto.messages import Observation

    inputs, meta = raw
    obs = Observation.now("test", 0, episode_id="ep", step=0, exterior_image=inputs["exterior_image_1_left"],
                          wrist_image=inputs["wrist_image_left"], joint_position=inputs["joint_position"].astype(np.float64),
                          gripper_position=float(inputs["gripper_position"][0]), instruction=meta["prompt"])
    p = engine.model.prepare(obs)
    assert p.prompt == str(ref["prefix_text"])
    assert p.tokens[0].tolist() == ref["prefix_token_ids"].tolist()
    assert all(bool(m.all()) for m in p.img_masks)  # the black exterior-2 slot is present, mask True
    want, _ = _images(inputs)
    for got, exp in zip(p.images, want, strict=True):
        torch.testing.assert_close(got, exp, atol=1e-6, rtol=0)


def test_image_embeddings_match_openpi(core, ref, raw):
    images, _ = _images(raw[0])
    with torch.no_grad():
        emb = torch.cat([core.paligemma_with_expert.embed_image(img)[0] for img in images]).numpy()
    diff = np.abs(emb - ref["image_embeddings"].reshape(emb.shape)).max()
    print(f"image embeddings: max |ours - openpi| = {diff:.2e}")
    assert diff < 1e-4


def test_teacher_forced_logits_match_openpi(core, ref, raw):
    from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

    tok, mask, ar = ref["tf_tokenized_prompt"], ref["tf_tokenized_prompt_mask"], ref["tf_token_ar_mask"]
    n_prefix, n_valid = int(np.sum(mask & (ar == 0))), int(np.sum(mask))
    images, img_masks = _images(raw[0])
    prefix = torch.tensor(tok[None, :n_prefix], dtype=torch.long)
    post = torch.tensor(tok[None, n_prefix:n_valid], dtype=torch.long)
    with torch.no_grad():
        embs, pad, att, _, _ = core.embed_prefix_fast(images, img_masks, prefix, torch.ones_like(prefix, dtype=torch.bool),
                                                      fast_action_tokens=post, fast_action_masks=torch.ones_like(post, dtype=torch.bool))
        (out, _), _ = core.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(att, dtype=embs.dtype), position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None, inputs_embeds=[embs, None], use_cache=False, adarms_cond=[None, None])
        logits = core.paligemma_with_expert.paligemma.lm_head(out[0, torch.as_tensor(ref["tf_seq_positions"])]).double().numpy()
    subset = np.abs(logits[:, ref["vocab_subset_ids"]] - ref["tf_logits_subset"]).max()
    full = np.abs(logits[ref["tf_full_rows"]] - ref["tf_logits_full"]).max()
    print(f"teacher-forced logits: max |ours - openpi| = {subset:.2e} (subset), {full:.2e} (full rows)")
    assert subset < 1e-4 and full < 1e-4
    assert logits.argmax(-1).tolist() == ref["tf_argmax"].tolist()
    lse = np.log(np.exp(logits - logits.max(-1, keepdims=True)).sum(-1)) + logits.max(-1)
    np.testing.assert_allclose(lse, ref["tf_logsumexp"], atol=1e-4)
    ce = float(np.mean(lse - logits[np.arange(len(logits)), ref["tf_targets"]]))
    assert abs(ce - float(ref["tf_loss_openpi"])) < 1e-4


def _greedy(engine, ref, raw, position_skip):
    """256 free greedy steps (no constraint, no forced prefix) on openpi's recorded prefix ids."""
    from tokensteer_policy.lerobot_backend import Pi0FastModel, Prepared

    model = Pi0FastModel(engine.model.policy, layout="openpi", state_clip=False, position_skip=position_skip)
    images, img_masks = _images(raw[0])
    ids = torch.tensor(ref["prefix_token_ids"][None], dtype=torch.long)
    prepared = Prepared(images, img_masks, ids, torch.ones_like(ids, dtype=torch.bool), str(ref["prefix_text"]))
    n = int(ref["greedy_steps"])
    r = decode(model, prepared, sampling=Sampling(), max_len=n - len(model.vocab.prefix_ids), constraint=None,
               force_prefix=False)
    return np.array(r.prefix_ids + r.text_ids)


def test_greedy_ids_equal_openpis_with_its_skipped_position(engine, ref, raw):
    assert int(ref["decode_prefill_len"]) == 3 * 256 + len(ref["prefix_token_ids"])
    ids = _greedy(engine, ref, raw, position_skip=1)  # the openpi layout's default
    assert len(ids) == 256 and ids.tolist() == ref["greedy_ids"].tolist()


def test_contiguous_positions_give_the_other_sequence_and_part_at_step_12(engine, ref, raw):
    ids = _greedy(engine, ref, raw, position_skip=0)
    assert ids.tolist() == ref["greedy_ids_contiguous_positions"].tolist()
    assert int(np.argmax(ids != ref["greedy_ids"])) == 12


def test_token_steering_forces_and_decodes_on_the_converted_model(engine):
    from tokensteer_policy.testing import constant_chunk, make_obs
    from tokensteer_proto import fast

    tok = fast.load_blob(dict(engine.tokenizer_files), time_horizon=engine.horizon, action_dim=engine.action_dim)
    steering = tok.encode(constant_chunk(5, amp=0.4)).tolist()
    obs = make_obs(2, side=224)
    free = engine.infer(obs)
    steered = engine.infer(obs, steering, b=0, w=2)
    assert free.chunk.valid and steered.chunk.valid, (free.chunk.reason, steered.chunk.reason)
    assert steered.result.fast_ids[:2].tolist() == steering[:2]
    assert steered.result.forced[:2].all() and not steered.result.forced[2:].any()
    assert steered.chunk.actions.shape == (10, 8) and np.all(np.isfinite(steered.chunk.actions))
    assert steered.result.fast_ids.tolist() != free.result.fast_ids.tolist()
    whole = engine.infer(obs, steering, b=0, w=len(steering))  # every token forced: the steering chunk itself
    np.testing.assert_allclose(whole.chunk.normalized, tok.decode(steering), atol=1e-12)


def test_settings_override_the_checkpoints_layout(converted_openpi):
    from tokensteer_policy.engine import PolicyEngine
    from tokensteer_policy.settings import PolicySettings

    e = PolicyEngine.from_settings(PolicySettings(backend="checkpoint", policy_dir=converted_openpi.dst, device="cpu",
                                                  layout="training"))
    assert (e.model.layout, e.model.position_skip, e.model.vocab.start_ids) == ("training", 0, (e.model.bos_id,))
    e = PolicyEngine.from_settings(PolicySettings(backend="checkpoint", policy_dir=converted_openpi.dst, device="cpu",
                                                  position_skip=0))
    assert (e.model.layout, e.model.position_skip) == ("openpi", 0)
