"""Warm-start a policy whose cameras are seen differently: copy every weight, resample the two that
depend on the image geometry.

A SigLIP tower's patch kernel ([C, 3, p, p]) and its learned position embedding ([g*g, C], one row
per patch of a g x g grid) are the only weights whose shape follows the image size and patch size;
everything else (the vision transformer's layers, the projector, the Gemma decoder) is the same
network at any resolution. So a model trained on 64-px images with 16-px patches (a 4 x 4 grid) can
start a run at 96 px with 12-px patches (8 x 8) from its trained weights: the kernel is resized
bilinearly and shifted to keep its response to a uniform patch, the position
embedding is interpolated over the grid, as ViT fine-tuning at a new resolution does.

A deeper network can start from a shallower one too: the layers the source has are copied, and each
new layer (Gemma's or SigLIP's, appended after the last) starts as a copy of the last one with its
residual branches' output projections zeroed, so it adds nothing at first and the grown network
computes exactly what the source did (both stacks are pre-norm residual blocks).
"""

from __future__ import annotations

import math
import re
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    import torch

PATCH_KERNEL = "patch_embedding.weight"
POSITION_EMBEDDING = "position_embedding.weight"
LAYER_KEY = re.compile(r"^(.*\.layers\.)(\d+)\.(.+)$")
RESIDUAL_OUTPUTS = ("self_attn.o_proj.", "mlp.down_proj.", "self_attn.out_proj.", "mlp.fc2.")
"""Gemma's and SigLIP's last projection of each residual branch: zero makes a layer the identity."""


class TransplantError(ValueError):
    """The two networks differ in something other than the image geometry."""


def resize_patch_kernel(kernel: "torch.Tensor", size: int) -> "torch.Tensor":
    """[C, 3, p, p] -> [C, 3, size, size]: bilinear, then shifted so that a uniform patch (each
    channel's kernel sum) gives exactly the same output as before."""
    import torch.nn.functional as F

    p = kernel.shape[-1]
    if p == size:
        return kernel.clone()
    k = kernel.float()
    out = F.interpolate(k, size=(size, size), mode="bilinear", align_corners=False, antialias=size < p)
    out += (k.sum((2, 3), keepdim=True) - out.sum((2, 3), keepdim=True)) / (size * size)
    return out.to(kernel.dtype)


def resize_position_embedding(table: "torch.Tensor", patches: int) -> "torch.Tensor":
    """[g*g, C] -> [patches, C] (patches a square number), bicubic over the patch grid."""
    import torch.nn.functional as F

    old, new = math.isqrt(table.shape[0]), math.isqrt(patches)
    if old * old != table.shape[0] or new * new != patches:
        raise TransplantError(f"position embeddings of {table.shape[0]} -> {patches} rows are not square grids")
    if old == new:
        return table.clone()
    grid = table.float().T.reshape(1, table.shape[1], old, old)
    out = F.interpolate(grid, size=(new, new), mode="bicubic", align_corners=False)
    return out.reshape(table.shape[1], patches).T.contiguous().to(table.dtype)


def grown_layers(have: dict, src_state: dict) -> dict:
    """The weights of `have`'s layers beyond `src_state`'s depth (per layer stack): copies of the
    source's last layer, residual output projections zeroed (identity layers)."""
    depth: dict[str, int] = {}
    for key in src_state:
        if m := LAYER_KEY.match(key):
            depth[m[1]] = max(depth.get(m[1], 0), int(m[2]) + 1)
    grown = {}
    for key in have.keys() - src_state.keys():
        m = LAYER_KEY.match(key)
        if not m or m[1] not in depth or int(m[2]) < depth[m[1]]:
            continue
        last = src_state.get(f"{m[1]}{depth[m[1]] - 1}.{m[3]}")
        if last is not None:
            grown[key] = last.clone().zero_() if m[3].startswith(RESIDUAL_OUTPUTS) else last.clone()
    return grown


def transplant(dst: Any, src_state: dict, report: Callable[[str], None] = print) -> list[str]:
    """Load `src_state` into module `dst`: equal shapes copied, the patch kernel and position
    embedding resampled to `dst`'s geometry, layers `dst` has beyond the source's depth grown as
    identity layers (`grown_layers`); returns the resampled and grown keys. Raises TransplantError
    (and loads nothing) on a missing or unexpected key or any other shape difference."""
    import torch

    have = dst.state_dict()
    grown = grown_layers(have, src_state)
    src_state = {**src_state, **grown}
    missing, unexpected = sorted(set(have) - set(src_state)), sorted(set(src_state) - set(have))
    if missing or unexpected:
        raise TransplantError(f"{len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})")
    state, resampled = {}, []
    for key, want in have.items():
        got = src_state[key]
        if tuple(got.shape) == tuple(want.shape):
            state[key] = got
        elif key.endswith(PATCH_KERNEL) and got.shape[:2] == want.shape[:2] and want.shape[-1] == want.shape[-2]:
            state[key] = resize_patch_kernel(got, want.shape[-1])
            resampled.append(key)
        elif key.endswith(POSITION_EMBEDDING) and got.shape[1:] == want.shape[1:]:
            state[key] = resize_position_embedding(got, want.shape[0])
            resampled.append(key)
        else:
            raise TransplantError(f"weight {key}: {tuple(got.shape)} cannot become {tuple(want.shape)}")
    with torch.no_grad():
        dst.load_state_dict(state, strict=True)
    for key in resampled:
        report(f"[train] resampled {key}: {tuple(src_state[key].shape)} -> {tuple(have[key].shape)}")
    if grown:
        stacks = sorted({LAYER_KEY.match(k)[1] + LAYER_KEY.match(k)[2] for k in grown})
        report(f"[train] grew {len(stacks)} identity layers: {', '.join(stacks)}")
    return resampled + sorted(grown)
