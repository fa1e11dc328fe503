"""The openpi → LeRobot mapping at shapes the fixture does not have, and the converter's refusals.

- Full size (π0-FAST-DROID: gemma_2b + So400m/14): the mapping produces exactly LeRobot 0.6.1's
  604 `PI0FastPytorch` names and shapes, checked on the meta device (no weights allocated).
- A tiny shape this test builds itself, with heads·head_dim ≠ width, three LLM layers, two vision
  layers, bfloat16 on disk and training-written `.value` keys, written as an orbax OCDBT tree with
  tensorstore, converted, and checked against a forward pass computed here in numpy from openpi's
  own parameter layout (its einsum conventions, RoPE, RMSNorm with 1 + scale, tanh GELU).
- Bad input raises ConversionError and leaves nothing at the destination.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tokensteer_policy.convert import ConversionError, convert_openpi  # noqa: E402
from tokensteer_policy.convert.mapping import FULL_SIZE, OpenpiShapes, plan  # noqa: E402
from tokensteer_policy.convert.orbax import OrbaxTree, write_tree  # noqa: E402

OWN = OpenpiShapes(width=24, depth=3, mlp_dim=40, num_heads=3, num_kv_heads=1, head_dim=16, vocab_size=640,
                   vision_width=12, vision_depth=2, vision_heads=2, vision_mlp=20, patch_size=14, image_size=28)
"""heads·head_dim = 48 ≠ width 24: the o-projection is not square."""

STATS = {"norm_stats": {k: {"mean": [0.0] * 8, "std": [1.0] * 8, "q01": [-1.0] * 8, "q99": [1.0] * 8}
                        for k in ("state", "actions")}}


def test_full_size_mapping_is_lerobots_604_names_and_shapes_on_the_meta_device(tmp_path):
    from tokensteer_policy.convert.openpi import architecture_of, droid_config
    from tokensteer_policy.convert.verify import check_targets, expected_shapes

    assert architecture_of(FULL_SIZE) is None  # LeRobot's own gemma_2b + So400m, no override
    want = expected_shapes(droid_config(None, tmp_path, tmp_path), None)
    targets = plan(FULL_SIZE)
    assert len(want) == 604 and len(targets) == 604 and len({t.key for t in targets}) == 604
    check_targets(((t.key, t.shape) for t in targets), want)  # raises on any difference
    openpi = sum(math.prod(s) for s in FULL_SIZE.leaf_shapes().values())
    lerobot = sum(math.prod(s) for s in want.values())
    assert len(FULL_SIZE.leaf_shapes()) == 32 and {t.leaf for t in targets} == set(FULL_SIZE.leaf_shapes())  # every leaf used
    assert round(openpi / 1e9, 2) == 2.92 and round(lerobot / 1e9, 2) == 3.45
    assert lerobot - openpi == FULL_SIZE.vocab_size * FULL_SIZE.width  # the untied lm_head


def _random_tree(s: OpenpiShapes, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in s.leaf_shapes().items():
        fan_in = shape[-2] if len(shape) >= 2 else 1
        scale = 0.1 if ("scale" in name or "bias" in name) else 1.0 / math.sqrt(fan_in)
        out[name] = (rng.normal(size=shape) * scale).astype(np.float32)
    out["llm/embedder/input_embedding"] *= 2.0
    return out


def test_mapping_of_each_projection_is_openpis_einsum():
    tree = _random_tree(OWN)
    by_key = {t.key.rsplit("layers.", 1)[-1]: t for t in plan(OWN) if "language_model.layers.1." in t.key}
    rng = np.random.default_rng(1)
    x = rng.normal(size=OWN.width)
    w = lambda part, leaf: by_key[part].transform(tree[leaf][1])  # noqa: E731 - layer 1
    q = np.einsum("d,ndh->nh", x, tree["llm/layers/attn/q_einsum/w"][1])
    np.testing.assert_allclose(w("1.self_attn.q_proj.weight", "llm/layers/attn/q_einsum/w") @ x, q.reshape(-1), atol=1e-5)
    k = np.einsum("d,kdh->kh", x, tree["llm/layers/attn/kv_einsum/w"][1, 0])
    np.testing.assert_allclose(w("1.self_attn.k_proj.weight", "llm/layers/attn/kv_einsum/w") @ x, k.reshape(-1), atol=1e-5)
    enc = rng.normal(size=(OWN.num_heads, OWN.head_dim))
    o = np.einsum("nh,nhd->d", enc, tree["llm/layers/attn/attn_vec_einsum/w"][1])
    np.testing.assert_allclose(w("1.self_attn.o_proj.weight", "llm/layers/attn/attn_vec_einsum/w") @ enc.reshape(-1), o, atol=1e-5)
    # the formula that moves the width axis first does not even give o_proj's shape here
    wrong = tree["llm/layers/attn/attn_vec_einsum/w"][1].transpose(2, 0, 1).reshape(OWN.num_heads * OWN.head_dim, OWN.width)
    assert wrong.shape != by_key["1.self_attn.o_proj.weight"].shape


# ----- an independent numpy forward of openpi's π0-FAST prefix (SigLIP + Gemma, bidirectional) ----
def _gelu(x):
    return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))


def _layer_norm(x, scale, bias, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps) * scale + bias


def _rms(x, scale, eps=1e-6):
    return x / np.sqrt((x**2).mean(-1, keepdims=True) + eps) * (1 + scale)


def _softmax(z):
    z = z - z.max(-1, keepdims=True)
    return np.exp(z) / np.exp(z).sum(-1, keepdims=True)


def _rope(x, pos, max_wavelength=10_000):
    half = x.shape[-1] // 2
    timescale = max_wavelength ** (2 * np.arange(half) / x.shape[-1])
    angle = pos[:, None, None] / timescale[None, None, :]
    x1, x2 = x[..., :half], x[..., half:]
    return np.concatenate([x1 * np.cos(angle) - x2 * np.sin(angle), x2 * np.cos(angle) + x1 * np.sin(angle)], -1)


def _openpi_prefix_logits(p: dict[str, np.ndarray], s: OpenpiShapes, image: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Logits at every prefix position, from openpi's parameter tree, in float64."""
    p = {k: v.astype(np.float64) for k, v in p.items()}
    g = s.image_size // s.patch_size
    patches = image.reshape(g, s.patch_size, g, s.patch_size, 3).transpose(0, 2, 1, 3, 4).reshape(g * g, -1)
    x = patches @ p["img/embedding/kernel"].reshape(-1, s.vision_width) + p["img/embedding/bias"] + p["img/pos_embedding"][0]
    enc, att = "img/Transformer/encoderblock/", "img/Transformer/encoderblock/MultiHeadDotProductAttention_0/"
    for i in range(s.vision_depth):
        y = _layer_norm(x, p[enc + "LayerNorm_0/scale"][i], p[enc + "LayerNorm_0/bias"][i])
        q, k, v = (np.einsum("td,dnh->tnh", y, p[f"{att}{n}/kernel"][i]) + p[f"{att}{n}/bias"][i] for n in ("query", "key", "value"))
        a = _softmax(np.einsum("tnh,snh->nts", q, k) / math.sqrt(q.shape[-1]))
        x = x + np.einsum("tnh,nhd->td", np.einsum("nts,snh->tnh", a, v), p[att + "out/kernel"][i]) + p[att + "out/bias"][i]
        y = _layer_norm(x, p[enc + "LayerNorm_1/scale"][i], p[enc + "LayerNorm_1/bias"][i])
        h = _gelu(y @ p[enc + "MlpBlock_0/Dense_0/kernel"][i] + p[enc + "MlpBlock_0/Dense_0/bias"][i])
        x = x + h @ p[enc + "MlpBlock_0/Dense_1/kernel"][i] + p[enc + "MlpBlock_0/Dense_1/bias"][i]
    x = _layer_norm(x, p["img/Transformer/encoder_norm/scale"], p["img/Transformer/encoder_norm/bias"])
    img = x @ p["img/head/kernel"] + p["img/head/bias"]
    emb = p["llm/embedder/input_embedding"]
    x = np.concatenate([img, emb[ids] * math.sqrt(s.width)])
    pos = np.arange(len(x), dtype=np.float64)
    L = "llm/layers/"
    for i in range(s.depth):
        y = _rms(x, p[L + "pre_attention_norm/scale"][i])
        q = _rope(np.einsum("td,ndh->tnh", y, p[L + "attn/q_einsum/w"][i]), pos) * s.head_dim**-0.5
        k = _rope(np.einsum("td,kdh->tkh", y, p[L + "attn/kv_einsum/w"][i, 0]), pos)
        v = np.einsum("td,kdh->tkh", y, p[L + "attn/kv_einsum/w"][i, 1])
        rep = s.num_heads // s.num_kv_heads
        k, v = np.repeat(k, rep, axis=1), np.repeat(v, rep, axis=1)
        a = _softmax(np.einsum("tnh,snh->nts", q, k))  # the prefix is bidirectional
        x = x + np.einsum("tnh,nhd->td", np.einsum("nts,snh->tnh", a, v), p[L + "attn/attn_vec_einsum/w"][i])
        y = _rms(x, p[L + "pre_ffw_norm/scale"][i])
        gate = p[L + "mlp/gating_einsum"][i]
        x = x + (_gelu(y @ gate[0]) * (y @ gate[1])) @ p[L + "mlp/linear"][i]
    return _rms(x, p["llm/final_norm/scale"]) @ emb.T


def test_own_tiny_shape_in_bf16_with_training_keys_converts_and_matches_a_numpy_forward(tmp_path):
    import ml_dtypes
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPytorch
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.common.vla_utils import prepare_attention_masks_4d
    from safetensors.torch import load_file

    from tokensteer_policy.policy_dir import read_arch
    from tokensteer_policy.tiny import architecture

    tree = _random_tree(OWN, seed=3)
    src = tmp_path / "openpi_ckpt"
    write_tree(src / "params", tree.items(), dtype="bfloat16", training_keys=True)
    (src / "assets" / "droid").mkdir(parents=True)
    (src / "assets" / "droid" / "norm_stats.json").write_text(json.dumps(STATS))
    read = OrbaxTree(src / "params")
    assert {leaf.dtype for leaf in read.leaves.values()} == {"bfloat16"}
    assert all(leaf.key.endswith(".value") for leaf in read.leaves.values())

    report = convert_openpi(src, tmp_path / "out")
    assert report.loaded_strictly and report.shapes == OWN and report.tensors == len(plan(OWN))
    ckpt = report.checkpoint
    arch = read_arch(ckpt)
    assert (arch.num_heads * arch.head_dim, arch.width, arch.depth) == (48, 24, 3)
    with architecture(arch):
        model = PI0FastPytorch(PreTrainedConfig.from_pretrained(ckpt, local_files_only=True)).eval()
    state = {k.removeprefix("model."): v for k, v in load_file(str(ckpt / "model.safetensors")).items()}
    model.load_state_dict(state, strict=True)

    on_disk = {k: v.astype(ml_dtypes.bfloat16).astype(np.float32) for k, v in tree.items()}  # what the tree holds
    rng = np.random.default_rng(4)
    image = rng.uniform(-1, 1, (OWN.image_size, OWN.image_size, 3))
    ids = rng.integers(4, OWN.vocab_size, 7)
    want = _openpi_prefix_logits(on_disk, OWN, image, ids)
    with torch.no_grad():
        img = torch.tensor(image, dtype=torch.float32).permute(2, 0, 1)[None]
        tok = torch.tensor(ids[None], dtype=torch.long)
        embs, pad, att, _, _ = model.embed_prefix_fast([img], [torch.ones(1, dtype=torch.bool)], tok, torch.ones_like(tok, dtype=torch.bool))
        (out, _), _ = model.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(att, dtype=embs.dtype), position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None, inputs_embeds=[embs, None], use_cache=False, adarms_cond=[None, None])
        got = model.paligemma_with_expert.paligemma.lm_head(out[0]).double().numpy()
    assert got.shape == want.shape == (4 + 7, OWN.vocab_size)
    assert np.abs(got - want).max() < 1e-3 * max(1.0, np.abs(want).max())
    assert (got.argmax(-1) == want.argmax(-1)).all()


# ----- refusals --------------------------------------------------------------------------------
def _small_source(tmp_path, extra=(), drop=(), stats=STATS):
    tree = {k: v for k, v in _random_tree(OWN).items() if k not in drop}
    tree.update(extra)
    src = tmp_path / "src"
    write_tree(src / "params", tree.items())
    if stats is not None:
        (src / "assets" / "droid").mkdir(parents=True)
        (src / "assets" / "droid" / "norm_stats.json").write_text(stats if isinstance(stats, str) else json.dumps(stats))
    return src


@pytest.mark.parametrize("case, match", [
    ("no params", "no params/"),
    ("pi0 action expert", "not openpi π0-FAST's"),
    ("missing leaf", "not openpi π0-FAST's"),
    ("inconsistent shape", "inconsistent"),
    ("no stats", "norm_stats.json"),
    ("bad stats", "NormStats"),
    ("dst exists", "already exists"),
    ("gs path", "local disk"),
])
def test_bad_input_is_a_conversion_error_and_writes_nothing(tmp_path, case, match):
    dst = tmp_path / "out"
    if case == "no params":
        src = tmp_path / "empty"
        src.mkdir()
    elif case == "pi0 action expert":
        src = _small_source(tmp_path, extra={"llm/layers/attn/q_einsum_1/w": np.zeros((3, 3, 24, 16), np.float32)})
    elif case == "missing leaf":
        src = _small_source(tmp_path, drop=("img/head/bias",))
    elif case == "inconsistent shape":
        src = _small_source(tmp_path, extra={"llm/final_norm/scale": np.zeros(25, np.float32)})
    elif case == "no stats":
        src = _small_source(tmp_path, stats=None)
    elif case == "bad stats":
        src = _small_source(tmp_path, stats="{\"state\": 1}")
    elif case == "gs path":
        src = "gs://openpi-assets/checkpoints/pi0_fast_droid"
    else:
        src = _small_source(tmp_path)
        dst.mkdir()
        (dst / "keep").write_text("mine")
    with pytest.raises(ConversionError, match=match):
        convert_openpi(src, dst)
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("."))
    assert leftovers == []  # no temporary directory left behind
    if case == "dst exists":
        assert [p.name for p in dst.iterdir()] == ["keep"]
    else:
        assert not dst.exists()
