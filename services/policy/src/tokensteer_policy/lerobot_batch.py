"""Batched passes of the π0-FAST backend (`BatchedActionTokenModel`), from LeRobot's own pieces.

Rows are right-padded. Every KV-cache slot has a validity bit (`KVState.pad`, [B, T]); a padded
slot is masked out of every attention (the additive 4-D mask LeRobot's Gemma takes as is:
`transformers.masking_utils.create_causal_mask` returns a prepared 4-D mask unchanged, and
`eager_attention_forward` adds it before the float32 softmax, so a masked key gets weight exactly
0), and each row's position ids count only its valid slots (`cumsum(pad) - 1`, as LeRobot's own
prefill and decode step compute them). So a padded row sees what it would see alone: the prompt's
padding, the shorter runs' padding in a ragged extend, and the holes left when rows that joined at
another length were appended (`concat` pads the shorter cache with masked slots) all stay out of
it; only the floating-point sums of the batched matrix products differ (~1e-6).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Sequence

import torch

if TYPE_CHECKING:
    from .lerobot_backend import KVState


def _masks_4d(mask2d: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

    return prepare_attention_masks_4d(mask2d, dtype=dtype)


def _cache(layers: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> Any:
    from transformers import DynamicCache

    return DynamicCache(tuple((k, v) for k, v in layers))


def _layers(cache: Any) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(layer.keys, layer.values) for layer in cache.layers]


class BatchedPasses:
    """Mixed into `Pi0FastModel`: `prefill_batch`, `extend_batch`, `select`, `concat`, `row`."""

    @torch.no_grad()
    def prefill_batch(self, observations: Sequence[Any]) -> tuple["KVState", torch.Tensor]:
        """B observations in one prefill: images stacked, prompts right-padded (masked), each row's
        logits taken at its own last valid position."""
        from .lerobot_backend import KVState

        if not observations:
            raise ValueError("prefill_batch needs at least one observation")
        prepared = [self.prepare(o) for o in observations]
        rows = [p.tokens[0] for p in prepared]
        if self.layout == "lerobot":  # BOS right after each prompt, inside the bidirectional block
            rows = [torch.cat([r, torch.tensor([self.bos_id], dtype=torch.long, device=self.device)]) for r in rows]
        n = max(r.numel() for r in rows)
        tokens = torch.zeros((len(rows), n), dtype=torch.long, device=self.device)
        masks = torch.zeros((len(rows), n), dtype=torch.bool, device=self.device)
        for i, r in enumerate(rows):
            tokens[i, : r.numel()] = r
            masks[i, : r.numel()] = True
        images = [torch.cat(imgs) for imgs in zip(*(p.images for p in prepared), strict=True)]
        img_masks = [torch.cat(ms) for ms in zip(*(p.img_masks for p in prepared), strict=True)]
        embs, pad, att, _, _ = self.core.embed_prefix_fast(images, img_masks, tokens, masks)
        if self.bf16:
            embs = embs.to(dtype=torch.bfloat16)
        position_ids = torch.cumsum(pad, dim=1) - 1
        (out, _), cache = self.core.paligemma_with_expert.forward(
            attention_mask=_masks_4d(att, embs.dtype), position_ids=position_ids, past_key_values=None,
            inputs_embeds=[embs, None], use_cache=True, adarms_cond=[None, None],
        )
        last = pad.shape[1] - 1 - torch.argmax(pad.flip(1).to(torch.int8), dim=1)  # each row's last valid slot
        logits = self.lm_head(out[torch.arange(len(rows), device=self.device), last][:, None, :])[:, 0]
        return KVState(cache, pad), logits

    @torch.no_grad()
    def extend_batch(self, state: "KVState", runs: Sequence[Sequence[int]]) -> list[torch.Tensor]:
        """Row i gets `runs[i]` (ragged, right-padded to the longest run), causal among themselves,
        each attending to its row's valid cache slots, all in one pass."""
        b = len(runs)
        if b != state.pad.shape[0]:
            raise ValueError(f"{b} runs for a batch of {state.pad.shape[0]} rows")
        lengths = [len(r) for r in runs]
        n = max(1, max(lengths, default=0))
        ids = torch.zeros((b, n), dtype=torch.long)
        valid = torch.zeros((b, n), dtype=torch.bool)
        for i, r in enumerate(runs):
            ids[i, : len(r)] = torch.as_tensor(list(r), dtype=torch.long)
            valid[i, : len(r)] = True
        ids, valid = ids.to(self.device), valid.to(self.device)
        emb = self.core.paligemma_with_expert.embed_language_tokens(ids)
        if self.bf16:
            emb = emb.to(dtype=torch.bfloat16)
        past = state.pad
        skip = getattr(self, "position_skip", 0)  # openpi's sampler leaves one slot after the prefill
        position_ids = (past.sum(dim=1, keepdim=True) + skip + torch.arange(n, device=self.device)[None]).long()
        causal = torch.tril(torch.ones((n, n), dtype=torch.bool, device=self.device))[None] & valid[:, None, :]
        mask2d = torch.cat([past[:, None, :].expand(b, n, past.shape[1]), causal], dim=2)
        state.pad = torch.cat([past, valid], dim=1)
        (out, _), state.cache = self.core.paligemma_with_expert.forward(
            attention_mask=_masks_4d(mask2d, emb.dtype), position_ids=position_ids, past_key_values=state.cache,
            inputs_embeds=[emb, None], use_cache=True, adarms_cond=[None, None],
        )
        logits = self.lm_head(out[valid])  # only the rows' own tokens reach the (large) lm head
        return list(torch.split(logits, lengths))

    def select(self, state: "KVState", rows: Sequence[int]) -> "KVState":
        from .lerobot_backend import KVState

        idx = torch.as_tensor(list(rows), dtype=torch.long, device=state.pad.device)
        return KVState(_cache([(k[idx], v[idx]) for k, v in _layers(state.cache)]), state.pad[idx])

    def concat(self, first: "KVState", second: "KVState") -> "KVState":
        from .lerobot_backend import KVState

        t = max(first.pad.shape[1], second.pad.shape[1])

        def grow(x: torch.Tensor, dim: int) -> torch.Tensor:  # masked (zero, invalid) slots at the end
            shape = list(x.shape)
            shape[dim] = t - x.shape[dim]
            return torch.cat([x, torch.zeros(shape, dtype=x.dtype, device=x.device)], dim=dim) if shape[dim] else x

        layers = [(torch.cat([grow(k1, 2), grow(k2, 2)]), torch.cat([grow(v1, 2), grow(v2, 2)]))
                  for (k1, v1), (k2, v2) in zip(_layers(first.cache), _layers(second.cache), strict=True)]
        return KVState(_cache(layers), torch.cat([grow(first.pad, 1), grow(second.pad, 1)]))

    def row(self, state: "KVState", i: int) -> "KVState":
        from .lerobot_backend import KVState

        return KVState(_cache([(k[i : i + 1], v[i : i + 1]) for k, v in _layers(state.cache)]), state.pad[i : i + 1])
