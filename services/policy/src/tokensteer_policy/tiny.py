"""Tiny π0-FAST models built from LeRobot's real classes, for tests, benchmarks and the embedded policy.

LeRobot 0.6.1 only knows the `gemma_2b` / `gemma_300m` widths and hard-codes the PaliGemma
vocabulary (257152) and the SigLIP So400m vision tower. `architecture(arch)` temporarily swaps
the Gemma config lookup and the PaliGemma constructor of `modeling_pi0_fast` so that the very
same `PI0FastPolicy` / `PI0FastPytorch` classes build a tiny network. The override is written
next to the checkpoint (`policy_dir.ARCH_FILE`) and re-applied by the loader, so a tiny
checkpoint goes through the real `from_pretrained` path.

`build_tiny_checkpoint(root)` writes a complete, self-contained policy directory (`PolicyDir`):
a text tokenizer (built with `tokenizers`: bos/eos/pad/unk, `Action`, `:`, `|`, `▁|`, prompt
words, the 256 state bins, FAST ids mapped to the top of the vocabulary as LeRobot maps them), a
FAST processor directory (`tokensteer_proto.fast`) and the checkpoint (`PolicyDir.write_checkpoint`).
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .policy_dir import PolicyDir

SKIP_TOKENS = 128
"""LeRobot's offset of the FAST ids below the top of the text vocabulary (FAST id t is text id
`vocab_size - 1 - SKIP_TOKENS - t`)."""

_LOCK = threading.RLock()

DEFAULT_WORDS = (
    "task state pick up the a an block cube bowl place put in into on of and to it plate sponge "
    "drawer close open banana move left right forward back up down red blue green yellow "
    "rectangular small big"
).split()


@dataclass(frozen=True)
class TinyArch:
    """Widths of a tiny π0-FAST (Gemma decoder + SigLIP vision tower)."""

    width: int = 64
    depth: int = 2
    mlp_dim: int = 128
    num_heads: int = 2
    num_kv_heads: int = 1
    head_dim: int = 32
    vocab_size: int = 4096
    vision_width: int = 32
    vision_depth: int = 1
    vision_heads: int = 2
    vision_mlp: int = 64
    image_size: int = 32
    patch_size: int = 16


@contextlib.contextmanager
def architecture(arch: TinyArch | None) -> Iterator[None]:
    """Within this block LeRobot's pi0_fast builds `arch` instead of gemma_2b/gemma_300m."""
    if arch is None:
        yield
        return
    from lerobot.policies.pi0_fast import modeling_pi0_fast as mp

    with _LOCK:
        orig_cfg, orig_cls = mp.get_gemma_config, mp.PaliGemmaForConditionalGenerationWithPiGemma

        def gemma_config(variant: str) -> object:
            return mp.GemmaConfig(arch.width, arch.depth, arch.mlp_dim, arch.num_heads, arch.num_kv_heads, arch.head_dim)

        def paligemma(config: object) -> object:
            text, vision = config.text_config, config.vision_config
            config._vocab_size = arch.vocab_size  # noqa: SLF001
            config.image_token_index = arch.vocab_size - 1
            text.vocab_size = arch.vocab_size
            vision.hidden_size = arch.vision_width
            vision.intermediate_size = arch.vision_mlp
            vision.num_hidden_layers = arch.vision_depth
            vision.num_attention_heads = arch.vision_heads
            vision.image_size = arch.image_size
            vision.patch_size = arch.patch_size
            vision.projection_dim = arch.width
            config.projection_dim = arch.width
            config.hidden_size = arch.width
            return orig_cls(config)

        mp.get_gemma_config, mp.PaliGemmaForConditionalGenerationWithPiGemma = gemma_config, paligemma
        try:
            yield
        finally:
            mp.get_gemma_config, mp.PaliGemmaForConditionalGenerationWithPiGemma = orig_cfg, orig_cls


def build_text_tokenizer(directory: str | Path, vocab_size: int, fast_vocab: int, words: tuple[str, ...] = DEFAULT_WORDS) -> Path:
    """A word-level text tokenizer in PaliGemma's layout (pad 0, eos 1, bos 2, unk 3; FAST id t at
    `vocab_size - 1 - 128 - t`), saved where `AutoTokenizer.from_pretrained` reads it. It adds BOS
    by default (as PaliGemma does), and honours LeRobot's `add_eos_token`/`add_bos_token`."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    base = ["<pad>", "<eos>", "<bos>", "<unk>", "Action", ":", "|", "▁|", "Task", "State", ",", ";", "\n", "."]
    base += [str(i) for i in range(256)]
    base += [w for w in dict.fromkeys(words) if w not in base]
    first_fast = vocab_size - 1 - SKIP_TOKENS - (fast_vocab - 1)
    if len(base) > first_fast:
        raise ValueError(f"vocab_size {vocab_size} leaves no room for {len(base)} text tokens and {fast_vocab} FAST tokens")
    vocab = {tok: i for i, tok in enumerate(base)}
    for i in range(len(base), vocab_size):
        t = vocab_size - 1 - SKIP_TOKENS - i
        vocab[f"<fast{t}>" if 0 <= t < fast_vocab else f"<unused{i}>"] = i
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Split("\n", behavior="isolated"), pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()]
    )
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                                   unk_token="<unk>", add_bos_token=True, add_eos_token=False)
    root = Path(directory)
    fast.save_pretrained(root)
    return root


def random_chunks(n: int, horizon: int, dim: int, seed: int = 0) -> np.ndarray:
    """Smooth random normalised chunks in [-1, 1] (for fitting a FAST vocabulary in tests)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, horizon)[None, :, None]
    a = rng.uniform(-0.8, 0.8, (n, 1, dim)) + rng.uniform(-0.3, 0.3, (n, 1, dim)) * np.sin(
        2 * np.pi * rng.uniform(0.2, 1.0, (n, 1, dim)) * t + rng.uniform(0, 6.3, (n, 1, dim))
    )
    return np.clip(a, -1, 1)


@dataclass
class TinyCheckpoint:
    """Paths of a checkpoint written by `build_tiny_checkpoint`."""

    root: Path
    """The checkpoint directory (`PolicyDir.checkpoint`)."""
    text_tokenizer: Path
    fast_tokenizer: Path
    arch: TinyArch = field(default_factory=TinyArch)
    policy_dir: PolicyDir | None = None
    """The whole policy directory (`root` is its `checkpoint`)."""


def tiny_config(arch: TinyArch | None, text_dir: Path, fast_dir: Path, horizon: int = 10, action_dim: int = 8,
                n_cameras: int = 3, *, variant: str = "gemma_300m", dtype: str = "float32", device: str = "cpu"):
    """A DROID-shaped PI0FastConfig (3 cameras, 8-dim state and action, quantile normalisation,
    n_action_steps = chunk_size). `arch=None` keeps LeRobot's full-size `variant` and 224 px images."""
    from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.policies.pi0_fast.configuration_pi0_fast import PI0FastConfig

    side = arch.image_size if arch is not None else 224
    names = {1: ["exterior_image_1_left"], 2: ["exterior_image_1_left", "wrist_image_left"],
             3: ["exterior_image_1_left", "zero_image", "wrist_image_left"]}.get(n_cameras, [f"cam{i}" for i in range(n_cameras)])
    inputs = {f"observation.images.{n}": PolicyFeature(FeatureType.VISUAL, (3, side, side)) for n in names}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (action_dim,))
    return PI0FastConfig(
        paligemma_variant=variant,
        action_expert_variant="gemma_300m",
        dtype=dtype,
        chunk_size=horizon,
        n_action_steps=horizon,
        max_state_dim=action_dim,
        max_action_dim=action_dim,
        max_action_tokens=128,
        max_decoding_steps=128,
        image_resolution=(side, side),
        tokenizer_max_length=64,
        text_tokenizer_name=str(text_dir),
        action_tokenizer_name=str(fast_dir),
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        normalization_mapping={
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.QUANTILES,
            "ACTION": NormalizationMode.QUANTILES,
        },
        device=device,
        push_to_hub=False,
    )


def build_tiny_policy(arch: TinyArch, text_dir: Path, fast_dir: Path, seed: int = 0, **config_kw):
    """A randomly initialised PI0FastPolicy of architecture `arch` (LeRobot's classes)."""
    import torch
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy

    torch.manual_seed(seed)
    with architecture(arch):
        return PI0FastPolicy(tiny_config(arch, text_dir, fast_dir, **config_kw))


def build_tiny_checkpoint(root: str | Path, arch: TinyArch = TinyArch(), *, seed: int = 0, fast_vocab: int = 256,
                          horizon: int = 10, action_dim: int = 8, stats: dict | None = None,
                          fast_chunks: np.ndarray | None = None) -> TinyCheckpoint:
    """Write tokenizers, a random tiny π0-FAST and stats as a policy directory at `root`."""
    from tokensteer_proto.fast import FastTokenizer

    layout = PolicyDir(Path(root))
    layout.root.mkdir(parents=True, exist_ok=True)
    chunks = random_chunks(400, horizon, action_dim, seed) if fast_chunks is None else fast_chunks
    fast = FastTokenizer.fit(chunks, scale=10.0, vocab_size=fast_vocab)
    fast_dir = fast.save(layout.fast_tokenizer)
    text_dir = build_text_tokenizer(layout.text_tokenizer, arch.vocab_size, fast.vocab_size)
    policy = build_tiny_policy(arch, text_dir, fast_dir, seed, horizon=horizon, action_dim=action_dim)
    if stats is None:
        rng = np.random.default_rng(seed + 1)
        stats = {
            "action": {"q01": rng.uniform(-1.5, -0.5, action_dim).tolist(), "q99": rng.uniform(0.5, 1.5, action_dim).tolist()},
            "observation.state": {"q01": [-2.8] * (action_dim - 1) + [0.0], "q99": [2.8] * (action_dim - 1) + [1.0]},
        }
    ckpt = layout.write_checkpoint(policy, arch, stats)
    return TinyCheckpoint(root=ckpt, text_tokenizer=text_dir, fast_tokenizer=fast_dir, arch=arch, policy_dir=layout)
