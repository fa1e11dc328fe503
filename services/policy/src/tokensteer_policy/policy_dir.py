"""A policy directory: the one place that knows its layout, reads it and writes it.

    <root>/checkpoint/       LeRobot's `save_pretrained` (config.json, model.safetensors), LeRobot's
                             pre/post-processor files, stats.json, and tokensteer_arch.json for the
                             small models this project builds
    <root>/text_tokenizer/   a PaliGemma-compatible text tokenizer (`AutoTokenizer` reads it)
    <root>/fast_tokenizer/   the FAST processor the policy was trained with

`tokensteer train` writes it (as `best/`), `soup` averages two, `eval`, `collect`'s lead-ins, the
experiments, the demo and the policy service (`TOKENSTEER_POLICY_DIR`) read it; the shipped
embedded policy is one (`PolicyDir.embedded()`). Nothing else spells these names.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .tiny import TinyArch

CHECKPOINT_DIR = "checkpoint"
TEXT_TOKENIZER_DIR = "text_tokenizer"
FAST_TOKENIZER_DIR = "fast_tokenizer"
CONFIG_FILE = "config.json"
"""LeRobot's policy config, inside `checkpoint/`."""
WEIGHTS_FILE = "model.safetensors"
"""The weights, inside `checkpoint/`."""
ARCH_FILE = "tokensteer_arch.json"
"""Architecture override stored in a checkpoint directory (absent for real checkpoints)."""
STATS_FILE = "stats.json"
"""Normalisation statistics `{"action": {"q01": [...], ...}, "observation.state": {...}}`, inside `checkpoint/`."""
LEROBOT_NORMALIZER_GLOB = "policy_preprocessor_step_*normalizer_processor.safetensors"
"""LeRobot's saved normaliser state (the statistics of a checkpoint without `stats.json`)."""

EMBEDDED_ROOT = Path(__file__).resolve().parent / "embedded"
"""The shipped policy (docs/embedded-policy.md)."""


class PolicyDirError(ValueError):
    """A directory that is not a complete policy directory (names what is missing)."""


@dataclass(frozen=True)
class PolicyDir:
    """A policy directory at `root` (nothing is read until asked)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @classmethod
    def embedded(cls) -> "PolicyDir":
        """The policy this project trained in its sim and ships inside the package."""
        return cls(EMBEDDED_ROOT)

    @classmethod
    def around(cls, checkpoint: Path) -> "PolicyDir":
        """The directory holding `checkpoint` (a LeRobot checkpoint of any name): where its
        tokenizer directories are looked for when none are given."""
        return cls(Path(checkpoint).parent)

    # ----- where things are -----------------------------------------------------------------
    @property
    def checkpoint(self) -> Path:
        """LeRobot's checkpoint directory (what `PI0FastPolicy.from_pretrained` reads)."""
        return self.root / CHECKPOINT_DIR

    @property
    def text_tokenizer(self) -> Path:
        return self.root / TEXT_TOKENIZER_DIR

    @property
    def fast_tokenizer(self) -> Path:
        return self.root / FAST_TOKENIZER_DIR

    @property
    def weights(self) -> Path:
        return weights_file(self.checkpoint)

    @property
    def config(self) -> Path:
        return config_file(self.checkpoint)

    @property
    def stats_file(self) -> Path:
        return stats_file(self.checkpoint)

    @property
    def arch_file(self) -> Path:
        return self.checkpoint / ARCH_FILE

    def shared_parts(self) -> tuple[Path, ...]:
        """What two directories must hold byte-identical to be averaged (`soup`): everything but
        the weights. Not `config.json`: it names its training run's tokenizer directories, which
        the loader overrides."""
        return (self.arch_file, self.stats_file, self.fast_tokenizer, self.text_tokenizer)

    # ----- reading --------------------------------------------------------------------------
    def is_complete(self) -> bool:
        """Config and weights in `checkpoint/`, both tokenizer directories present."""
        return (self.config.is_file() and self.weights.is_file() and self.text_tokenizer.is_dir()
                and self.fast_tokenizer.is_dir())

    def check(self) -> "PolicyDir":
        """Raise PolicyDirError naming the first missing part; returns self."""
        for path, is_dir in ((self.checkpoint, True), (self.config, False), (self.weights, False),
                             (self.text_tokenizer, True), (self.fast_tokenizer, True)):
            if not (path.is_dir() if is_dir else path.is_file()):
                raise PolicyDirError(f"{self.root} is not a policy directory: no {path.relative_to(self.root)}{'/' if is_dir else ''} "
                                     f"(want {CHECKPOINT_DIR}/, {TEXT_TOKENIZER_DIR}/, {FAST_TOKENIZER_DIR}/, "
                                     "as `tokensteer train` writes best/)")
        return self

    @property
    def built_here(self) -> bool:
        """Built by this project (it carries an architecture override), like the embedded policy;
        not a converted checkpoint (`source.SOURCE_FILE`: small converted ones carry an override too)."""
        from .source import SOURCE_FILE

        return self.arch_file.is_file() and not (self.checkpoint / SOURCE_FILE).is_file()

    def read_arch(self) -> "TinyArch | None":
        """The architecture override, or None for a standard (full-size) checkpoint."""
        return read_arch(self.checkpoint)

    def read_stats(self) -> dict[str, dict[str, list[float]]]:
        """`stats.json` as written (JSON lists)."""
        return json.loads(self.stats_file.read_text())

    def weights_sha256(self) -> str:
        """sha256 (hex) of `model.safetensors`."""
        h = hashlib.sha256()
        with self.weights.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return h.hexdigest()

    # ----- writing --------------------------------------------------------------------------
    def write_stats(self, stats: dict[str, Any], path: Path | None = None) -> Path:
        """Write statistics as `stats.json` (into `checkpoint/`, or to `path`)."""
        path = self.stats_file if path is None else path
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(stats, indent=2))
        return path

    def write_checkpoint(self, policy: Any, arch: "TinyArch | None", stats: dict[str, Any], *,
                         lerobot_processors: bool = True) -> Path:
        """Save a (trained or random) PI0FastPolicy into `checkpoint/` as the policy service loads
        it: `save_pretrained` output, the architecture override (small models), `stats.json` and,
        unless disabled, LeRobot's own pre/post-processor files (whose normaliser holds the same
        statistics). The tokenizer directories are written by whoever fits them. Returns `checkpoint/`."""
        ckpt = self.checkpoint
        policy.save_pretrained(ckpt)
        if arch is not None:
            self.arch_file.write_text(json.dumps(asdict(arch), indent=2))
        self.write_stats(stats)
        if lerobot_processors:
            import torch
            from lerobot.policies.pi0_fast.processor_pi0_fast import make_pi0_fast_pre_post_processors

            tensors = {f: {k: torch.tensor(v, dtype=torch.float32) for k, v in d.items()} for f, d in stats.items()}
            pre, post = make_pi0_fast_pre_post_processors(policy.config, tensors)
            pre.save_pretrained(ckpt)
            post.save_pretrained(ckpt)
        return ckpt


def read_arch(checkpoint: str | Path) -> "TinyArch | None":
    """The architecture override of a checkpoint directory, or None for a standard one."""
    from .tiny import TinyArch

    path = Path(checkpoint) / ARCH_FILE
    return TinyArch(**json.loads(path.read_text())) if path.is_file() else None


# ----- any LeRobot checkpoint directory (a policy directory's `checkpoint/`, or a real one of any name)
def config_file(checkpoint: str | Path) -> Path:
    """LeRobot's `config.json` of a checkpoint directory."""
    return Path(checkpoint) / CONFIG_FILE


def weights_file(checkpoint: str | Path) -> Path:
    """The `model.safetensors` of a checkpoint directory."""
    return Path(checkpoint) / WEIGHTS_FILE


def stats_file(checkpoint: str | Path) -> Path:
    """Where a checkpoint directory keeps this project's `stats.json`."""
    return Path(checkpoint) / STATS_FILE


def lerobot_normalizer_files(checkpoint: str | Path) -> list[Path]:
    """LeRobot's saved normaliser state files in a checkpoint directory, sorted."""
    return sorted(Path(checkpoint).glob(LEROBOT_NORMALIZER_GLOB))
