"""Train the embedded π0-FAST: LeRobot's `PI0FastPytorch` at a tiny size, next-token loss on FAST chunks.

Steps: load the demonstrations, compute quantile statistics (actions and state), normalise the
label chunks to [-1, 1], fit the project's FAST tokenizer on them, build the text tokenizer and
the tiny policy with the policy package's factory, then train with AdamW on LeRobot's own
training forward (`PI0FastPytorch.forward`), token layout = the backend's `training` layout:
prompt `[BOS] Task: ..., State: ...;\\n` (bidirectional) and the causal block
`[BOS, Action, :, FAST..., |, EOS]`.

The run directory holds `last.pt` (model + optimiser + RNG + history: resumable), the loss curve
`loss.png`, `history.json`, the run's tokenizers and statistics (named as in a policy directory),
and `best/` - the best-validation checkpoint as a policy directory (`PolicyDir`), the layout the
policy service loads.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tokensteer_policy.policy_dir import PolicyDir
from tokensteer_proto.robot import ACTION_DIM

if TYPE_CHECKING:
    import torch

HORIZON = 10
"""Actions per chunk: a training choice, saved as the checkpoint's `chunk_size` (eval reads it there)."""
IMAGE_FEATURES = ("observation.images.exterior_image_1_left", "observation.images.wrist_image_left")
"""Policy input names (the backend maps two image inputs to the exterior and wrist cameras, in order)."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    data: Path | str
    """Dataset directory written by `tokensteer collect` (several: comma-separated)."""
    out: Path
    """Run directory (resumes when it holds `last.pt`)."""
    seed: int = 0
    tasks: tuple[str, ...] | None = None
    """Train only on these tasks' episodes (default: every episode of the datasets)."""
    steps: int = 8000
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup: int = 300
    eval_every: int = 250
    patience: int = 10
    """Early stopping: evaluations without a new best validation loss."""
    val_fraction: float = 0.05
    """Fraction of episodes held out for validation."""
    val_batches: int = 8
    fast_vocab: int = 512
    fast_scale: float = 10.0
    width: int = 128
    depth: int = 4
    mlp_dim: int = 256
    num_heads: int = 4
    head_dim: int = 32
    vocab_size: int = 1024
    vision_width: int = 64
    vision_depth: int = 2
    vision_mlp: int = 128
    patch_size: int = 16
    shift: int = 3
    """Random image translation (pixels) for augmentation; 0 turns it off."""
    threads: int = 1
    device: str = "cpu"
    """torch device the run trains on (`cuda` on a GPU). Checkpoints load on any device; a run
    resumed on another device continues from the same weights and optimiser state (its batches'
    random draws are the same, the GPU's own kernels' rounding is not)."""
    init_from: Path | None = None
    """Warm start: a trained policy directory (`PolicyDir`) whose
    weights, tokenizers and statistics are reused (new data is tokenised with the same FAST vocabulary).
    Its images may have another size and `patch_size` another value (the patch kernel and position
    embedding are resampled) and this run may be deeper (`depth`, `vision_depth`: the new layers
    start as identity layers), see `transplant.py`; every other shape must match."""
    time_budget_s: float | None = None
    """Stop (saving everything) after this much wall time in this invocation."""

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.eval_every < 1:
            raise ValueError("steps, batch_size and eval_every must be >= 1")
        if not 0 < self.val_fraction < 0.5:
            raise ValueError("val_fraction must be in (0, 0.5)")
        import torch

        try:
            kind = torch.device(self.device).type
        except RuntimeError as exc:
            raise ValueError(f"device {self.device!r}: {exc}") from exc
        if kind == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device {self.device!r}: no CUDA GPU here (torch {torch.__version__})")
        if kind not in ("cpu", "cuda"):
            raise ValueError(f"device {self.device!r}: training runs on cpu or cuda")

    def arch(self, image_size: int):
        from tokensteer_policy.tiny import TinyArch

        return TinyArch(width=self.width, depth=self.depth, mlp_dim=self.mlp_dim, num_heads=self.num_heads,
                        num_kv_heads=1, head_dim=self.head_dim, vocab_size=self.vocab_size,
                        vision_width=self.vision_width, vision_depth=self.vision_depth, vision_heads=2,
                        vision_mlp=self.vision_mlp, image_size=image_size, patch_size=self.patch_size)


@dataclass
class Encoded:
    """Token tensors for every frame (padded), ready to batch."""

    prompt: np.ndarray
    prompt_mask: np.ndarray
    block: np.ndarray
    block_mask: np.ndarray
    n_fast: np.ndarray
    """FAST tokens per chunk."""


@dataclass
class History:
    step: list[int] = field(default_factory=list)
    train: list[float] = field(default_factory=list)
    val: list[float] = field(default_factory=list)
    best_val: float = math.inf
    best_step: int = 0
    since_best: int = 0
    wall_s: float = 0.0


def build_policy_files(cfg: TrainConfig, out: Path, norm_chunks: np.ndarray, stats: dict, image_size: int):
    """Fit FAST, write tokenizers, build the tiny policy; returns (policy, arch, fast tokenizer)."""
    from tokensteer_policy.tiny import build_text_tokenizer
    from tokensteer_proto.fast import FastTokenizer

    files = PolicyDir(out)
    fast = FastTokenizer.fit(norm_chunks, scale=cfg.fast_scale, vocab_size=cfg.fast_vocab)
    fast_dir = fast.save(files.fast_tokenizer)
    arch = cfg.arch(image_size)
    text_dir = build_text_tokenizer(files.text_tokenizer, arch.vocab_size, fast.vocab_size)
    policy = _policy(arch, text_dir, fast_dir, cfg.seed)
    files.write_stats(stats, _run_stats(out))
    return policy, arch, fast


def _run_stats(out: Path) -> Path:
    """The run directory's statistics (beside its tokenizers; `best/` gets a copy in its checkpoint)."""
    from tokensteer_policy.policy_dir import STATS_FILE

    return out / STATS_FILE


def _policy(arch, text_dir: Path, fast_dir: Path, seed: int):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy
    import torch
    from tokensteer_policy.tiny import architecture, tiny_config

    cfg = tiny_config(arch, text_dir, fast_dir, horizon=HORIZON, action_dim=ACTION_DIM, n_cameras=2)
    feats = {k: PolicyFeature(FeatureType.VISUAL, (3, arch.image_size, arch.image_size)) for k in IMAGE_FEATURES}
    feats["observation.state"] = cfg.input_features["observation.state"]
    cfg.input_features = feats
    torch.manual_seed(seed)
    with architecture(arch):
        return PI0FastPolicy(cfg)


def encode_frames(model, fast, instructions: list[str], states: np.ndarray, norm_chunks: np.ndarray) -> Encoded:
    """Prompt ids (the backend's own prompt builder) and causal action blocks for every frame."""
    tok = model.tokenizer
    vocab = model.vocab
    cache: dict[tuple, list[int]] = {}
    prompts = []
    for ins, st in zip(instructions, states):
        key = (ins, tuple(np.round(st, 6)))
        if key not in cache:
            cache[key] = [model.bos_id] + tok.encode(model.prompt(ins, st), add_special_tokens=False)
        prompts.append(cache[key])
    blocks, n_fast = [], []
    eos = int(tok.eos_token_id)
    for chunk in norm_chunks:
        ids = fast.encode(chunk)
        n_fast.append(len(ids))
        blocks.append([*vocab.start_ids, *vocab.prefix_ids, *vocab.to_text(ids.tolist()), vocab.end_id, eos])
    return Encoded(*_pad(prompts), *_pad(blocks), np.asarray(n_fast))


def _pad(seqs: list[list[int]]) -> tuple[np.ndarray, np.ndarray]:
    n = max(len(s) for s in seqs)
    ids = np.zeros((len(seqs), n), dtype=np.int64)
    mask = np.zeros((len(seqs), n), dtype=bool)
    for i, s in enumerate(seqs):
        ids[i, : len(s)] = s
        mask[i, : len(s)] = True
    return ids, mask


class Batcher:
    """Random batches of (images, prompt, action block) as torch tensors."""

    def __init__(self, ext: np.ndarray, wri: np.ndarray, enc: Encoded, index: np.ndarray, shift: int, rng: np.random.Generator,
                 device: str = "cpu") -> None:
        self.ext, self.wri, self.enc, self.index, self.shift, self.rng = ext, wri, enc, index, shift, rng
        self.device = device

    def _images(self, imgs: np.ndarray, augment: bool):
        import torch

        x = imgs
        if augment and self.shift > 0:
            s = self.shift
            padded = np.pad(x, ((0, 0), (s, s), (s, s), (0, 0)), mode="edge")
            dx, dy = self.rng.integers(0, 2 * s + 1, (2, len(x)))
            x = np.stack([padded[i, dy[i]:dy[i] + x.shape[1], dx[i]:dx[i] + x.shape[2]] for i in range(len(x))])
        t = torch.from_numpy(np.ascontiguousarray(x)).float().div_(255.0).permute(0, 3, 1, 2)
        return t

    def batch(self, rows: np.ndarray, augment: bool):
        import torch

        e = self.enc
        pl = int(e.prompt_mask[rows].sum(1).max())
        bl = int(e.block_mask[rows].sum(1).max())
        batch = {
            IMAGE_FEATURES[0]: self._images(self.ext[rows], augment),
            IMAGE_FEATURES[1]: self._images(self.wri[rows], augment),
            "tokens": torch.from_numpy(e.prompt[rows, :pl]),
            "masks": torch.from_numpy(e.prompt_mask[rows, :pl]),
            "block": torch.from_numpy(e.block[rows, :bl]),
            "block_mask": torch.from_numpy(e.block_mask[rows, :bl]),
        }
        return {k: v.to(self.device) for k, v in batch.items()}

    def sample(self, n: int):
        return self.batch(self.rng.choice(self.index, n), augment=True)


def loss_of(policy, batch) -> "torch.Tensor":
    images, img_masks = policy._preprocess_images({k: batch[k] for k in IMAGE_FEATURES})  # noqa: SLF001
    out = policy.model.forward(images, img_masks, batch["tokens"], batch["masks"], batch["block"], batch["block_mask"])
    return out["loss"]


def save_checkpoint(policy, arch, src: Path, dest: Path) -> Path:
    """Write `dest` as a policy directory (`PolicyDir.write_checkpoint`: weights, arch, stats,
    LeRobot's processor files; the run's tokenizers copied), replacing it whole."""
    tmp = PolicyDir(dest.with_name(dest.name + ".tmp"))
    run = PolicyDir(src)
    shutil.rmtree(tmp.root, ignore_errors=True)
    tmp.write_checkpoint(policy, arch, json.loads(_run_stats(src).read_text()))
    shutil.copytree(run.text_tokenizer, tmp.text_tokenizer)
    shutil.copytree(run.fast_tokenizer, tmp.fast_tokenizer)
    shutil.rmtree(dest, ignore_errors=True)
    tmp.root.rename(dest)
    return dest


def plot(history: History, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(history.step, history.train, label="train (running mean)")
    ax.plot(history.step, history.val, label="validation")
    ax.axvline(history.best_step, color="grey", ls=":", label=f"best {history.best_val:.3f} @ {history.best_step}")
    ax.set_xlabel("step")
    ax.set_ylabel("next-token cross-entropy")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@dataclass
class Stopwatch:
    """Wall time spent training, summed over invocations (kept in the history)."""

    mark: float = field(default_factory=time.perf_counter)

    def lap(self, history: History) -> float:
        now = time.perf_counter()
        history.wall_s += now - self.mark
        self.mark = now
        return history.wall_s


@dataclass
class Run:
    """Everything a training run needs, however it started (fresh, warm, or resumed)."""

    policy: Any
    arch: Any
    batcher: Batcher
    val_batches: list
    opt: Any
    sched: Any
    history: History
    step: int
    rng: np.random.Generator
    frames: int
    fast_tokens_mean: float
    clock: Stopwatch = field(default_factory=Stopwatch)


def _write_config(cfg: TrainConfig, out: Path, resume: bool) -> None:
    """Record the run's config; a resume must keep what shapes the data, model and split."""
    if resume:
        saved = json.loads((out / "config.json").read_text())
        for key in ("data", "tasks", "seed", "fast_vocab", "width", "depth", "vision_depth", "patch_size", "vocab_size"):
            if str(saved.get(key)) != str(getattr(cfg, key)):
                raise ValueError(f"{out} was started with {key}={saved.get(key)}, not {getattr(cfg, key)}")
    else:
        (out / "config.json").write_text(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()}, indent=2))


def _copy_policy_files(init: Path, out: Path) -> None:
    """Warm start: the run uses the initial policy's tokenizers and statistics unchanged."""
    initial, run = PolicyDir(init), PolicyDir(out)
    for theirs, mine in ((initial.text_tokenizer, run.text_tokenizer), (initial.fast_tokenizer, run.fast_tokenizer)):
        shutil.rmtree(mine, ignore_errors=True)
        shutil.copytree(theirs, mine)
    shutil.copy(initial.stats_file, _run_stats(out))


def _fresh_stats(demos) -> dict:
    from .data import quantile_stats

    # the gripper's command is pinned: open/closed normalise to exactly -1/+1
    return {"action": quantile_stats(demos.action, gripper=ACTION_DIM - 1), "observation.state": quantile_stats(demos.state)}


def _load_policy_files(cfg: TrainConfig, out: Path, image_size: int, warm_from: Path | None, report):
    """(policy, arch, fast) from the run's own tokenizer files; warm start loads the initial weights."""
    from tokensteer_proto.fast import FastTokenizer

    run = PolicyDir(out)
    fast = FastTokenizer.load(run.fast_tokenizer)
    arch = cfg.arch(image_size)
    policy = _policy(arch, run.text_tokenizer, run.fast_tokenizer, cfg.seed)
    if warm_from is not None:
        from tokensteer_policy.lerobot_backend import load_policy

        from .transplant import transplant

        init_policy = load_policy(PolicyDir(warm_from).checkpoint, run.text_tokenizer, run.fast_tokenizer, device="cpu")
        transplant(policy, init_policy.state_dict(), report)  # equal shapes copied; new geometry resampled, new layers grown
        report(f"[train] warm start from {warm_from}")
    return policy, arch, fast


def prepare(cfg: TrainConfig, report=print) -> Run:
    """Load the data and build the run: fresh (fit stats + FAST, random weights), warm (reuse an
    initial policy's tokenizers, stats and weights) or resumed (everything from `last.pt`)."""
    import torch
    from tokensteer_policy.lerobot_backend import Pi0FastModel
    from tokensteer_proto.messages import NormStats
    from tokensteer_proto.normalize import Normalizer

    from .data import load_demos

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    resume = (out / "last.pt").is_file()
    warm = not resume and cfg.init_from is not None
    _write_config(cfg, out, resume)
    demos = load_demos(cfg.data, tasks=cfg.tasks)
    chunks = demos.chunks(HORIZON)
    if warm:
        _copy_policy_files(Path(cfg.init_from), out)
    stats = json.loads(_run_stats(out).read_text()) if resume or warm else _fresh_stats(demos)
    norm = Normalizer("quantile", NormStats(q01=np.array(stats["action"]["q01"]), q99=np.array(stats["action"]["q99"])), ACTION_DIM)
    norm_chunks = norm.normalize(chunks)
    image_size = demos.exterior.shape[1]
    if resume or warm:
        policy, arch, fast = _load_policy_files(cfg, out, image_size, Path(cfg.init_from) if warm else None, report)
    else:
        policy, arch, fast = build_policy_files(cfg, out, norm_chunks, stats, image_size)
    st = stats["observation.state"]
    model = Pi0FastModel(policy, state_q01=np.array(st["q01"]), state_q99=np.array(st["q99"]))
    enc = encode_frames(model, fast, demos.instruction, demos.state, norm_chunks)
    n_params = sum(p.numel() for p in policy.parameters())
    report(f"[train] {len(demos)} frames, {len(set(demos.episode.tolist()))} episodes; FAST tokens/chunk mean "
           f"{enc.n_fast.mean():.1f} p95 {np.percentile(enc.n_fast, 95):.0f} max {enc.n_fast.max()}; {n_params / 1e6:.2f} M parameters")

    rng = np.random.default_rng(cfg.seed)
    eps = np.unique(demos.episode)
    val_eps = set(rng.choice(eps, max(1, int(len(eps) * cfg.val_fraction)), replace=False).tolist())
    is_val = np.isin(demos.episode, list(val_eps))
    policy.to(cfg.device)
    batcher = Batcher(demos.exterior, demos.wrist, enc, np.flatnonzero(~is_val), cfg.shift, rng, cfg.device)
    val_rows = np.random.default_rng(cfg.seed + 1).choice(np.flatnonzero(is_val), cfg.val_batches * cfg.batch_size)
    val_batches = [batcher.batch(val_rows[i * cfg.batch_size:(i + 1) * cfg.batch_size], augment=False) for i in range(cfg.val_batches)]

    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.95))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / cfg.warmup) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / cfg.steps))))
    run = Run(policy, arch, batcher, val_batches, opt, sched, History(), 0, rng, len(demos), float(enc.n_fast.mean()))
    if resume:
        ck = torch.load(out / "last.pt", weights_only=False, map_location=cfg.device)
        policy.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        sched.load_state_dict(ck["sched"])
        run.history, run.step = History(**ck["history"]), ck["step"]
        rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"].cpu())
        report(f"[train] resumed at step {run.step} (best val {run.history.best_val:.4f} @ {run.history.best_step})")
    return run


# ----- callbacks: each sees every validation and may end the run (with a reason) ---------------
class Callback:
    """Called after each validation (`history` already holds it); returns a stop reason or None."""

    def on_validation(self, run: Run, improved: bool) -> str | None:
        return None


@dataclass
class BestCheckpoint(Callback):
    """Writes `out/best` in the loadable layout whenever validation improves."""

    out: Path

    def on_validation(self, run: Run, improved: bool) -> str | None:
        if improved:
            save_checkpoint(run.policy, run.arch, self.out, self.out / "best")
        return None


@dataclass
class EarlyStopping(Callback):
    patience: int
    """Validations without a new best."""

    def on_validation(self, run: Run, improved: bool) -> str | None:
        return "early_stopping" if run.history.since_best >= self.patience else None


@dataclass
class TimeBudget(Callback):
    seconds: float | None
    started: float = field(default_factory=time.perf_counter)

    def on_validation(self, run: Run, improved: bool) -> str | None:
        over = self.seconds is not None and time.perf_counter() - self.started > self.seconds
        return "time_budget" if over else None


@dataclass
class SaveState(Callback):
    """`last.pt` (resumable: model, optimiser, scheduler, RNG, history), history.json, loss.png."""

    out: Path

    def on_validation(self, run: Run, improved: bool) -> str | None:
        self.save(run)
        return None

    def save(self, run: Run) -> None:
        import torch

        run.clock.lap(run.history)
        last = self.out / "last.pt"
        tmp = last.with_suffix(".tmp")
        torch.save({"model": run.policy.state_dict(), "opt": run.opt.state_dict(), "sched": run.sched.state_dict(),
                    "step": run.step, "history": asdict(run.history), "rng": run.rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state()}, tmp)
        tmp.replace(last)
        (self.out / "history.json").write_text(json.dumps(asdict(run.history), indent=2))
        if run.history.step:
            plot(run.history, self.out / "loss.png")


def validation_loss(run: Run) -> float:
    import torch

    run.policy.eval()
    with torch.no_grad():
        v = float(np.mean([loss_of(run.policy, b).item() for b in run.val_batches]))
    run.policy.train()
    return v


def fit(run: Run, steps: int, eval_every: int, batch_size: int, callbacks: list[Callback], report=print) -> str:
    """AdamW steps on random batches, validating every `eval_every`; returns why it stopped."""
    import torch
    from tqdm import tqdm

    hist = run.history
    run.policy.train()
    running: list[float] = []
    bar = tqdm(total=steps, initial=run.step, desc="train", mininterval=10, dynamic_ncols=False, ncols=100)
    try:
        while run.step < steps:
            loss = loss_of(run.policy, run.batcher.sample(batch_size))
            run.opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(run.policy.parameters(), 1.0)
            run.opt.step()
            run.sched.step()
            run.step += 1
            running.append(loss.item())
            bar.update(1)
            if run.step % eval_every and run.step != steps:
                continue
            v = validation_loss(run)
            hist.step.append(run.step)
            hist.train.append(float(np.mean(running)))
            hist.val.append(v)
            running = []
            improved = v < hist.best_val
            if improved:
                hist.best_val, hist.best_step, hist.since_best = v, run.step, 0
            else:
                hist.since_best += 1
            bar.set_postfix(train=f"{hist.train[-1]:.3f}", val=f"{v:.3f}", best=f"{hist.best_val:.3f}")
            report(f"[train] step {run.step} train {hist.train[-1]:.4f} val {v:.4f} best {hist.best_val:.4f} @ {hist.best_step} "
                   f"({run.clock.lap(hist):.0f} s)")
            reasons = [c.on_validation(run, improved) for c in callbacks]
            stop = next((r for r in reasons if r), None)
            if stop:
                return stop
        return "steps"
    finally:
        bar.close()


def train(cfg: TrainConfig, report=print) -> dict:
    """Train (or resume) and return a summary; everything is saved and resumable at each validation."""
    import torch

    torch.set_num_threads(cfg.threads)
    budget = TimeBudget(cfg.time_budget_s)
    out = Path(cfg.out)
    run = prepare(cfg, report)
    saver = SaveState(out)
    stopped = fit(run, cfg.steps, cfg.eval_every, cfg.batch_size,
                  [BestCheckpoint(out), saver, EarlyStopping(cfg.patience), budget], report)
    saver.save(run)
    hist = run.history
    summary = {"stopped": stopped, "step": run.step, "best_val": hist.best_val, "best_step": hist.best_step,
               "train_wall_s": round(hist.wall_s, 1), "frames": run.frames,
               "parameters": sum(p.numel() for p in run.policy.parameters()),
               "fast_tokens_mean": run.fast_tokens_mean, "checkpoint": str(out / "best")}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
