"""Closed-loop evaluation of a trained embedded policy in the sim, in-process.

Like the DROID runtime: every `execute` steps the policy decodes a chunk (the steering decoder
over the LeRobot backend, grammar constraint on by default), the first `execute` actions are run
open loop (clipped to [-1, 1] as the DROID runtime clips), and an invalid chunk is never run: the
arm holds one step and the policy is asked again. Steered mode forces the first `w` action tokens
(from `b`) to the kinematics library's steering tokens for the direction of a chosen block, for the
first `steer_s` seconds of the episode.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from tokensteer_proto.robot import CONTROL_HZ

from tokensteer.experiments.stats import rate


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate."""

    checkpoint: Path
    """A policy directory (`PolicyDir`: what `train` writes as best/)."""
    seeds: int = 40
    """Held-out seeds 0..seeds-1 per (task, instruction) for autonomous runs."""
    steer_seeds: int = 20
    """Seeds per direction for steered block_bowl runs (0 to skip)."""
    steer_seed_base: int = 10_000
    """First steered seed (offset from the autonomous ones); another base gives fresh seeds to confirm
    a checkpoint chosen on the usual ones."""
    tasks: tuple[str, ...] = ("block_bowl", "language_blocks", "scattered_blocks")
    language_seeds: int | None = None
    """Seeds per language_blocks instruction (default: seeds // 4)."""
    execute: int = 4
    """Actions executed per chunk before re-querying (for run 3, 4 raised block_bowl success from 27.5 % to 67.5 %)."""
    max_steps: int | None = None
    """Control steps per episode (default: the task's own limit: 600 for the block tasks, as DROID; 900 drawer / sponge_swap)."""
    grammar: bool = True
    sampling: str = "greedy"
    temperature: float = 1.0
    top_p: float = 1.0
    sample_first: int | None = None
    """With sampling "sample": sample only a chunk's first this-many action tokens, greedy after."""
    sample_chunks: int | None = None
    """With sampling "sample": sample only the episode's first this-many chunks, greedy after."""
    w: int = 2
    b: int = 0
    rule: str = "fixed"
    """Steering rule, in SteeringRule's text form: `fixed`, `soft:beta=4,sigma=4`, `adaptive[:tau=0.5]` (docs/policy.md)."""
    magnitude: float = 1.0
    steer_s: float = 1.0
    image_size: int | None = None
    """Square camera resolution; default: the checkpoint's own (`image_resolution`), else 64."""
    workers: int = 1
    batch: int = 1
    """Episodes each worker runs in lockstep, their decodes batched (`lockstep.py`); 1: one at a time.
    An episode's result does not depend on it (the batched decode gives each row its own decode)."""
    out: Path | None = None
    """Where to write eval.json (and per-episode rows)."""

    def __post_init__(self) -> None:
        if self.execute < 1:  # its upper bound is the policy's horizon, checked when the policy loads
            raise ValueError("execute must be at least 1")
        if self.batch < 1 or self.workers < 1:
            raise ValueError("batch and workers must be at least 1")
        if self.sampling not in ("greedy", "sample"):
            raise ValueError("sampling must be greedy or sample")
        from tokensteer_proto.messages import SteeringRule

        SteeringRule.parse(self.rule)  # a malformed rule fails here, not in the first steered episode

    @property
    def policy(self):
        """The policy directory evaluated (`PolicyDir`)."""
        from tokensteer_policy.policy_dir import PolicyDir

        return PolicyDir(self.checkpoint)


@dataclass
class Runner:
    """The policy (the policy service's own `PolicyEngine`: backend + decoder + codec, built from the
    checkpoint's spec) and the envs of one process."""

    cfg: EvalConfig
    envs: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        import torch
        from tokensteer_kinematics import SteeringSpec
        from tokensteer_policy.engine import PolicyEngine
        from tokensteer_policy.settings import PolicySettings
        from tokensteer_proto import fast
        from tokensteer_proto.messages import SteeringRule

        torch.set_num_threads(1)
        # every field that shapes decoding is given, so TOKENSTEER_* variables meant for a policy
        # service do not change an evaluation
        settings = PolicySettings(backend="checkpoint", policy_dir=self.cfg.policy.root, checkpoint=None, text_tokenizer=None,
                                  fast_tokenizer=None, stats_file=None, device="cpu", dtype="float32",
                                  layout="training", cameras=None, state_clip=None, constrained=self.cfg.grammar,
                                  sampling="greedy", max_len=120, execute_steps=self.cfg.execute, spec_version=None)
        self.engine = PolicyEngine.from_settings(settings)
        """Chunk shape, normalisation and tokenizer all from the checkpoint (no 10 x 8 here)."""
        self.rule = SteeringRule.parse(self.cfg.rule)
        e = self.engine
        tokenizer = fast.load_blob(e.tokenizer_files, time_horizon=e.horizon, action_dim=e.action_dim)
        self.steer_spec = SteeringSpec(e.spec_version, e.horizon, e.action_dim, CONTROL_HZ, e.codec.normalizer, tokenizer)

    @property
    def model(self):
        """The engine's model (for diagnostics that decode by hand)."""
        return self.engine.model

    @property
    def codec(self):
        return self.engine.codec

    @property
    def grammar(self):
        """The engine's grammar constraint, None with `--no-grammar`."""
        return self.engine.grammar if self.engine.constrained else None

    def env(self, task: str, slot: int = 0):
        """The env of `task` for lockstep slot `slot` (slot 0: `envs[task]`), made once."""
        from tokensteer_sim.env import SimEnv

        key = task if slot == 0 else (task, slot)
        if key not in self.envs:
            side = self.cfg.image_size or (self.engine.image_size or (64, 64))[0]
            self.envs[key] = SimEnv(task, side, side, render=True)
        return self.envs[key]

    def observation(self, env, frame, step: int):
        from tokensteer_proto.messages import Observation

        return Observation.now("eval", step, episode_id="eval", step=step, exterior_image=frame.exterior,
                               wrist_image=frame.wrist, joint_position=frame.state.q,
                               gripper_position=float(np.clip(frame.state.gripper, 0, 1)), instruction=env.instruction)

    def steering_ids(self, direction: str, env) -> list[int]:
        from tokensteer_kinematics.steering import encode_chunk, steering_chunk

        chunk, _ = steering_chunk(direction, None, self.cfg.magnitude, env.physics.arm_state().q,
                                  float(env.physics.gripper_cmd), self.steer_spec)
        return encode_chunk(chunk, self.steer_spec).tolist()

    def steering(self, steer: str | None, step: int) -> bool:
        return steer is not None and step / CONTROL_HZ < self.cfg.steer_s

    def request(self, env, frame, step: int, steer: str | None, chunk_index: int, sampling):
        """The decode at `step` of an episode: steered toward the block in direction `steer` while
        `step` is within the first `steer_s` seconds (the paper's protocol), free otherwise."""
        steering = self.steering(steer, step)
        ids = self.steering_ids(steer, env) if steering else []
        return self.engine.request(self.observation(env, frame, step), ids, b=self.cfg.b if steering else 0,
                                   w=self.cfg.w if steering else 0, chunk_index=chunk_index, rule=self.rule, sampling=sampling)

    def infer(self, env, frame, step: int, steer: str | None, chunk_index: int, sampling):
        """`request`, decoded alone."""
        return self.engine.run(self.request(env, frame, step, steer, chunk_index, sampling))

    def start(self, task: str, seed: int, instruction: str | None = None, steer: str | None = None,
              prelude: Callable[[Any], Any] | None = None, slot: int = 0) -> "Episode":
        """An episode on the env of `slot`, reset to `seed`, ready for its first decode."""
        return Episode(self, self.env(task, slot), task, seed, instruction, steer, prelude)

    def episode(self, task: str, seed: int, instruction: str | None = None, steer: str | None = None,
                prelude: Callable[[Any], Any] | None = None) -> dict[str, Any]:
        """One closed-loop episode; `prelude(env) -> frame`, if given, moves the robot after the reset
        (e.g. a scripted displacement) and the policy takes over from the frame it returns."""
        ep = self.start(task, seed, instruction, steer, prelude)
        while (req := ep.request()) is not None:
            ep.advance(self.engine.run(req))
        return ep.result()


class Episode:
    """One closed-loop episode as steps a caller drives: `request()` the next decode (None once the
    episode is over), `advance(inference)` runs its chunk; `result()` is the episode's row. One at a
    time (`Runner.episode`) or many in lockstep against one batched decode (`lockstep.py`): the same
    row either way."""

    def __init__(self, runner: Runner, env, task: str, seed: int, instruction: str | None, steer: str | None,
                 prelude: Callable[[Any], Any] | None) -> None:
        from tokensteer_policy.decoder import GREEDY, Sampling

        cfg = runner.cfg
        self.runner, self.env, self.task, self.seed, self.steer = runner, env, task, seed, steer
        self.frame = env.reset(seed, instruction)
        self.sampling = (Sampling(cfg.sampling, cfg.temperature, cfg.top_p, seed=seed, first=cfg.sample_first,
                                  chunks=cfg.sample_chunks) if cfg.sampling == "sample" else GREEDY)
        self.targets = _targets(env)
        self.rest_z = {n: float(env.physics.data.body(n).xpos[2]) for n in self.targets}
        self.start_xy = {n: env.physics.data.body(n).xpos[:2].copy() for n in self.targets}
        if prelude is not None:
            self.frame = prelude(env)
        self.reached = self.success = False
        self.tally = Tally()
        self.t0 = time.perf_counter()
        self.step = 0
        self.max_steps = cfg.max_steps or env.task.max_steps
        self._steered = False

    @property
    def done(self) -> bool:
        return self.success or self.step >= self.max_steps

    def request(self):
        """The next decode (a `DecodeRequest`), or None when the episode is over."""
        if self.done:
            return None
        self._steered = self.runner.steering(self.steer, self.step)
        return self.runner.request(self.env, self.frame, self.step, self.steer, self.tally.chunks, self.sampling)

    def advance(self, inference) -> None:
        """Run the decoded chunk's first `execute` actions (clipped), or hold one step if it is invalid.
        Cameras render only for the frame the next decode reads (after the chunk's last action)."""
        env, cfg = self.env, self.runner.cfg
        r, dec = inference.result, inference.chunk
        self.tally.decoded(r, self._steered)
        if not dec.valid:
            self.tally.invalid[dec.reason] += 1
            self.frame = env.step(None)
            self.step += 1
            return
        actions = dec.actions[: cfg.execute]
        for j, a in enumerate(actions):
            self.tally.clipped += int(np.any(np.abs(a) > 1.0))
            self.frame = env.step(np.clip(a, -1.0, 1.0), render=j == len(actions) - 1)
            self.step += 1
            self.reached = self.reached or _near(env, self.targets)
            if env.success():
                self.success = True
                break

    def result(self) -> dict[str, Any]:
        """The episode's row (what `summarise` reads)."""
        env, tally, steer = self.env, self.tally, self.steer
        wall = time.perf_counter() - self.t0
        info = env.info()
        picked = info.get("picked")
        mode = failure_mode(env, self.success, self.reached, self.targets, self.rest_z, tally)
        return {"task": self.task, "seed": self.seed, "instruction": env.instruction, "steer": steer, "success": self.success,
                "mode": mode, "progress": env.progress(), "steps": self.step, "picked": picked, "picked_direction": _direction_of(env, picked),
                "target": info.get("target"), "pick_path_efficiency": info.get("pick_path_efficiency"), "chunks": tally.chunks,
                "invalid": dict(tally.invalid), "clipped_actions": tally.clipped, "decode_ms": tally.decode_ms,
                "tokens": tally.tokens, "steered_tokens": tally.steered_tokens, "steered_chunks": tally.steered_chunks,
                "overshoot": _overshoot(env, steer, self.start_xy), "wall_s": wall}


@dataclass
class Tally:
    """What an episode's loop counts."""

    chunks: int = 0
    steered_chunks: int = 0
    """Decodes made while steering (the first `steer_s` seconds of a steered episode)."""
    steered_tokens: int = 0
    """Tokens forced into the decodes."""
    decode_ms: list[float] = field(default_factory=list)
    tokens: list[int] = field(default_factory=list)
    """Action tokens of each decode."""
    invalid: Counter = field(default_factory=Counter)
    """Invalid chunks by reason (the arm held a step for each)."""
    clipped: int = 0
    """Executed actions that were clipped to [-1, 1]."""

    def decoded(self, result, steered: bool) -> None:
        """Count one decode."""
        self.chunks += 1
        self.steered_chunks += steered
        self.decode_ms.append(result.total_ms)
        self.tokens.append(len(result.action_fast_ids))
        self.steered_tokens += int(result.forced.sum())


def failure_mode(env, success: bool, reached: bool, targets: list[str], rest_z: dict[str, float], tally: Tally) -> str:
    """How an episode ended: `success`; for a staged task `incomplete`; for a block task
    `never_reached`, `failed_grasp` (reached or lifted, never picked), `dropped` (picked, let go) or
    `timeout` (still holding it); `invalid_chunk` over any failure when most decodes were invalid."""
    if success:
        return "success"
    picked = env.info().get("picked")
    if not targets:
        mode = "incomplete"  # a staged task (drawer, sponge_swap): its progress says how far it got
    elif picked is None:
        lifted = any(env.physics.data.body(n).xpos[2] > rest_z[n] + 0.02 for n in targets)
        mode = "failed_grasp" if (reached or lifted) else "never_reached"
    else:
        mode = "timeout" if env.physics.grasped(env.task.geoms[picked]) else "dropped"
    return "invalid_chunk" if sum(tally.invalid.values()) > tally.chunks // 2 else mode


def _targets(env) -> list[str]:
    """The blocks a block task may pick (its named target, if any); none for other tasks."""
    target = env.info().get("target")
    return [target] if target else list(getattr(env.task, "blocks", ()))


def _near(env, targets: list[str]) -> bool:
    tool = env.physics.tool_pos
    return any(np.linalg.norm(env.physics.data.body(n).xpos[:2] - tool[:2]) < 0.03 and tool[2] < 0.08 for n in targets)


def _overshoot(env, steer: str | None, start_xy: dict[str, np.ndarray]) -> float | None:
    """How far (m) the tool went past the steered block along the steering direction, before a block
    was lifted (the whole episode if none was); None unsteered."""
    block = getattr(env.task, "block_in", {}).get(steer)
    if block is None or block not in start_xy:
        return None
    from tokensteer_proto.messages import DIRECTION_VECTORS

    u = np.asarray(DIRECTION_VECTORS[steer][:2])
    pick = getattr(env.task, "pick_step", None)
    path = np.asarray(env.task.ee_path[: None if pick is None else pick + 1])[:, :2]
    return float(max(0.0, np.max((path - start_xy[block]) @ u)))


def _direction_of(env, block: str | None) -> str | None:
    where = getattr(env.task, "direction_of", None)
    return where.get(block) if (where and block) else None


_RUNNER: Runner | None = None


def _job(args: tuple[EvalConfig, str, int, str | None, str | None]) -> dict:
    global _RUNNER
    cfg, task, seed, instruction, steer = args
    if _RUNNER is None:
        _RUNNER = Runner(cfg)
    return _RUNNER.episode(task, seed, instruction, steer)


def jobs(cfg: EvalConfig) -> list[tuple]:
    from tokensteer_sim.tasks import make_task

    out = []
    for task in cfg.tasks:
        if task == "language_blocks":
            n = cfg.language_seeds or max(1, cfg.seeds // 4)
            out += [(cfg, task, s, ins, None) for ins in make_task(task).instructions for s in range(n)]
        else:
            out += [(cfg, task, s, None, None) for s in range(cfg.seeds)]
    if cfg.steer_seeds:
        # steered seeds are offset so they do not reuse the autonomous ones
        from tokensteer_sim.tasks.blocks import DIRECTIONS

        out += [(cfg, "block_bowl", cfg.steer_seed_base + s, None, d) for d in DIRECTIONS for s in range(cfg.steer_seeds)]
    return out


def summarise(rows: list[dict]) -> dict:
    """Per task / instruction / steered direction: success, failure modes, picks, latency."""
    groups: dict[str, list[dict]] = {}
    for r in rows:
        key = f"{r['task']} | {r['instruction']}" + (f" | steer {r['steer']}" if r["steer"] else "")
        groups.setdefault(key, []).append(r)
    out = {}
    for key, rs in groups.items():
        success, success_95 = _rate(r["success"] for r in rs)
        g = {"episodes": len(rs), "success": success, "success_95": success_95,
             "progress": float(np.mean([r.get("progress", float(r["success"])) for r in rs])),
             "modes": dict(Counter(r["mode"] for r in rs)),
             "invalid_chunks": sum(sum(r["invalid"].values()) for r in rs), "chunks": sum(r["chunks"] for r in rs),
             "clipped_actions": sum(r["clipped_actions"] for r in rs)}
        if rs[0]["task"] == "block_bowl":
            g["picked_direction"] = dict(Counter(str(r["picked_direction"]) for r in rs))
        if rs[0]["steer"]:
            d = rs[0]["steer"]
            g["SIR"], g["SIR_95"] = _rate(r["picked_direction"] == d for r in rs)
            g["steered_success"] = sum(r["success"] and r["picked_direction"] == d for r in rs) / len(rs)
            g["steered_token_fraction"] = sum(r["steered_tokens"] for r in rs) / max(1, sum(sum(r["tokens"]) for r in rs))
            g["forced_per_steered_chunk"] = sum(r["steered_tokens"] for r in rs) / max(1, sum(r.get("steered_chunks", 0) for r in rs))
            shoot = [r["overshoot"] for r in rs if r.get("overshoot") is not None]
            if shoot:
                g["overshoot_m"] = float(np.mean(shoot))
        efficiencies = [r["pick_path_efficiency"] for r in rs if r["success"] and r.get("pick_path_efficiency")]
        if efficiencies:
            g["MPE"] = float(np.mean(efficiencies))  # the paper's Table 1: mean over successful trials
        if rs[0]["task"] == "language_blocks":
            g["picked_target"] = sum(r["picked"] == r["target"] for r in rs) / len(rs)
        out[key] = g
    ms = np.concatenate([r["decode_ms"] for r in rows]) if rows else np.zeros(1)
    steps = sum(r["steps"] for r in rows)
    wall = sum(r["wall_s"] for r in rows)
    out["latency"] = {"decode_ms_median": float(np.median(ms)), "decode_ms_p90": float(np.percentile(ms, 90)),
                      "decodes": int(ms.size), "real_time_factor": (steps / CONTROL_HZ) / max(wall, 1e-9),
                      "tokens_mean": float(np.mean(np.concatenate([r["tokens"] for r in rows]))) if rows else 0.0}
    return out


def _rate(flags) -> tuple[float, list[float]]:
    """The fraction of true flags and its 95 % Wilson interval [low, high] (`tokensteer compare`
    pairs two evaluations)."""
    est = rate(list(flags))
    return est.value, [round(est.low, 3), round(est.high, 3)]


def evaluate(cfg: EvalConfig, report=print) -> dict:
    todo = jobs(cfg)
    rows = []
    t0 = time.perf_counter()
    if cfg.batch > 1:
        from .lockstep import evaluate_lockstep

        done: list[dict] = []

        def on_row(_i: int, row: dict) -> None:
            done.append(row)
            _progress(report, done, len(todo), t0)

        rows = evaluate_lockstep(cfg, todo, on_row)
    elif cfg.workers > 1:
        with ProcessPoolExecutor(cfg.workers) as pool:
            for r in pool.map(_job, todo):
                rows.append(r)
                _progress(report, rows, len(todo), t0)
    else:
        for j in todo:
            rows.append(_job(j))
            _progress(report, rows, len(todo), t0)
    wall = time.perf_counter() - t0
    results = summarise(rows)
    if cfg.batch > 1:  # lockstep episodes overlap: their own wall times add up to batch x the run's
        steps = sum(r["steps"] for r in rows)
        results["latency"]["real_time_factor"] = (steps / CONTROL_HZ) / max(wall * cfg.workers, 1e-9)
    summary = {"config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
               "results": results, "wall_s": round(wall, 1),
               "episodes_per_core_hour": round(len(rows) / max(wall * cfg.workers, 1e-9) * 3600, 1)}
    if cfg.out:
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        (Path(cfg.out) / "eval.json").write_text(json.dumps(summary, indent=2))
        with (Path(cfg.out) / "episodes.jsonl").open("w") as f:
            for r in rows:
                f.write(json.dumps({k: v for k, v in r.items() if k != "decode_ms"}) + "\n")
    return summary


def _progress(report, rows, total, t0) -> None:
    r = rows[-1]
    elapsed = time.perf_counter() - t0
    report(f"[eval] {len(rows)}/{total} {r['task']} seed {r['seed']} steer={r['steer']} -> {r['mode']} "
           f"picked {r['picked_direction'] or r['picked']} ({r['steps']} steps, {elapsed:.0f} s, "
           f"{len(rows) / max(elapsed, 1e-9) * 3600:.0f} episodes/h)")
