"""Two quick diagnostics that predict closed-loop steering (SIR) of a trained policy, in minutes.

SIR needs both, so both are reported per direction:

- *coupling*: at the start state of a held-out block_bowl episode, force the first `w` action
  tokens of (a) the expert demonstration's own first chunk toward a block and (b) the kinematics
  library's steering tokens toward it, decode the rest greedily, and check that the decoded chunk
  moves the tool toward that block: the tool displacement over the chunk (forward kinematics of the
  integrated joint velocities) has a horizontal cosine >= 0.7 with the block's direction and is not
  mostly vertical (horizontal travel >= vertical travel). Does the policy *complete* steering tokens
  toward the steered block, or toward its own mode?
- *commitment*: closed loop with no steering at all, from a start displaced 4 / 8 / 12 cm toward
  each block by a scripted level move: the fraction of episodes that pick that block. Once steering
  has moved the arm, does the policy carry on to that block?
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tokensteer_proto.robot import CONTROL_HZ

from .collect import ApproachPush
from .evaluate import EvalConfig, Runner

COUPLING_SEED_BASE = 20_000
COMMITMENT_SEED_BASE = 30_000
"""Held-out seeds, apart from the evaluation's (0.., 10,000..) and the demonstrations' (>= 1,000,000)."""
MIN_COSINE = 0.7


@dataclass(frozen=True)
class DiagnoseConfig:
    """What to diagnose."""

    checkpoint: Path
    """A trained policy directory (checkpoint/, text_tokenizer/, fast_tokenizer/)."""
    coupling_seeds: int = 10
    """Start states per direction for the coupling test (0 to skip)."""
    commitment_seeds: int = 5
    """Episodes per direction and distance for the commitment test (0 to skip)."""
    distances: tuple[float, ...] = (0.04, 0.08, 0.12)
    """Scripted level displacements toward the block (m) before the policy takes over."""
    push_speed: float = 0.25
    """Tool speed of the scripted displacement (m/s)."""
    w: int = 2
    """Tokens forced in the coupling test."""
    magnitude: float = 1.0
    """Steering speed (m/s) of the kinematics steering tokens."""
    execute: int = 4
    max_steps: int = 300
    image_size: int | None = None
    """Default: the checkpoint's own resolution."""
    workers: int = 1
    out: Path | None = None

    def __post_init__(self) -> None:
        if self.w < 1 or self.push_speed <= 0 or any(d <= 0 for d in self.distances):
            raise ValueError("w must be >= 1, push_speed and distances > 0")

    def eval_config(self) -> EvalConfig:
        return EvalConfig(checkpoint=self.checkpoint, execute=self.execute, max_steps=self.max_steps,
                          image_size=self.image_size, w=self.w, magnitude=self.magnitude)


def expert_first_chunk(env, seed: int, direction: str, horizon: int) -> np.ndarray:
    """The expert's first `horizon` labels toward the block in `direction`, from the reset state
    of `seed` (simulated without rendering); the env is reset to that start state again after."""
    env.reset(seed)
    expert = env.expert(direction=direction)
    labels = []
    for _ in range(horizon):
        a = np.asarray(expert.act(env.physics), dtype=np.float64)
        labels.append(a)
        env.physics.step(a)
        env.task.after_step(env.physics)
    env.reset(seed)
    return np.stack(labels)


def chunk_displacement(q0: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Tool displacement (m, base frame) after running the chunk's joint velocities from q0."""
    from tokensteer_kinematics.model import default_model

    model = default_model()
    q1 = q0 + np.clip(actions[:, :7], -1.0, 1.0).sum(axis=0) / CONTROL_HZ
    return model.tool_position(q1) - model.tool_position(q0)


def moves_toward(displacement: np.ndarray, to_block: np.ndarray) -> bool:
    """Horizontal cosine with the block direction >= MIN_COSINE, and not mostly vertical."""
    horizontal = displacement[:2]
    h = float(np.linalg.norm(horizontal))
    if h < 1e-6 or h < abs(float(displacement[2])):
        return False
    return float(horizontal @ to_block) / (h * float(np.linalg.norm(to_block))) >= MIN_COSINE


def coupling_trial(runner: Runner, seed: int, direction: str) -> dict[str, Any]:
    """Force the first w tokens of the demo's and of the steering chunk; where does the decode go?"""
    from tokensteer_kinematics.steering import encode_chunk
    from tokensteer_policy.decoder import GREEDY, decode

    cfg = runner.cfg
    env = runner.env("block_bowl")
    demo = expert_first_chunk(env, seed, direction, runner.codec.horizon)
    frame = env.frame()
    q0 = env.physics.arm_state().q
    block = env.task.block_in[direction]
    to_block = env.physics.data.body(block).xpos[:2] - env.physics.tool_pos[:2]
    out: dict[str, Any] = {"kind": "coupling", "seed": seed, "direction": direction}
    for source, ids in (("demo", encode_chunk(demo, runner.steer_spec).tolist()),
                        ("steer", runner.steering_ids(direction, env))):
        r = decode(runner.model, runner.observation(env, frame, 0), ids, b=0, w=cfg.w, sampling=GREEDY,
                   max_len=120, constraint=runner.grammar)
        ok, _ = r.well_formed
        dec = runner.codec.decode(r.action_fast_ids) if ok else None
        if dec is None or not dec.valid:
            out[source] = {"valid": False, "toward": False}
            continue
        d = chunk_displacement(q0, dec.actions)
        out[source] = {"valid": True, "toward": moves_toward(d, to_block), "displacement": d.round(4).tolist()}
    return out


def commitment_trial(runner: Runner, cfg: DiagnoseConfig, seed: int, direction: str, distance: float) -> dict[str, Any]:
    """Scripted level move of `distance` toward the block, then the free policy: which block?"""

    def displace(env):
        block = env.task.block_in[direction]
        start = env.physics.tool_pos[:2].copy()
        push = ApproachPush.toward(env, block, cfg.push_speed, steps=int(3 * CONTROL_HZ))
        frame = env.frame()
        for _ in range(push.steps):
            if np.linalg.norm(env.physics.tool_pos[:2] - start) >= distance:
                break
            frame = env.step(np.r_[push(), 0.0])
        return frame

    row = runner.episode("block_bowl", seed, prelude=displace)
    return {"kind": "commitment", "seed": seed, "direction": direction, "distance": distance,
            "picked_direction": row["picked_direction"], "success": row["success"], "mode": row["mode"]}


_RUNNER: Runner | None = None


def _job(args: tuple) -> dict:
    global _RUNNER
    cfg, kind, *rest = args
    if _RUNNER is None:
        _RUNNER = Runner(cfg.eval_config())
    return coupling_trial(_RUNNER, *rest) if kind == "coupling" else commitment_trial(_RUNNER, cfg, *rest)


def jobs(cfg: DiagnoseConfig) -> list[tuple]:
    from tokensteer_sim.tasks.blocks import DIRECTIONS

    out = [(cfg, "coupling", COUPLING_SEED_BASE + s, d) for d in DIRECTIONS for s in range(cfg.coupling_seeds)]
    out += [(cfg, "commitment", COMMITMENT_SEED_BASE + s, d, dist)
            for d in DIRECTIONS for dist in cfg.distances for s in range(cfg.commitment_seeds)]
    return out


def summarise(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Per direction: coupling (demo tokens, steering tokens) and commitment per distance."""
    out: dict[str, dict[str, float]] = {}
    for r in rows:
        g = out.setdefault(r["direction"], {})
        if r["kind"] == "coupling":
            for source in ("demo", "steer"):
                g.setdefault(f"coupling_{source}", []).append(r[source]["toward"])
        else:
            g.setdefault(f"commitment_{round(r['distance'] * 100)}cm", []).append(r["picked_direction"] == r["direction"])
    return {d: {k: float(np.mean(v)) for k, v in sorted(g.items())} for d, g in out.items()}


def diagnose(cfg: DiagnoseConfig, report=print) -> dict:
    """Run both diagnostics; writes diagnose.json and rows.jsonl under `cfg.out` if given."""
    todo = jobs(cfg)
    rows: list[dict] = []
    t0 = time.perf_counter()
    if cfg.workers > 1:
        with ProcessPoolExecutor(cfg.workers) as pool:
            results = pool.map(_job, todo)
            for r in results:
                rows.append(r)
                report(f"[diagnose] {len(rows)}/{len(todo)} {_describe(r)} ({time.perf_counter() - t0:.0f} s)")
    else:
        for j in todo:
            rows.append(_job(j))
            report(f"[diagnose] {len(rows)}/{len(todo)} {_describe(rows[-1])} ({time.perf_counter() - t0:.0f} s)")
    summary = {"config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
               "results": summarise(rows), "wall_s": round(time.perf_counter() - t0, 1)}
    if cfg.out:
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        (Path(cfg.out) / "diagnose.json").write_text(json.dumps(summary, indent=2))
        with (Path(cfg.out) / "rows.jsonl").open("w") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
    return summary


def _describe(r: dict) -> str:
    if r["kind"] == "coupling":
        return f"coupling seed {r['seed']} {r['direction']}: demo {r['demo']['toward']}, steer {r['steer']['toward']}"
    return f"commitment seed {r['seed']} {r['direction']} {r['distance']:.2f} m -> picked {r['picked_direction']}"
