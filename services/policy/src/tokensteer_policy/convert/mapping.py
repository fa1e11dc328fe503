"""Where every leaf of openpi's π0-FAST tree goes in LeRobot 0.6.1's `PI0FastPytorch` state dict.

openpi (`gemma_fast` + `siglip`, scanned layers) stores einsum weights with named axes; LeRobot
(transformers' PaliGemma: Gemma + SigLIP) stores `nn.Linear` weights `[out, in]`. With N query
heads, K kv heads, H head_dim, W width, F mlp width (per layer i of the scanned leading axis):

| openpi leaf | LeRobot key | transform |
|---|---|---|
| `llm/embedder/input_embedding` [V, W] | `embed_tokens.weight` and `lm_head.weight` (untied in LeRobot) | as is |
| `llm/layers/attn/q_einsum/w` [L, N, W, H] | `layers.i.self_attn.q_proj.weight` [N·H, W] | `w[i].transpose(0, 2, 1).reshape(N·H, W)` |
| `llm/layers/attn/kv_einsum/w` [L, 2, K, W, H] | `k_proj` / `v_proj` [K·H, W] | `w[i, 0 / 1]`, as q |
| `llm/layers/attn/attn_vec_einsum/w` [L, N, H, W] | `o_proj.weight` [W, N·H] | `w[i].reshape(N·H, W).T` |
| `llm/layers/mlp/gating_einsum` [L, 2, W, F] | `gate_proj` / `up_proj` [F, W] | `w[i, 0 / 1].T` |
| `llm/layers/mlp/linear` [L, F, W] | `down_proj` [W, F] | `w[i].T` |
| `llm/layers/pre_attention_norm`, `pre_ffw_norm` | `input_layernorm`, `post_attention_layernorm` | `scale[i]` (both use 1 + scale) |
| `img/embedding/kernel` [P, P, 3, Wv] | `patch_embedding.weight` [Wv, 3, P, P] | `transpose(3, 2, 0, 1)` |
| `img/.../MultiHeadDotProductAttention_0/{query,key,value}/kernel` [Lv, Wv, Nh, Hd] | `{q,k,v}_proj.weight` | `k[i].reshape(Wv, Nh·Hd).T` |
| `img/.../out/kernel` [Lv, Nh, Hd, Wv] | `out_proj.weight` | `k[i].reshape(Nh·Hd, Wv).T` |
| `img/.../Dense_{0,1}/kernel`, `img/head/kernel` | `fc1`, `fc2`, `multi_modal_projector.linear` | `.T` |

The o-projection is a reshape of (heads, head_dim) into one axis, then a transpose: a formula that
first moves the width axis gives the right shape only when N·H = W and scrambles the weights
otherwise (`test_convert.py` builds such a shape and checks the forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from .errors import ConversionError

PG = "paligemma_with_expert.paligemma."
LM = PG + "model.language_model."
VT = PG + "model.vision_tower.vision_model."
ENC = "img/Transformer/encoderblock/"
ATT = ENC + "MultiHeadDotProductAttention_0/"


@dataclass(frozen=True)
class OpenpiShapes:
    """The sizes of an openpi π0-FAST (Gemma LLM + SigLIP), read off its leaves."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    vocab_size: int
    vision_width: int
    vision_depth: int
    vision_heads: int
    vision_mlp: int
    patch_size: int
    image_size: int

    @classmethod
    def infer(cls, shapes: Mapping[str, tuple[int, ...]]) -> OpenpiShapes:
        """Sizes from the leaf shapes; every leaf is then checked against `leaf_shapes()`."""
        def need(name: str, ndim: int) -> tuple[int, ...]:
            if name not in shapes:
                raise ConversionError(f"the checkpoint has no leaf {name}: not an openpi π0-FAST tree "
                                      f"(leaves: {', '.join(sorted(shapes)[:5])}, ...)")
            if len(shapes[name]) != ndim:
                raise ConversionError(f"leaf {name} has shape {shapes[name]}, expected {ndim} axes")
            return shapes[name]

        vocab, width = need("llm/embedder/input_embedding", 2)
        depth, heads, _, head_dim = need("llm/layers/attn/q_einsum/w", 4)
        kv = need("llm/layers/attn/kv_einsum/w", 5)[2]
        mlp = need("llm/layers/mlp/gating_einsum", 4)[3]
        patch, _, _, vwidth = need("img/embedding/kernel", 4)
        n_patches = need("img/pos_embedding", 3)[1]
        side = math.isqrt(n_patches)
        if side * side != n_patches:
            raise ConversionError(f"img/pos_embedding has {n_patches} positions, not a square grid")
        vdepth, _, vheads, _ = need(ATT + "query/kernel", 4)
        vmlp = need(ENC + "MlpBlock_0/Dense_0/kernel", 3)[2]
        out = cls(width, depth, mlp, heads, kv, head_dim, vocab, vwidth, vdepth, vheads, vmlp, patch, side * patch)
        if vwidth % vheads:
            raise ConversionError(f"vision width {vwidth} is not a multiple of its {vheads} heads (SigLIP needs it)")
        return out

    def leaf_shapes(self) -> dict[str, tuple[int, ...]]:
        """Every leaf of openpi's tree at these sizes (32 leaves)."""
        w, L, f, n, k, h, v = self.width, self.depth, self.mlp_dim, self.num_heads, self.num_kv_heads, self.head_dim, self.vocab_size
        vw, vl, vh, vm, p = self.vision_width, self.vision_depth, self.vision_heads, self.vision_mlp, self.patch_size
        vd = vw // vh
        out = {
            "llm/embedder/input_embedding": (v, w),
            "llm/layers/attn/q_einsum/w": (L, n, w, h),
            "llm/layers/attn/kv_einsum/w": (L, 2, k, w, h),
            "llm/layers/attn/attn_vec_einsum/w": (L, n, h, w),
            "llm/layers/mlp/gating_einsum": (L, 2, w, f),
            "llm/layers/mlp/linear": (L, f, w),
            "llm/layers/pre_attention_norm/scale": (L, w),
            "llm/layers/pre_ffw_norm/scale": (L, w),
            "llm/final_norm/scale": (w,),
            "img/embedding/kernel": (p, p, 3, vw),
            "img/embedding/bias": (vw,),
            "img/pos_embedding": (1, (self.image_size // p) ** 2, vw),
            "img/Transformer/encoder_norm/scale": (vw,),
            "img/Transformer/encoder_norm/bias": (vw,),
            "img/head/kernel": (vw, w),
            "img/head/bias": (w,),
        }
        for ln in ("LayerNorm_0", "LayerNorm_1"):
            out[f"{ENC}{ln}/scale"] = out[f"{ENC}{ln}/bias"] = (vl, vw)
        out[ENC + "MlpBlock_0/Dense_0/kernel"], out[ENC + "MlpBlock_0/Dense_0/bias"] = (vl, vw, vm), (vl, vm)
        out[ENC + "MlpBlock_0/Dense_1/kernel"], out[ENC + "MlpBlock_0/Dense_1/bias"] = (vl, vm, vw), (vl, vw)
        for qkv in ("query", "key", "value"):
            out[f"{ATT}{qkv}/kernel"], out[f"{ATT}{qkv}/bias"] = (vl, vw, vh, vd), (vl, vh, vd)
        out[ATT + "out/kernel"], out[ATT + "out/bias"] = (vl, vh, vd, vw), (vl, vw)
        return out


FULL_SIZE = OpenpiShapes(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256,
                         vocab_size=257_152, vision_width=1152, vision_depth=27, vision_heads=16, vision_mlp=4304,
                         patch_size=14, image_size=224)
"""π0-FAST-DROID's sizes: PaliGemma's gemma_2b and SigLIP So400m/14 at 224 px (LeRobot's `gemma_2b`)."""


@dataclass(frozen=True)
class Target:
    """One LeRobot tensor: its key, shape, and how it is made from leaf `leaf` (slice `index`)."""

    key: str
    shape: tuple[int, ...]
    leaf: str
    index: int | None
    transform: Callable[[np.ndarray], np.ndarray]


def _same(x: np.ndarray) -> np.ndarray:
    return x


def _t(x: np.ndarray) -> np.ndarray:
    return x.T


def plan(s: OpenpiShapes) -> list[Target]:
    """Every LeRobot `PI0FastPytorch` tensor in write order, grouped by the leaf (and layer) it reads."""
    w, n, k, h, f = s.width, s.num_heads, s.num_kv_heads, s.head_dim, s.mlp_dim
    vw, vm, p = s.vision_width, s.vision_mlp, s.patch_size
    out = [Target(PG + "lm_head.weight", (s.vocab_size, w), "llm/embedder/input_embedding", None, _same),
           Target(LM + "embed_tokens.weight", (s.vocab_size, w), "llm/embedder/input_embedding", None, _same)]
    per_layer: list[tuple[str, list[tuple[str, tuple[int, ...], Callable]]]] = [
        ("llm/layers/attn/q_einsum/w", [("self_attn.q_proj.weight", (n * h, w), lambda x: x.transpose(0, 2, 1).reshape(n * h, w))]),
        ("llm/layers/attn/kv_einsum/w", [("self_attn.k_proj.weight", (k * h, w), lambda x: x[0].transpose(0, 2, 1).reshape(k * h, w)),
                                         ("self_attn.v_proj.weight", (k * h, w), lambda x: x[1].transpose(0, 2, 1).reshape(k * h, w))]),
        ("llm/layers/attn/attn_vec_einsum/w", [("self_attn.o_proj.weight", (w, n * h), lambda x: x.reshape(n * h, w).T)]),
        ("llm/layers/mlp/gating_einsum", [("mlp.gate_proj.weight", (f, w), lambda x: x[0].T),
                                          ("mlp.up_proj.weight", (f, w), lambda x: x[1].T)]),
        ("llm/layers/mlp/linear", [("mlp.down_proj.weight", (w, f), _t)]),
        ("llm/layers/pre_attention_norm/scale", [("input_layernorm.weight", (w,), _same)]),
        ("llm/layers/pre_ffw_norm/scale", [("post_attention_layernorm.weight", (w,), _same)]),
    ]
    for leaf, parts in per_layer:
        for i in range(s.depth):
            out += [Target(f"{LM}layers.{i}.{key}", shape, leaf, i, fn) for key, shape, fn in parts]
    out.append(Target(LM + "norm.weight", (w,), "llm/final_norm/scale", None, _same))

    out += [Target(VT + "embeddings.patch_embedding.weight", (vw, 3, p, p), "img/embedding/kernel", None,
                   lambda x: x.transpose(3, 2, 0, 1)),
            Target(VT + "embeddings.patch_embedding.bias", (vw,), "img/embedding/bias", None, _same),
            Target(VT + "embeddings.position_embedding.weight", ((s.image_size // p) ** 2, vw), "img/pos_embedding", None,
                   lambda x: x[0])]
    flat = lambda x: x.reshape(-1)  # noqa: E731
    vision: list[tuple[str, str, tuple[int, ...], Callable]] = [
        (ENC + "LayerNorm_0/scale", "layer_norm1.weight", (vw,), _same),
        (ENC + "LayerNorm_0/bias", "layer_norm1.bias", (vw,), _same),
        (ENC + "LayerNorm_1/scale", "layer_norm2.weight", (vw,), _same),
        (ENC + "LayerNorm_1/bias", "layer_norm2.bias", (vw,), _same),
        (ENC + "MlpBlock_0/Dense_0/kernel", "mlp.fc1.weight", (vm, vw), _t),
        (ENC + "MlpBlock_0/Dense_0/bias", "mlp.fc1.bias", (vm,), _same),
        (ENC + "MlpBlock_0/Dense_1/kernel", "mlp.fc2.weight", (vw, vm), _t),
        (ENC + "MlpBlock_0/Dense_1/bias", "mlp.fc2.bias", (vw,), _same),
    ]
    for src, dst in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj")):
        vision += [(f"{ATT}{src}/kernel", f"self_attn.{dst}.weight", (vw, vw), lambda x: x.reshape(x.shape[0], -1).T),
                   (f"{ATT}{src}/bias", f"self_attn.{dst}.bias", (vw,), flat)]
    vision += [(ATT + "out/kernel", "self_attn.out_proj.weight", (vw, vw), lambda x: x.reshape(-1, x.shape[-1]).T),
               (ATT + "out/bias", "self_attn.out_proj.bias", (vw,), _same)]
    for leaf, key, shape, fn in vision:
        out += [Target(f"{VT}encoder.layers.{i}.{key}", shape, leaf, i, fn) for i in range(s.vision_depth)]
    out += [Target(VT + "post_layernorm.weight", (vw,), "img/Transformer/encoder_norm/scale", None, _same),
            Target(VT + "post_layernorm.bias", (vw,), "img/Transformer/encoder_norm/bias", None, _same),
            Target(PG + "model.multi_modal_projector.linear.weight", (w, vw), "img/head/kernel", None, _t),
            Target(PG + "model.multi_modal_projector.linear.bias", (w,), "img/head/bias", None, _same)]
    return out


def check_leaves(shapes: Mapping[str, tuple[int, ...]], s: OpenpiShapes) -> None:
    """Raise ConversionError unless the tree holds exactly openpi's 32 π0-FAST leaves at sizes `s`."""
    want = s.leaf_shapes()
    extra = sorted(set(shapes) - set(want))
    missing = sorted(set(want) - set(shapes))
    if extra or missing:
        hint = " (an action expert: this is a π0 / π0.5 checkpoint, not π0-FAST)" if any("_1" in e or "action" in e for e in extra) else ""
        raise ConversionError(f"the checkpoint's leaves are not openpi π0-FAST's: {len(missing)} missing "
                              f"{missing[:4]}, {len(extra)} left over {extra[:4]}{hint}")
    wrong = [(name, shapes[name], shape) for name, shape in want.items() if tuple(shapes[name]) != shape]
    if wrong:
        raise ConversionError("leaf shapes are inconsistent: " + "; ".join(f"{n} is {tuple(a)}, expected {b}" for n, a, b in wrong[:4]))
