"""Policy service settings (env `TOKENSTEER_<FIELD>`, e.g. TOKENSTEER_BACKEND=checkpoint)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from tokensteer_proto.messages import MAX_HORIZON, MAX_TOKENS, SteeringRule
from tokensteer_proto.settings import ServiceSettings

from .policy_dir import PolicyDir, config_file

EMBEDDED_EXECUTE_STEPS = 4
"""Actions of each chunk the embedded policy runs open loop: 67.5 % block_bowl success at 4, 27.5 % at 8."""


class PolicySettings(ServiceSettings):
    """Which model to serve, on what device, and how to decode."""

    backend: Literal["embedded", "tiny", "checkpoint"] = "embedded"
    """`embedded`: the small π0-FAST this project trained in its sim and ships
    (`PolicyDir.embedded()`); `tiny`: a randomly initialised tiny π0-FAST built locally (tests);
    `checkpoint`: a LeRobot-format π0-FAST, as a policy directory (`policy_dir`) or as a checkpoint
    directory (`checkpoint`) with its tokenizers."""
    policy_dir: Path | None = None
    """With backend=checkpoint: a policy directory (`PolicyDir`: checkpoint/, text_tokenizer/,
    fast_tokenizer/, as `tokensteer train` writes best/)."""
    checkpoint: Path | None = None
    """LeRobot checkpoint directory holding config.json + model.safetensors (+ stats); default:
    `policy_dir`'s."""
    text_tokenizer: Path | None = None
    """Local PaliGemma-compatible text tokenizer directory (default: the policy directory's, else
    the one beside `checkpoint`)."""
    fast_tokenizer: Path | None = None
    """Local FAST processor directory (default: the policy directory's, else the one beside `checkpoint`)."""
    stats_file: Path | None = None
    """Normalisation stats (JSON {"action": {"q01": ...}, "observation.state": {...}}); default: found in the checkpoint."""
    tiny_dir: Path | None = None
    """Where the tiny backend writes its checkpoint (default: built once into `$TOKENSTEER_CACHE`)."""
    tiny_seed: int = 0
    device: str = "auto"
    """`auto` (CUDA if present, else CPU), `cpu`, `cuda`, `cuda:1`."""
    dtype: Literal["float32", "bfloat16"] = "float32"
    layout: Literal["training", "lerobot", "openpi"] | None = None
    """Where BOS goes and which prompt and positions are used (see docs/policy.md); `lerobot`
    reproduces LeRobot 0.6.1's decode exactly, `openpi` openpi's π0-FAST sampler. Default: the
    checkpoint's own (`openpi` for one `tokensteer convert openpi` wrote, else `training`)."""
    position_skip: int | None = Field(default=None, ge=0, le=8)
    """Positions left unused between the prefill and the first decoded token. Default: 1 with the
    openpi layout (openpi's sampler puts decoded token s at prefill_len + s + 1, openpi #705), else 0."""
    constrained: bool = True
    """Grammar-constrained FAST decoding (every chunk decodes to exactly H x D)."""
    sampling: Literal["greedy", "sample"] = "greedy"
    temperature: float = Field(default=1.0, gt=0.0)
    top_p: float = Field(default=1.0, gt=0.0, le=1.0)
    seed: int | None = None
    sample_first: int | None = Field(default=None, ge=0)
    """With sampling "sample": sample only each chunk's first this-many action tokens (the
    lowest-frequency ones, which pick the motion's mode), greedy after; None: every token."""
    sample_chunks: int | None = Field(default=None, ge=1)
    """With sampling "sample": sample only each episode's first this-many chunks, greedy after;
    None: every chunk. With `sample_first=2` and 1, the embedded policy picks each of the four
    blocks of the ambiguous instruction (docs/embedded-policy.md)."""
    max_len: int = Field(default=MAX_TOKENS, ge=2, le=MAX_TOKENS)
    """Most tokens in an action span (end marker included)."""
    action_clip: float | None = Field(default=1.0, gt=0.0)
    """Valid chunks are clipped to [-action_clip, action_clip] before they are sent, as the DROID
    runtime clips the policy's actions (FAST quantisation overshoots ±1 slightly); None: send as
    decoded (the sim then refuses any out-of-range chunk and holds)."""
    execute_steps: int | None = Field(default=None, ge=1, le=MAX_HORIZON)
    """Actions of each chunk the sim should run before the next query, announced in the spec.
    Default: `EMBEDDED_EXECUTE_STEPS` for the embedded policy; none for the others (the sim's own, 8)."""
    infer_max_wait_s: float | None = Field(default=0.3, gt=0.0)
    """An inference query that waited longer than this for its turn (the policy was busy decoding
    another) is answered StaleError without decoding: the sim's chunk deadline (0.5 s) would pass
    before a decode finished, and decoding it would delay the fresh query behind it (a backlog
    that never clears on a loaded CPU). None: decode every query."""
    batch_window_s: float = Field(default=0.0, ge=0.0, le=1.0)
    """> 0: inference queries of different episodes decode together (`batching.py`): one that
    arrives while a batch decodes joins it at the next pass, and one that finds the policy idle
    waits this long for others to share its prefill (e.g. 0.005 for several robots on one policy).
    0 (default): one query at a time, each decoded as it comes — for one robot the batched path's
    window and passes made the decode 1.42x the in-process one, against 1.06x alone (quiet box,
    `benchmarks/bench_decode_service.py episodes`)."""
    batch_max_rows: int = Field(default=16, ge=1, le=256)
    """Most decodes sharing a pass; more wait their turn (oldest first, within `infer_max_wait_s`)."""
    steering_max_ttl_s: float = Field(default=5.0, gt=0.0, le=60.0)
    """Steering tokens that claim to stay valid longer than this after they were made are refused
    on arrival (kinematics makes them for 0.3 s): a forged or replayed message steers no longer."""
    clock_skew_s: float = Field(default=1.0, ge=0.0, le=60.0)
    """Steering tokens stamped further than this in the future are refused on arrival (else one
    message stamped years ahead would outrank every later one)."""
    steering_enabled: bool = True
    window_start: int = Field(default=0, ge=0, le=MAX_TOKENS)
    window_width: int = Field(default=2, ge=0, le=MAX_TOKENS)
    steering_rule: SteeringRule = SteeringRule()
    """How steering tokens enter the window (`fixed`, `soft`, `adaptive`; docs/policy.md), until a
    SteeringControl says otherwise; e.g. TOKENSTEER_STEERING_RULE='{"kind": "soft", "beta": 4}'."""
    spec_version: str | None = None
    """Spec version announced to other services (default: derived from the model and tokenizer)."""
    state_clip: bool | None = None
    """Clip the normalised state to [-1, 1] before digitising it into the prompt. Default: on for
    checkpoints built by this project (they were trained so), off otherwise (LeRobot and openpi
    do not clip)."""
    cameras: list[Literal["exterior", "zero", "wrist"]] | None = None
    """Camera of each image input, in the checkpoint's order (default: exterior, zero, wrist)."""

    @model_validator(mode="after")
    def _paths(self) -> "PolicySettings":
        if self.backend == "checkpoint":
            if self.checkpoint is None and self.policy_dir is None:
                raise ValueError("backend=checkpoint needs TOKENSTEER_POLICY_DIR (a policy directory) or "
                                 "TOKENSTEER_CHECKPOINT (a LeRobot π0-FAST checkpoint directory)")
            config = config_file(self.files()[0])
            if not config.is_file():
                raise ValueError(f"checkpoint {config.parent} has no {config.name}")
        return self

    def files(self, tiny_root: Path | None = None) -> tuple[Path, Path, Path]:
        """(checkpoint, text tokenizer, FAST tokenizer) directories this backend loads (`tiny`:
        those of the policy directory at `tiny_root`)."""
        if self.backend == "tiny":
            layout = PolicyDir(tiny_root or self.tiny_dir or Path())
            return layout.checkpoint, layout.text_tokenizer, layout.fast_tokenizer
        if self.backend == "embedded":
            layout = PolicyDir.embedded()
        elif self.policy_dir is not None:
            layout = PolicyDir(self.policy_dir)
        else:
            layout = PolicyDir.around(self.checkpoint)
        checkpoint = self.checkpoint if self.checkpoint is not None and self.backend == "checkpoint" else layout.checkpoint
        return checkpoint, self.text_tokenizer or layout.text_tokenizer, self.fast_tokenizer or layout.fast_tokenizer
