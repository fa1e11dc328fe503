"""Warm starts across an image-geometry change (tokensteer.training.transplant), on real tiny π0-FAST models."""

from __future__ import annotations

import pytest
import torch

from tokensteer.training.transplant import TransplantError, resize_patch_kernel, resize_position_embedding, transplant
from tokensteer_policy.tiny import TinyArch, build_text_tokenizer, build_tiny_policy, random_chunks
from tokensteer_proto.fast import FastTokenizer


@pytest.fixture(scope="module")
def tokenizers(tmp_path_factory):
    root = tmp_path_factory.mktemp("tok")
    fast = FastTokenizer.fit(random_chunks(200, 10, 8), scale=10.0, vocab_size=128)
    fast_dir = fast.save(root / "fast")
    return build_text_tokenizer(root / "text", 1024, fast.vocab_size), fast_dir


def _policy(tokenizers, seed, **arch):
    text, fast = tokenizers
    return build_tiny_policy(TinyArch(vocab_size=1024, **arch), text, fast, seed)


def test_a_new_grid_keeps_every_other_weight_and_resamples_the_two_geometric_ones(tokenizers):
    src = _policy(tokenizers, 0, image_size=64, patch_size=16)
    dst = _policy(tokenizers, 1, image_size=96, patch_size=12)
    resampled = transplant(dst, src.state_dict(), report=lambda _: None)
    assert sorted(k.rsplit(".", 2)[-2] for k in resampled) == ["patch_embedding", "position_embedding"]
    have, had = dst.state_dict(), src.state_dict()
    for key in had:
        if key not in resampled:
            assert torch.equal(have[key], had[key]), key
    pos = next(k for k in resampled if "position_embedding" in k)
    assert had[pos].shape[0] == 16 and have[pos].shape[0] == 64  # 4 x 4 -> 8 x 8 patches


def test_the_resized_kernel_answers_a_uniform_patch_as_before():
    kernel = torch.randn(8, 3, 16, 16)
    small = resize_patch_kernel(kernel, 12)
    patch = torch.full((3,), 0.7)
    before = (kernel * patch[None, :, None, None]).sum((1, 2, 3))
    after = (small * patch[None, :, None, None]).sum((1, 2, 3))
    torch.testing.assert_close(after, before, rtol=1e-5, atol=1e-4)


def test_a_constant_position_table_stays_constant():
    table = torch.ones(16, 5) * torch.arange(5.0)
    torch.testing.assert_close(resize_position_embedding(table, 64), torch.ones(64, 5) * torch.arange(5.0))
    with pytest.raises(TransplantError, match="square"):
        resize_position_embedding(table, 60)


def test_another_width_is_refused_and_nothing_is_loaded(tokenizers):
    src = _policy(tokenizers, 0, image_size=64, patch_size=16)
    dst = _policy(tokenizers, 1, image_size=64, patch_size=16, width=96, mlp_dim=128, num_heads=3)
    before = {k: v.clone() for k, v in dst.state_dict().items()}
    with pytest.raises(TransplantError, match="cannot become"):
        transplant(dst, src.state_dict(), report=lambda _: None)
    assert all(torch.equal(before[k], v) for k, v in dst.state_dict().items())


def test_a_deeper_network_grows_identity_layers_and_computes_what_the_source_did(tokenizers):
    from tokensteer_policy.lerobot_backend import Pi0FastModel
    from tokensteer_policy.testing import make_obs

    src = _policy(tokenizers, 0, image_size=64, patch_size=16, depth=2, vision_depth=1)
    dst = _policy(tokenizers, 1, image_size=64, patch_size=16, depth=4, vision_depth=2)
    grown = transplant(dst, src.state_dict(), report=lambda _: None)
    layers = {k.split(".layers.")[0].rsplit(".", 1)[-1] + k.split(".layers.")[1].split(".")[0] for k in grown}
    assert layers == {"language_model2", "language_model3", "encoder1"}
    have = dst.state_dict()
    assert all(not have[k].any() for k in grown if any(p in k for p in ("o_proj", "down_proj", "out_proj", "fc2")))
    q = next(k for k in grown if k.endswith("language_model.layers.3.self_attn.q_proj.weight"))
    assert have[q].any()  # a copy of the last layer, not zeros: its gradients flow once its output moves

    obs = make_obs(3, side=64)
    stats = dict(state_q01=-torch.ones(8).numpy(), state_q99=torch.ones(8).numpy())
    with torch.no_grad():
        _, before = Pi0FastModel(src.eval(), **stats).prefill(obs)
        _, after = Pi0FastModel(dst.eval(), **stats).prefill(obs)
    torch.testing.assert_close(after, before, rtol=1e-5, atol=1e-5)
