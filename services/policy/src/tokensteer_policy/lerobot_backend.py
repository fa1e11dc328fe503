"""π0-FAST as an ActionTokenModel, built from LeRobot's own `PI0FastPytorch` pieces.

Prefill = `embed_prefix_fast` + `paligemma_with_expert.forward(use_cache=True)` + `lm_head`;
extend = `embed_language_tokens` + the KV-cached forward over one or several tokens (causal
among themselves, attending to the whole cache). Nothing of the network is re-implemented.

Token layouts (`layout`): where the BOS that opens the action block goes.
- `training` (default): LeRobot's training forward — prompt (bidirectional), then the causal
  block `[BOS, Action, :, FAST..., |, EOS]`; BOS is fed causally after the prefill.
- `lerobot`: LeRobot 0.6.1's `sample_actions_fast_kv_cache` — BOS appended to the prompt,
  inside the bidirectional block (reproduces its decode bit for bit).
- `openpi`: openpi's π0-FAST — BOS opens the prompt, no BOS before `Action:`; its prompt cleaning
  (lower-cased, stripped, `_` -> space); and, by default, openpi's sampler's positions: decoded
  token s sits at `prefill_len + s + 1`, one slot after the prefill (openpi #705; `position_skip`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import torch
from tokensteer_proto.messages import NormStats
from tokensteer_proto.normalize import Normalizer
from tokensteer_proto.robot import state_vector

from .lerobot_batch import BatchedPasses
from .model import Vocab
from .policy_dir import CONFIG_FILE, WEIGHTS_FILE, read_arch, weights_file
from .tiny import architecture

log = logging.getLogger(__name__)

Layout = Literal["training", "lerobot", "openpi"]
CameraSlot = Literal["exterior", "zero", "wrist"]


class CheckpointError(RuntimeError):
    """A checkpoint that does not load exactly (missing files, missing or mismatched weights)."""


@dataclass
class Prepared:
    """Model inputs for one observation (batch of one)."""

    images: list[torch.Tensor]
    img_masks: list[torch.Tensor]
    tokens: torch.Tensor
    masks: torch.Tensor
    prompt: str


@dataclass
class KVState:
    cache: Any
    pad: torch.Tensor


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"device {device!r} asked for, but CUDA is not available")
    return device


def load_policy(checkpoint: str | Path, text_tokenizer: str | Path, fast_tokenizer: str | Path, *,
                device: str = "auto", dtype: str = "float32") -> Any:
    """`PI0FastPolicy.from_pretrained` on a local directory, then a strict check that every weight in
    `model.safetensors` is in the model and equal to it (LeRobot only prints on mismatches)."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy

    ckpt = Path(checkpoint)
    for name in (CONFIG_FILE, WEIGHTS_FILE):
        if not (ckpt / name).is_file():
            raise CheckpointError(f"checkpoint {ckpt} has no {name}")
    for what, path in (("text tokenizer", text_tokenizer), ("FAST tokenizer", fast_tokenizer)):
        if not Path(path).is_dir():
            raise CheckpointError(f"{what} directory {path} does not exist (model hubs are not reachable)")
    cfg = PreTrainedConfig.from_pretrained(ckpt, local_files_only=True)
    if getattr(cfg, "type", None) != "pi0_fast":
        raise CheckpointError(f"checkpoint {ckpt} is a {getattr(cfg, 'type', '?')!r} policy, not pi0_fast")
    cfg.text_tokenizer_name = str(text_tokenizer)
    cfg.action_tokenizer_name = str(fast_tokenizer)
    cfg.device = resolve_device(device)
    cfg.dtype = dtype
    if cfg.n_action_steps != cfg.chunk_size:
        log.warning("n_action_steps %d != chunk_size %d: using chunk_size (decode uses it as the horizon)",
                    cfg.n_action_steps, cfg.chunk_size)
        cfg.n_action_steps = cfg.chunk_size
    with architecture(read_arch(ckpt)):
        policy = PI0FastPolicy.from_pretrained(ckpt, config=cfg, local_files_only=True)
    verify_weights(policy, weights_file(ckpt))
    policy.eval()
    return policy


def verify_weights(policy: Any, weights: Path) -> None:
    """Raise CheckpointError unless the policy holds exactly the checkpoint's weights."""
    from safetensors.torch import load_file

    raw = load_file(str(weights))
    fixed = policy._fix_pytorch_state_dict_keys(raw, policy.config)  # noqa: SLF001 - LeRobot's own remap
    want = {k if k.startswith("model.") else f"model.{k}": v for k, v in fixed.items()}
    have = policy.state_dict()
    missing, unexpected = sorted(set(have) - set(want)), sorted(set(want) - set(have))
    if missing or unexpected:
        raise CheckpointError(f"checkpoint {weights} does not match the model: {len(missing)} missing "
                              f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})")
    for k, v in have.items():
        w = want[k]
        if tuple(w.shape) != tuple(v.shape):
            raise CheckpointError(f"weight {k}: checkpoint shape {tuple(w.shape)}, model {tuple(v.shape)}")
        if not torch.equal(v.detach().cpu(), w.to(v.dtype)):
            raise CheckpointError(f"weight {k} differs from the checkpoint: loading silently failed")


class Pi0FastModel(BatchedPasses):
    """`ActionTokenModel` (and `BatchedActionTokenModel`, `lerobot_batch.py`) over a loaded `PI0FastPolicy`."""

    def __init__(self, policy: Any, *, layout: Layout = "training", cameras: Sequence[CameraSlot] | None = None,
                 state_q01: np.ndarray | None = None, state_q99: np.ndarray | None = None,
                 state_mean: np.ndarray | None = None, state_std: np.ndarray | None = None,
                 state_clip: bool = True, position_skip: int | None = None) -> None:
        if layout not in ("training", "lerobot", "openpi"):
            raise ValueError(f"layout must be training, lerobot or openpi, got {layout!r}")
        if position_skip is not None and position_skip < 0:
            raise ValueError(f"position_skip must be >= 0, got {position_skip}")
        self.policy = policy
        self.core = policy.model
        self.layout = layout
        self.position_skip = (1 if layout == "openpi" else 0) if position_skip is None else int(position_skip)
        """Positions left unused between the prefill and the first token fed after it (openpi's
        sampler: 1, so its decoded token s sits at `prefill_len + s + 1`; training and LeRobot: 0)."""
        self.tokenizer = policy._paligemma_tokenizer  # noqa: SLF001
        self.image_keys = list(policy.config.image_features)
        if cameras is None:
            cameras = {1: ("exterior",), 2: ("exterior", "wrist"), 3: ("exterior", "zero", "wrist")}.get(len(self.image_keys))
            if cameras is None:
                raise ValueError(f"{len(self.image_keys)} image inputs: name the camera of each with `cameras`")
        if len(cameras) != len(self.image_keys):
            raise ValueError(f"{len(cameras)} camera slots for {len(self.image_keys)} image inputs {self.image_keys}")
        self.cameras = tuple(cameras)
        arr = lambda v: None if v is None else np.asarray(v, dtype=np.float64)  # noqa: E731
        self.state_q01, self.state_q99 = arr(state_q01), arr(state_q99)
        self.state_mean, self.state_std = arr(state_mean), arr(state_std)
        self.state_clip = state_clip
        """Clip the normalised state to [-1, 1] before digitising (this project's trained models).
        LeRobot and openpi do not clip: a value below -1 becomes bin -1, above 1 bin 255."""
        pg = self.core.paligemma_with_expert.paligemma
        self.lm_head = pg.lm_head
        self.bf16 = pg.model.language_model.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16
        self.device = next(self.core.parameters()).device
        tok = self.tokenizer
        fast_size = int(getattr(policy.action_tokenizer, "vocab_size", 0) or len(policy.action_tokenizer.bpe_tokenizer))
        offset = tok.vocab_size - 1 - policy.config.fast_skip_tokens
        bos = int(tok.bos_token_id)
        self.bos_id = bos
        self.vocab = Vocab(
            size=int(self.lm_head.out_features),
            fast_text_ids=offset - np.arange(fast_size),
            end_id=int(tok.convert_tokens_to_ids("|")),
            prefix_ids=tuple(int(i) for i in tok.encode("Action: ", add_special_tokens=False)),
            start_ids=(bos,) if layout == "training" else (),
        )

    # ------------------------------------------------------------------ inputs
    def prompt(self, instruction: str, state: np.ndarray) -> str:
        """openpi's π0-FAST prompt: lower-cased task and the normalised state digitised into 256 bins
        (quantile stats when given, else mean/std, as the checkpoint normalises its state)."""
        s = np.asarray(state, dtype=np.float64)
        norm = self._state_normalizer(s.size)
        if norm is not None:
            s = norm.normalize(s, clip=False)
        if self.state_clip:
            s = np.clip(s, -1, 1)
        bins = np.digitize(s, bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1
        text = instruction.lower().strip().replace("_", " ")
        if self.layout != "openpi":  # openpi's FASTTokenizer keeps newlines; LeRobot's processor does not
            text = text.replace("\n", " ")
        return f"Task: {text}, State: {' '.join(map(str, bins.tolist()))};\n"

    def _state_normalizer(self, size: int) -> Normalizer | None:
        """The state's normaliser (the action contract's own formulas) over its first `size` stats
        (checkpoints may store stats padded past the state); None when there are no stats."""
        if self.state_q01 is not None and self.state_q99 is not None:
            mode, stats = "quantile", {"q01": self.state_q01[:size], "q99": self.state_q99[:size]}
        elif self.state_mean is not None and self.state_std is not None:
            mode, stats = "mean_std", {"mean": self.state_mean[:size], "std": self.state_std[:size]}
        else:
            return None
        if any(v.size != size for v in stats.values()):
            raise ValueError(f"state stats cover {min(v.size for v in stats.values())} dims, the state has {size}")
        return Normalizer(mode, NormStats(**stats), size, clip=False)

    def prepare(self, observation: Any) -> Prepared:
        """An `Observation` (or a Prepared, passed through) -> model inputs."""
        if isinstance(observation, Prepared):
            return observation
        state = state_vector(observation.joint_position, observation.gripper_position)
        prompt = self.prompt(observation.instruction, state)
        ids = [self.bos_id] + self.tokenizer.encode(prompt, add_special_tokens=False)
        tokens = torch.tensor([ids], dtype=torch.long, device=self.device)
        masks = torch.ones_like(tokens, dtype=torch.bool)
        ext = np.asarray(observation.exterior_image)
        frames = {"exterior": ext, "wrist": np.asarray(observation.wrist_image), "zero": np.zeros_like(ext)}
        batch = {}
        for key, slot in zip(self.image_keys, self.cameras, strict=True):
            img = torch.from_numpy(np.array(frames[slot], dtype=np.uint8, copy=True)).to(self.device, torch.float32) / 255.0
            batch[key] = img.permute(2, 0, 1)[None]
        images, img_masks = self.policy._preprocess_images(batch)  # noqa: SLF001 - LeRobot's resize/pad/[-1,1]
        # openpi's DROID π0-FAST does not mask the zero image: every slot is present.
        return Prepared(images, img_masks, tokens, masks, prompt)

    # ------------------------------------------------------------- the model
    @torch.no_grad()
    def prefill(self, observation: Any) -> tuple[KVState, torch.Tensor]:
        p = self.prepare(observation)
        tokens, masks = p.tokens, p.masks
        if self.layout == "lerobot":
            bos = torch.full((1, 1), self.bos_id, dtype=torch.long, device=self.device)
            tokens = torch.cat([tokens, bos], dim=1)
            masks = torch.cat([masks, torch.ones((1, 1), dtype=torch.bool, device=self.device)], dim=1)
        return self._prefill(p.images, p.img_masks, tokens, masks)

    def _prefill(self, images, img_masks, tokens, masks) -> tuple[KVState, torch.Tensor]:
        from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

        embs, pad, att, _, _ = self.core.embed_prefix_fast(images, img_masks, tokens, masks)
        if self.bf16:
            embs = embs.to(dtype=torch.bfloat16)
        position_ids = torch.cumsum(pad, dim=1) - 1
        att_4d = prepare_attention_masks_4d(att, dtype=embs.dtype)
        (out, _), cache = self.core.paligemma_with_expert.forward(
            attention_mask=att_4d, position_ids=position_ids, past_key_values=None,
            inputs_embeds=[embs, None], use_cache=True, adarms_cond=[None, None],
        )
        logits = self.lm_head(out[:, -1:, :])[0, -1]
        return KVState(cache, pad), logits

    @torch.no_grad()
    def extend(self, state: KVState, token_ids: Sequence[int]) -> torch.Tensor:
        from lerobot.policies.common.vla_utils import prepare_attention_masks_4d

        n = len(token_ids)
        ids = torch.tensor([list(token_ids)], dtype=torch.long, device=self.device)
        emb = self.core.paligemma_with_expert.embed_language_tokens(ids)
        if self.bf16:
            emb = emb.to(dtype=torch.bfloat16)
        past = state.pad
        state.pad = torch.cat([past, torch.ones((1, n), dtype=torch.bool, device=self.device)], dim=1)
        if n == 1:  # exactly LeRobot's decode step (+ the position skip)
            position_ids = (torch.sum(state.pad, dim=1, keepdim=True) - 1 + self.position_skip).long()
            mask = prepare_attention_masks_4d(state.pad.unsqueeze(1), dtype=emb.dtype)
        else:
            start = torch.sum(past, dim=1, keepdim=True) + self.position_skip
            position_ids = (start + torch.arange(n, device=self.device)[None]).long()
            causal = torch.tril(torch.ones((n, n), dtype=torch.bool, device=self.device))
            mask2d = torch.cat([past[:, None, :].expand(1, n, past.shape[1]), causal[None]], dim=2)
            mask = prepare_attention_masks_4d(mask2d, dtype=emb.dtype)
        (out, _), state.cache = self.core.paligemma_with_expert.forward(
            attention_mask=mask, position_ids=position_ids, past_key_values=state.cache,
            inputs_embeds=[emb, None], use_cache=True, adarms_cond=[None, None],
        )
        return self.lm_head(out[0])

    # ------------------------------------------------------------ references
    @torch.no_grad()
    def teacher_forced_logits(self, observation: Any, block: Sequence[int]) -> torch.Tensor:
        """LeRobot's TRAINING forward (`PI0FastPytorch.forward`) on the causal block `block`
        (e.g. `[BOS, Action, :, FAST..., |]`); returns the lm-head logits it computes, `[len, V]`
        (row j predicts block[j+1]), captured from `lm_head` with a forward hook."""
        p = self.prepare(observation)
        captured: list[torch.Tensor] = []
        handle = self.lm_head.register_forward_hook(lambda _m, _i, out: captured.append(out.detach()))
        try:
            fast = torch.tensor([list(block)], dtype=torch.long, device=self.device)
            self.core.forward(p.images, p.img_masks, p.tokens, p.masks, fast, torch.ones_like(fast, dtype=torch.bool))
        finally:
            handle.remove()
        return captured[-1][0]

    @torch.no_grad()
    def lerobot_decode(self, observation: Any, max_steps: int) -> list[int]:
        """LeRobot 0.6.1's own `sample_actions_fast_kv_cache` (greedy) on the same inputs."""
        p = self.prepare(observation)
        out = self.core.sample_actions_fast_kv_cache(p.images, p.img_masks, p.tokens, p.masks,
                                                     max_decoding_steps=max_steps, temperature=0.0)
        return out[0].tolist()
