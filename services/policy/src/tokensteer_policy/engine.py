"""The policy engine: model + decoder + strict chunk codec, and the spec it announces."""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from tokensteer_proto import fast as fastlib
from tokensteer_proto.cache import cached_build
from tokensteer_proto.errors import SpecMismatchError, TokenizationError
from tokensteer_proto.messages import NormStats, SteeringRule
from tokensteer_proto.normalize import Normalizer

from .action_codec import ActionCodec, Decoded
from .batch import decode_batch
from .decoder import DecodeRequest, DecodeResult, Sampling, decode_request
from .lerobot_backend import CheckpointError, Pi0FastModel, load_policy
from .steering import TokenCoefficients
from .policy_dir import LEROBOT_NORMALIZER_GLOB, PolicyDir, lerobot_normalizer_files, read_arch, stats_file as stats_path
from .settings import EMBEDDED_EXECUTE_STEPS, PolicySettings
from .source import read_source
from .tiny import build_tiny_checkpoint

log = logging.getLogger(__name__)

PROMPT_FORMAT = "Task: {instruction lower-cased}, State: {8 state values digitised into 256 bins};\\n"
_MODES = {"QUANTILES": "quantile", "MEAN_STD": "mean_std", "IDENTITY": "identity"}


def read_stats(checkpoint: Path, stats_file: Path | None = None) -> dict[str, dict[str, np.ndarray]]:
    """`{feature: {stat: array}}` from our stats.json or LeRobot's saved normaliser state."""
    path = stats_file or stats_path(checkpoint)
    if path.is_file():
        raw = json.loads(path.read_text())
        return {f: {k: np.asarray(v, dtype=np.float64) for k, v in s.items()} for f, s in raw.items()}
    from safetensors.numpy import load_file

    found = lerobot_normalizer_files(checkpoint)
    if not found:
        raise CheckpointError(f"no normalisation stats in {checkpoint} ({stats_path(checkpoint).name} or LeRobot's "
                              f"{LEROBOT_NORMALIZER_GLOB}); set stats_file")
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, value in load_file(str(found[0])).items():
        feature, _, stat = key.rpartition(".")
        out.setdefault(feature, {})[stat] = value.astype(np.float64)
    return out


def _image_size(config: Any) -> tuple[int, int] | None:
    """The checkpoint's camera resolution (LeRobot's `image_resolution`), if it declares one."""
    size = getattr(config, "image_resolution", None)
    return (int(size[0]), int(size[1])) if size else None


def fast_blob(directory: Path) -> dict[str, bytes]:
    """The FAST processor directory as `PolicySpec.tokenizer_files`: tokensteer's format or the
    public FAST processor's byte-level layout (its data files only, never its code)."""
    try:
        return fastlib.to_blob(directory)
    except (TokenizationError, OSError) as exc:
        raise CheckpointError(f"FAST tokenizer {directory} is neither in the tokensteer format nor in the public "
                              f"FAST processor's layout ({exc}); other services could not encode steering tokens") from exc


def check_fast_blob(files: dict[str, bytes], codec: ActionCodec) -> None:
    """The spec's tokenizer files must be the tokenizer the policy decodes with (same scale,
    min_token and byte string for every id), so steering chunks encoded from them are the
    policy's own tokens."""
    try:
        tok = fastlib.load_blob(files, time_horizon=codec.horizon, action_dim=codec.action_dim)
    except (TokenizationError, SpecMismatchError) as exc:
        raise CheckpointError(f"FAST tokenizer files do not load for ({codec.horizon}, {codec.action_dim}) chunks: {exc}") from exc
    if (tok.scale, tok.min_token) != (codec.scale, codec.min_token) or tok.token_bytes() != codec.token_bytes:
        raise CheckpointError("the FAST tokenizer files differ from the FAST processor the policy loaded "
                              f"(scale {tok.scale} vs {codec.scale}, min_token {tok.min_token} vs {codec.min_token}, "
                              f"{tok.vocab_size} vs {codec.vocab_size} ids, or the ids' bytes)")


@dataclass
class Inference:
    result: DecodeResult
    chunk: Decoded


class PolicyEngine:
    """Decodes observations into chunks, steering optional."""

    def __init__(self, model: Pi0FastModel, codec: ActionCodec, *, normalization: str, stats: NormStats,
                 tokenizer_files: dict[str, bytes], spec_version: str, constrained: bool = True,
                 sampling: Sampling = Sampling(), max_len: int = 256, image_size: tuple[int, int] | None = None,
                 execute_steps: int | None = None) -> None:
        self.model = model
        self.codec = codec
        if codec.vocab_size != model.vocab.fast_size:
            raise SpecMismatchError(f"FAST processor has {codec.vocab_size} ids, the model maps {model.vocab.fast_size}")
        if execute_steps is not None and not 1 <= execute_steps <= codec.horizon:
            raise SpecMismatchError(f"execute_steps {execute_steps} must be within 1..{codec.horizon} (the horizon)")
        self.grammar = codec.grammar()
        self.coefficients = TokenCoefficients(codec.token_bytes, codec.min_token)
        """What each FAST token writes, for the steering rules that compare coefficients."""
        self.normalization = normalization
        self.stats = stats
        self.tokenizer_files = tokenizer_files
        self.spec_version = spec_version
        self.constrained = constrained
        self.sampling = sampling
        self.max_len = max_len
        self.image_size = image_size
        """(height, width) the policy's cameras were trained at, announced in the spec."""
        self.execute_steps = execute_steps
        """Actions of each chunk to run open loop, announced in the spec (None: the sim's default)."""

    @property
    def horizon(self) -> int:
        return self.codec.horizon

    @property
    def action_dim(self) -> int:
        return self.codec.action_dim

    def request(self, observation: Any, steering_ids: Sequence[int] = (), b: int = 0, w: int = 0,
                chunk_index: int = 0, rule: SteeringRule | None = None, sampling: Sampling | None = None) -> DecodeRequest:
        """The decode of the episode's `chunk_index`-th chunk, steered by `rule` (default: the fixed
        window), sampled by `sampling` (default: the engine's), with the engine's constraint and bounds."""
        sampling = self.sampling if sampling is None else sampling
        return DecodeRequest(observation, steering_ids, b=b, w=w, sampling=sampling.for_chunk(chunk_index),
                             max_len=self.max_len, constraint=self.grammar if self.constrained else None,
                             force_prefix=self.constrained or None, rule=rule, coefficients=self.coefficients)

    def infer(self, observation: Any, steering_ids: Sequence[int] = (), b: int = 0, w: int = 0,
              chunk_index: int = 0, rule: SteeringRule | None = None, sampling: Sampling | None = None) -> Inference:
        """One decode (`request`'s arguments); the chunk is un-normalised only when it decodes strictly to H x D."""
        return self.run(self.request(observation, steering_ids, b, w, chunk_index, rule, sampling))

    def run(self, r: DecodeRequest) -> Inference:
        """One decode of a request (from `request`), alone."""
        return self.chunk(decode_request(self.model, r))

    def infer_batch(self, requests: Sequence[DecodeRequest]) -> list[Inference]:
        """Many decodes (from `request`) sharing the model's passes (`batch.decode_batch`); each the
        `Inference` that `infer` gives for it alone."""
        return [self.chunk(r) for r in decode_batch(self.model, requests)]

    def chunk(self, r: DecodeResult) -> Inference:
        """A decode and its chunk (strict: un-normalised only when well formed and exactly H x D)."""
        ok, reason = r.well_formed
        return Inference(r, self.codec.decode(r.action_fast_ids) if ok else Decoded(False, reason))

    @classmethod
    def from_settings(cls, s: PolicySettings) -> PolicyEngine:
        tiny_root = None
        if s.backend == "tiny":
            if s.tiny_dir:
                tiny_root = Path(s.tiny_dir)
                if not PolicyDir(tiny_root).weights.is_file():
                    build_tiny_checkpoint(tiny_root, seed=s.tiny_seed)
            else:  # deterministic per seed, so built once and cached (~10 s on a laptop CPU)
                tiny_root = cached_build(f"tiny-policy-seed{s.tiny_seed}-v1", lambda d: build_tiny_checkpoint(d, seed=s.tiny_seed))
        ckpt_dir, text_dir, fast_dir = s.files(tiny_root)
        policy = load_policy(ckpt_dir, text_dir, fast_dir, device=s.device, dtype=s.dtype)
        stats = read_stats(ckpt_dir, s.stats_file)
        mapping = {str(k): getattr(v, "name", str(v)) for k, v in policy.config.normalization_mapping.items()}
        mode = _MODES.get(mapping.get("ACTION", ""), None)
        if mode is None:
            raise CheckpointError(f"unsupported action normalisation {mapping.get('ACTION')!r}")
        dim = int(policy.config.output_features["action"].shape[0])
        act = stats.get("action", {})
        norm_stats = NormStats(**{k: act[k][:dim] for k in ("q01", "q99", "mean", "std") if k in act})
        normalizer = Normalizer(mode, norm_stats, dim)
        state = stats.get("observation.state", {})
        state_mode = _MODES.get(mapping.get("STATE", ""), "identity")
        if state_mode != "identity" and not all(k in state for k in {"quantile": ("q01", "q99"), "mean_std": ("mean", "std")}[state_mode]):
            raise CheckpointError(f"{state_mode} state normalisation needs observation.state stats")
        source = read_source(ckpt_dir)
        layout = s.layout or (source.layout if source is not None else "training")
        skip = s.position_skip if s.position_skip is not None else (
            source.position_skip if source is not None and layout == source.layout else None)
        if source is not None and source.standin_tokenizers:
            log.warning("%s is served with stand-in tokenizers (tests only): real weights need the real ones", ckpt_dir)
        # this project's own small models were trained on clipped state bins; openpi and LeRobot do not clip
        clip = s.state_clip if s.state_clip is not None else (read_arch(ckpt_dir) is not None and source is None)
        model = Pi0FastModel(
            policy, layout=layout, cameras=s.cameras, state_clip=clip, position_skip=skip,
            state_q01=state.get("q01") if state_mode == "quantile" else None,
            state_q99=state.get("q99") if state_mode == "quantile" else None,
            state_mean=state.get("mean") if state_mode == "mean_std" else None,
            state_std=state.get("std") if state_mode == "mean_std" else None,
        )
        codec = ActionCodec(policy.action_tokenizer, policy.config.chunk_size, dim, normalizer)
        files = fast_blob(Path(fast_dir))
        check_fast_blob(files, codec)
        digest = hashlib.sha256(b"".join(files[k] for k in sorted(files)) + json.dumps(
            {k: v.tolist() for k, v in act.items()}, sort_keys=True).encode()).hexdigest()[:10]
        version = s.spec_version or f"{s.backend}-{digest}"
        sampling = Sampling(mode=s.sampling, temperature=s.temperature, top_p=s.top_p, seed=s.seed, first=s.sample_first,
                            chunks=s.sample_chunks)
        execute = s.execute_steps or (EMBEDDED_EXECUTE_STEPS if s.backend == "embedded" else None)
        return cls(model, codec, normalization=mode, stats=norm_stats, tokenizer_files=files, spec_version=version,
                   constrained=s.constrained, sampling=sampling, max_len=s.max_len,
                   image_size=_image_size(policy.config), execute_steps=execute)
