"""`convert_openpi`: an openpi π0-FAST checkpoint -> a policy directory the policy service serves.

Input: the directory openpi writes or releases (`gs://openpi-assets/checkpoints/pi0_fast_droid`,
copied to local disk), holding `params/` (orbax OCDBT + zarr; released keys or training-written
`.value` keys; float32 or bfloat16) and `assets/<asset_id>/norm_stats.json`.

Output (`dst`, the layout `tokensteer_policy` loads; `TOKENSTEER_CHECKPOINT=dst/checkpoint`):

    dst/checkpoint/config.json            LeRobot PI0FastConfig, DROID's shapes (3 cameras at 224,
                                          8-dim state and action, chunk 10, quantile normalisation)
    dst/checkpoint/model.safetensors      every PI0FastPytorch tensor (lm_head included: untied)
    dst/checkpoint/stats.json             from norm_stats.json (see stats.py), + the original
    dst/checkpoint/tokensteer_source.json openpi, layout openpi, one decode position skipped
    dst/checkpoint/tokensteer_arch.json   only when the sizes are not gemma_2b + So400m/14
    dst/text_tokenizer/, dst/fast_tokenizer/   when given (copied) or asked for as stand-ins

Tensors are read one leaf (one layer of a scanned leaf) at a time and appended to the safetensors
file as they are made: the peak memory is about the largest decoded on-disk chunk plus one output
tensor, never the model. The result is checked before it is moved into place: every key of
LeRobot's state dict produced with its shape, none left over, and a strict load of the file.
Anything wrong raises `ConversionError` and leaves nothing at `dst`.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..source import CheckpointSource
from ..policy_dir import PolicyDir
from ..tiny import TinyArch, tiny_config
from .errors import ConversionError
from .mapping import FULL_SIZE, OpenpiShapes, check_leaves, plan
from .orbax import OrbaxTree
from .safetensors_stream import StreamWriter, read_header
from .stats import OPENPI_STATS_FILE, QUANTILE_EPS, convert_stats, find_norm_stats
from .verify import MODEL_PREFIX, check_targets, expected_shapes, strict_load

DROID_HORIZON = 10
DROID_ACTION_DIM = 8
OPENPI_MAX_TOKEN_LEN = 250
"""pi0_fast_droid's `max_token_len` (prompt + action tokens)."""
OPENPI_DECODING_STEPS = 256
"""openpi's `max_decoding_steps` for π0-FAST."""


@dataclass
class ConversionReport:
    """What a conversion wrote and checked."""

    dst: Path
    checkpoint: Path
    shapes: OpenpiShapes
    full_size: bool
    tensors: int
    parameters: int
    disk_dtypes: list[str]
    dtype: str
    loaded_strictly: bool
    seconds: float
    tokenizers: dict[str, str] = field(default_factory=dict)

    def summary(self) -> dict:
        """The report as JSON-ready values (what `tokensteer convert openpi` prints)."""
        out = asdict(self)
        out["dst"], out["checkpoint"] = str(self.dst), str(self.checkpoint)
        return out


def architecture_of(shapes: OpenpiShapes) -> TinyArch | None:
    """None for π0-FAST-DROID's own sizes (LeRobot's gemma_2b + So400m), else the override."""
    if shapes == FULL_SIZE:
        return None
    return TinyArch(width=shapes.width, depth=shapes.depth, mlp_dim=shapes.mlp_dim, num_heads=shapes.num_heads,
                    num_kv_heads=shapes.num_kv_heads, head_dim=shapes.head_dim, vocab_size=shapes.vocab_size,
                    vision_width=shapes.vision_width, vision_depth=shapes.vision_depth, vision_heads=shapes.vision_heads,
                    vision_mlp=shapes.vision_mlp, image_size=shapes.image_size, patch_size=shapes.patch_size)


def droid_config(arch: TinyArch | None, text_dir: Path, fast_dir: Path, dtype: str = "float32"):
    """LeRobot's PI0FastConfig for a converted pi0_fast_droid: DROID's shapes, openpi's lengths."""
    cfg = tiny_config(arch, text_dir, fast_dir, DROID_HORIZON, DROID_ACTION_DIM, 3,
                      variant="gemma_2b" if arch is None else "gemma_300m", dtype=dtype)
    cfg.tokenizer_max_length = OPENPI_MAX_TOKEN_LEN
    cfg.max_action_tokens = OPENPI_DECODING_STEPS
    cfg.max_decoding_steps = OPENPI_DECODING_STEPS
    return cfg


def convert_openpi(src: str | Path, dst: str | Path, *, text_tokenizer: str | Path | None = None,
                   fast_tokenizer: str | Path | None = None, standin_tokenizers: bool = False,
                   dtype: str = "float32", asset_id: str | None = None, overwrite: bool = False,
                   verify_load: bool = True, report: Callable[[str], None] = lambda _line: None) -> ConversionReport:
    """Convert the openpi checkpoint directory `src` into the policy directory `dst` (module doc).

    `text_tokenizer` / `fast_tokenizer`: directories to copy beside the checkpoint (PaliGemma's
    tokenizer, `physical-intelligence/fast`); `standin_tokenizers` builds this project's stand-ins
    instead (tests and the fixture only). `dtype`: the safetensors dtype (float32 or bfloat16).
    `verify_load`: finish with a strict load of the written file (memory-mapped)."""
    t0 = time.perf_counter()
    if str(src).startswith(("gs://", "gs:/")):  # Path("gs://x") prints as gs:/x
        raise ConversionError("copy the checkpoint to local disk first (gsutil -m cp -r gs://... DIR), then convert DIR")
    src, dst = Path(src), Path(dst)
    if dtype not in ("float32", "bfloat16"):
        raise ConversionError(f"dtype must be float32 or bfloat16, got {dtype!r}")
    if not (src / "params").is_dir():
        raise ConversionError(f"{src} has no params/ directory (expected openpi's checkpoint: params/ and assets/)")
    if standin_tokenizers and (text_tokenizer or fast_tokenizer):
        raise ConversionError("give tokenizer directories or ask for stand-ins, not both")
    for what, path in (("text tokenizer", text_tokenizer), ("FAST tokenizer", fast_tokenizer)):
        if path is not None and not Path(path).is_dir():
            raise ConversionError(f"{what} directory {path} does not exist")
    if dst.exists() and not overwrite:
        raise ConversionError(f"{dst} already exists (overwrite it with --overwrite)")
    stats_path = find_norm_stats(src, asset_id)
    stats = convert_stats(stats_path, DROID_ACTION_DIM)

    tree = OrbaxTree(src / "params")
    leaf_shapes = {n: leaf.shape for n, leaf in tree.leaves.items()}
    shapes = OpenpiShapes.infer(leaf_shapes)
    check_leaves(leaf_shapes, shapes)
    arch = architecture_of(shapes)
    targets = plan(shapes)
    final = PolicyDir(dst.resolve())
    config = droid_config(arch, final.text_tokenizer, final.fast_tokenizer, dtype)
    check_targets(((t.key, t.shape) for t in targets), expected_shapes(config, arch))
    report(f"{len(tree.leaves)} openpi leaves -> {len(targets)} LeRobot tensors "
           f"({'gemma_2b + So400m/14' if arch is None else 'architecture override'}); mapping checked")

    tmp = dst.parent / f".{dst.name}.converting-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        out = PolicyDir(tmp)
        ckpt = out.checkpoint
        ckpt.mkdir(parents=True)
        params = _write_weights(tree, targets, out.weights, dtype, report)
        header = read_header(out.weights)
        check_targets(((k.removeprefix(MODEL_PREFIX), s) for k, (_, s) in header.items()), {t.key: t.shape for t in targets})
        config.save_pretrained(ckpt)
        if arch is not None:
            out.arch_file.write_text(json.dumps(asdict(arch), indent=2))
        out.write_stats(stats)
        shutil.copyfile(stats_path, ckpt / OPENPI_STATS_FILE)
        tokenizers = _place_tokenizers(out, text_tokenizer, fast_tokenizer, standin_tokenizers, shapes, report)
        CheckpointSource(
            kind="openpi", layout="openpi", position_skip=1, standin_tokenizers=standin_tokenizers,
            details={"src": str(src.resolve()), "asset_id": stats_path.parent.name, "shapes": asdict(shapes),
                     "disk_dtypes": sorted({leaf.dtype for leaf in tree.leaves.values()}), "dtype": dtype,
                     "stats": f"q99 = openpi's q99 + {QUANTILE_EPS} (openpi's quantile range); original in {OPENPI_STATS_FILE}",
                     "tokenizers": tokenizers},
        ).write(ckpt)
        loaded = False
        if verify_load:
            n = strict_load(ckpt)
            loaded = n == len(targets)
            report(f"strict load: {n} tensors")
        if dst.exists():
            shutil.rmtree(dst)
        tmp.rename(dst)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ConversionReport(dst=dst, checkpoint=PolicyDir(dst).checkpoint, shapes=shapes, full_size=arch is None,
                            tensors=len(targets), parameters=params,
                            disk_dtypes=sorted({leaf.dtype for leaf in tree.leaves.values()}), dtype=dtype,
                            loaded_strictly=loaded, seconds=time.perf_counter() - t0, tokenizers=tokenizers)


def _write_weights(tree: OrbaxTree, targets, path: Path, dtype: str, report: Callable[[str], None]) -> int:
    """Stream every target into `path`; a leaf (or one layer of it) is read once for all its targets."""
    params = 0
    last: tuple[str, int | None] | None = None
    data: np.ndarray | None = None
    with StreamWriter(path, [(MODEL_PREFIX + t.key, t.shape) for t in targets], dtype) as out:
        for i, t in enumerate(targets):
            if (t.leaf, t.index) != last:
                data = None  # drop the previous slice before reading the next
                data = tree.read(t.leaf, t.index)
                last = (t.leaf, t.index)
            value = t.transform(data)
            if tuple(value.shape) != t.shape:
                raise ConversionError(f"{t.leaf}[{t.index}] gives {t.key} of shape {value.shape}, expected {t.shape}")
            if not np.all(np.isfinite(value)):
                raise ConversionError(f"{t.leaf} holds non-finite values")
            out.write(MODEL_PREFIX + t.key, value)
            params += value.size
            if i % 100 == 0:
                report(f"  {i}/{len(targets)} tensors written")
    return params


def _place_tokenizers(root: PolicyDir, text: str | Path | None, fast: str | Path | None, standin: bool, shapes: OpenpiShapes,
                      report: Callable[[str], None]) -> dict[str, str]:
    """Copy or build the tokenizer directories beside the checkpoint; say what each one is."""
    out = {}
    if standin:
        from .standins import build_byte_text_tokenizer, build_fast_standin

        build_byte_text_tokenizer(root.text_tokenizer, shapes.vocab_size)
        build_fast_standin(root.fast_tokenizer, DROID_HORIZON, DROID_ACTION_DIM)
        report("stand-in tokenizers built (byte-level text ids 1000 + byte, a trained FAST stand-in): for tests only")
        return {"text": "stand-in", "fast": "stand-in"}
    for kind, where, path in (("text", root.text_tokenizer, text), ("fast", root.fast_tokenizer, fast)):
        if path is not None:
            shutil.copytree(path, where)
            out[kind] = str(Path(path).resolve())
        else:
            out[kind] = "absent"
    return out
