"""Scripted demonstrations -> a LeRobotDataset (LeRobot's own writer, images stored as PNG frames).

Perturbations that teach recovery (DART-style): the executed action is the expert's action plus
temporally correlated noise on the joint velocities, while the *label* written to the dataset is
the expert's clean action at the perturbed state; the arm starts from a jittered home pose; the
light intensities are jittered per episode. Only successful episodes are kept.

The *approach push* is the perturbation that makes a policy steerable: for a random fraction of a
second at the start, the executed motion is a Cartesian velocity toward the expert's chosen block,
level or descending (`push_descent`) — what a user's 1 s steering produces, overshoot and the
policy's descent included — while the labels stay the expert's. States displaced toward a block are then always labelled with that block, so a policy
trained on them continues toward whichever block it was pushed at instead of its own mode.
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tokensteer_proto import robot

FPS = int(robot.CONTROL_HZ)
IMAGE_KEYS = ("observation.images.exterior", "observation.images.wrist")
STATE_KEY = "observation.state"
ACTION_KEY = "action"
EXECUTED_KEY = "action_executed"
EPISODES_FILE = "tokensteer_episodes.jsonl"
"""Per-episode facts (task, seed, picked block, noise) next to the LeRobot files."""
TRAIN_SEED_BASE = 1_000_000
"""Demonstration seeds start here, far from the evaluation seeds (0, 1, 2, ...)."""


@dataclass(frozen=True)
class CollectConfig:
    """What to record."""

    root: Path
    """Collection directory: new, or one this config collected into before (then it resumes)."""
    episodes: dict[str, int] = field(default_factory=lambda: {"block_bowl": 250, "language_blocks": 200, "scattered_blocks": 50})
    """Successful episodes per task."""
    image_size: int = 64
    """Square camera resolution (both cameras)."""
    noise: tuple[float, ...] = (0.0, 0.03, 0.06, 0.1)
    """Per-episode joint-velocity noise scale (rad/s), drawn uniformly from these."""
    noise_corr: float = 0.8
    """AR(1) correlation of the injected noise from one step to the next."""
    pose_jitter: float = 0.08
    """Uniform +- jitter of the start joint positions around home (rad)."""
    light_jitter: float = 0.25
    """Uniform +- relative jitter of every light's diffuse intensity."""
    push_prob: float = 0.0
    """Fraction of block-task episodes that start with an approach push (see the module doc)."""
    push_speed: tuple[float, float] = (0.15, 0.45)
    """Uniform range of the push's tool speed (m/s)."""
    push_s: tuple[float, float] = (0.2, 1.1)
    """Uniform range of the push's duration (s)."""
    push_descent: tuple[float, float] = (0.0, 0.0)
    """Uniform range of the push's descent speed as a fraction of its horizontal speed. A steered
    second descends as the policy completes the chunk (17.5 cm forward, 23 cm down, run 7), so
    pushed states that descend too teach what to do from there; 0 keeps pushes level."""
    swing_prob: float = 0.0
    """Share of the pushes toward a block beside the start (left or right) that are a *swing*: the
    base joint alone turning toward it (`swing_speed`), as a w = 2 sideways steering chunk mostly is —
    an arc that also swings the tool back — instead of a straight tool velocity."""
    swing_speed: tuple[float, float] = (0.2, 0.45)
    """Uniform range of the swing's base-joint action (fraction of its velocity limit, 2.175 rad/s)."""
    miss_prob: float = 0.0
    """Fraction of block-task episodes that are a *recovery*: an unrecorded lead-in where the
    expert aims `miss_offset` beside its block, closes on nothing and lifts (and, for a
    `miss_carry_prob` share, carries the empty gripper to the bowl and opens it); the recording
    starts there, so the labels show the re-grasp. Such an episode has no approach push."""
    miss_offset: tuple[float, float] = (0.025, 0.045)
    """Uniform range of the miss's distance from the block's centre (m), along the block's x axis
    (+-0.5 rad, either side)."""
    miss_carry_prob: float = 0.5
    steer_policy: Path | None = None
    """A trained policy directory (what `train` writes as best/) for *steered lead-ins* (DAgger):
    in a `steer_prob` share of the bowl-task episodes that policy drives first, steered toward the
    expert's block at the paper's protocol (w = 2, b = 0, 1 m/s for 1 s, execute 4, greedy) and then
    free for `steer_free_s` more, while the labels stay the expert's; the expert drives the rest.
    The states a real steered second leaves (its arc, its completion of the forced tokens) are then
    in the data, labelled with the steered block."""
    steer_prob: float = 0.0
    steer_free_s: tuple[float, float] = (0.0, 2.0)
    """Uniform range of how long the policy drives on after its steered second (s)."""
    max_steps: int | None = None
    """Step limit of an episode (default: the task's own)."""
    workers: int = 1
    time_budget_s: float | None = None
    """Stop cleanly (dataset finalised) after this many seconds, whatever has been kept."""
    seed_base: int = TRAIN_SEED_BASE
    shard_episodes: int = 200
    """Episodes per shard (one LeRobot dataset each): what an interruption can cost at most."""
    repo_id: str = "tokensteer/embedded_demos"

    def __post_init__(self) -> None:
        from tokensteer_sim.tasks import task_names

        unknown = sorted(set(self.episodes) - set(task_names()))
        if unknown:
            raise ValueError(f"unknown tasks {unknown}; registered: {task_names()}")
        if not 8 <= self.image_size <= 256:
            raise ValueError("image_size must be within 8..256")
        if any(n < 0 for n in self.noise) or not 0 <= self.noise_corr < 1:
            raise ValueError("noise scales must be >= 0 and noise_corr in [0, 1)")
        if self.shard_episodes < 1:
            raise ValueError("shard_episodes must be >= 1")
        if not all(0 <= x <= 1 for x in (self.push_prob, self.swing_prob, self.miss_prob, self.miss_carry_prob, self.steer_prob)):
            raise ValueError("push_prob, swing_prob, miss_prob, miss_carry_prob and steer_prob must be within [0, 1]")
        if self.steer_prob > 0 and self.steer_policy is None:
            raise ValueError("steer_prob > 0 needs steer_policy (a trained policy directory)")
        if self.steer_policy is not None:
            from tokensteer_policy.policy_dir import PolicyDir

            if not PolicyDir(self.steer_policy).checkpoint.is_dir():
                raise FileNotFoundError(f"steer_policy {self.steer_policy} has no {PolicyDir(self.steer_policy).checkpoint.name}/ "
                                        "(want a policy directory, as `train` writes best/)")
        if not 0 <= self.miss_offset[0] <= self.miss_offset[1]:
            raise ValueError("miss_offset must be (low, high) with 0 <= low <= high")
        for lo, hi in (self.push_speed, self.push_s, self.push_descent, self.swing_speed, self.steer_free_s):
            if not 0 <= lo <= hi:
                raise ValueError("push ranges must be (low, high) with 0 <= low <= high")


@dataclass
class Episode:
    task: str
    seed: int
    instruction: str
    exterior: np.ndarray
    wrist: np.ndarray
    state: np.ndarray
    action: np.ndarray
    executed: np.ndarray
    info: dict


_ENVS: dict = {}


def _env(task: str, size: int):
    from tokensteer_sim.env import SimEnv

    key = (task, size)
    if key not in _ENVS:
        _ENVS[key] = SimEnv(task, size, size, render=True)
        _ENVS[key].base_light = _ENVS[key].model.light_diffuse.copy()
    return _ENVS[key]


def state_vector(frame) -> np.ndarray:
    """Joint positions + gripper closure: the policy's 8-D proprioception."""
    return robot.state_vector(frame.state.q, frame.state.gripper).astype(np.float32)


def record_episode(task: str, seed: int, cfg: CollectConfig) -> Episode | None:
    """One perturbed expert episode; None when the expert failed under the perturbation."""
    import mujoco

    env = _env(task, cfg.image_size)
    rng = np.random.default_rng([seed, 7])
    env.model.light_diffuse[:] = env.base_light * rng.uniform(1 - cfg.light_jitter, 1 + cfg.light_jitter, (len(env.base_light), 1))
    env.reset(seed)
    q0 = robot.HOME_Q + rng.uniform(-cfg.pose_jitter, cfg.pose_jitter, 7)
    env.physics.set_arm(q0)
    mujoco.mj_forward(env.model, env.physics.data)
    sigma = float(rng.choice(cfg.noise))
    block = _chosen_block(env)
    # Its own rng stream, so datasets recorded before this option are reproduced seed for seed.
    miss = missed_grasp(env, block, np.random.default_rng([seed, 13]), cfg)
    if miss is not None and miss["grasped"]:
        return None  # the "miss" caught the block: not a recovery demonstration
    env.task.ee_path = [env.physics.tool_pos]  # the recorded path starts here, after any lead-in
    expert = env.expert(block=block) if block else env.expert()  # after a miss, its first waypoint is the re-approach
    lead = None if miss else steered_lead_in(env, block, np.random.default_rng([seed, 19]), cfg)
    push = None if (miss or lead) else _approach_push(env, block, np.random.default_rng([seed, 11]), cfg,
                                                      np.random.default_rng([seed, 17]))
    frame = env.frame()
    ext, wri, st, act, exe = [], [], [], [], []
    noise = np.zeros(7)
    k = np.sqrt(1 - cfg.noise_corr**2)
    ok = False
    for step in range(cfg.max_steps or env.task.max_steps):
        a = np.asarray(expert.act(env.physics), dtype=np.float64)
        noise = cfg.noise_corr * noise + k * sigma * rng.standard_normal(7)
        # the lead-in policy's own action, gripper included and no noise added; else the expert's (or the push's) + noise
        executed = lead(env, frame, step) if lead is not None else None
        if executed is None:
            executed = a.copy()
            executed[:7] = np.clip((push() if push and step < push.steps else a[:7]) + noise, -0.99, 0.99)
        ext.append(frame.exterior)
        wri.append(frame.wrist)
        st.append(state_vector(frame))
        act.append(a.astype(np.float32))
        exe.append(executed.astype(np.float32))
        frame = env.step(executed)
        if env.success():
            ok = True
            break
        if expert.done:
            break
    if not ok:
        return None
    info = {k: v for k, v in env.info().items()}
    info.update(noise=sigma, steps=len(act), push=push.describe() if push else None, miss=miss,
                lead=lead.describe() if lead else None)
    return Episode(task, seed, env.instruction, np.stack(ext), np.stack(wri), np.stack(st), np.stack(act), np.stack(exe), info)


def _chosen_block(env) -> str | None:
    """The block the expert will pick, known before it starts (so the push can aim at it).

    block_bowl's random block is the task's own draw from the env's rng, taken here instead of in
    `expert()`, so datasets recorded before the push existed are reproduced seed for seed.
    """
    task = env.task
    if not getattr(task, "has_bowl", False):
        return None
    return task.random_block(env.rng) if hasattr(task, "random_block") else getattr(task, "target", None)


def missed_grasp(env, block: str | None, rng: np.random.Generator, cfg: CollectConfig) -> dict | None:
    """With probability `cfg.miss_prob`, run (unrecorded, no cameras) a grasp aimed beside `block`
    that closes on nothing; returns what was done, with `grasped` set when it caught the block anyway."""
    if block is None or not hasattr(env.task, "block_expert") or rng.random() >= cfg.miss_prob:
        return None
    # Along the block's own x axis (the fingers close across its y), +-0.5 rad: an offset across
    # it would still catch the block between the open fingers.
    x_axis = env.physics.data.body(block).xmat.reshape(3, 3)[:2, 0]
    angle = float(np.arctan2(x_axis[1], x_axis[0]) + rng.choice([0.0, np.pi]) + rng.uniform(-0.5, 0.5))
    distance = float(rng.uniform(*cfg.miss_offset))
    carry = bool(rng.random() < cfg.miss_carry_prob)
    lead_in = env.task.block_expert(env.physics, block, aim_offset=(distance * np.cos(angle), distance * np.sin(angle)))
    if not carry:
        lead_in.waypoints = lead_in.waypoints[:5]  # above, down, close, lift: the empty lift
    steps = 0
    while not lead_in.done and steps < env.task.max_steps:
        env.step(lead_in.act(env.physics), render=False)
        steps += 1
    return {"distance": round(distance, 3), "angle": round(angle, 3), "carried": carry, "steps": steps,
            "grasped": bool(env.physics.grasped(env.task.geoms[block]) or env.success())}


_RUNNERS: dict = {}


def steered_lead_in(env, block: str | None, rng: np.random.Generator, cfg: CollectConfig) -> "SteeredLeadIn | None":
    """With probability `cfg.steer_prob`, a lead-in by `cfg.steer_policy` steered toward `block`."""
    direction = getattr(env.task, "direction_of", {}).get(block) if block else None
    if direction is None or cfg.steer_policy is None or rng.random() >= cfg.steer_prob:
        return None
    from .evaluate import EvalConfig, Runner

    key = str(cfg.steer_policy)
    if key not in _RUNNERS:  # one policy per worker process, loaded on its first lead-in
        _RUNNERS[key] = Runner(EvalConfig(checkpoint=Path(cfg.steer_policy), steer_seeds=0))
    runner = _RUNNERS[key]
    steps = int(round((runner.cfg.steer_s + rng.uniform(*cfg.steer_free_s)) * FPS))
    return SteeredLeadIn(runner, direction, steps)


@dataclass
class SteeredLeadIn:
    """The trained policy driving, closed loop, for `steps` steps: steered toward `direction` for
    its runner's first `steer_s` seconds, free after. An invalid chunk ends the lead-in (the expert
    takes over at once): what is recorded is only ever a chunk the policy would run."""

    runner: object
    """A `tokensteer.training.evaluate.Runner`."""
    direction: str
    steps: int
    chunks: int = 0
    queue: list = field(default_factory=list)

    def __call__(self, env, frame, step: int) -> np.ndarray | None:
        """The action to run at `step`; None once the lead-in has ended."""
        from tokensteer_policy.decoder import GREEDY

        if step >= self.steps:
            return None
        if not self.queue:
            inference = self.runner.infer(env, frame, step, self.direction, self.chunks, GREEDY)
            self.chunks += 1
            if not inference.chunk.valid:
                self.steps = step
                return None
            self.queue = list(inference.chunk.actions[: self.runner.cfg.execute])
        return np.clip(np.asarray(self.queue.pop(0), dtype=np.float64), -1.0, 1.0)  # as the DROID runtime clips

    def describe(self) -> dict:
        return {"steer": self.direction, "steps": self.steps, "chunks": self.chunks}


PUSH_FLOOR_Z = 0.10
"""A descending push levels off at this tool height (m), clear of the blocks and the bowl rim."""


@dataclass
class ApproachPush:
    """A tool velocity toward a block for `steps` steps, orientation held: `direction` horizontally
    (x-y, unit) at `speed`, descending at `descent` x `speed` until PUSH_FLOOR_Z."""

    env: object
    direction: np.ndarray
    speed: float
    steps: int
    rotation: np.ndarray
    controller: object
    """A `tokensteer_sim.experts.CartesianController`."""
    descent: float = 0.0

    @classmethod
    def toward(cls, env, block: str, speed: float, steps: int, descent: float = 0.0) -> "ApproachPush":
        """A push from the tool's current position toward `block`'s x-y."""
        from tokensteer_sim.experts import CartesianController

        to_block = env.physics.data.body(block).xpos[:2] - env.physics.tool_pos[:2]
        direction = to_block / max(np.linalg.norm(to_block), 1e-9)
        return cls(env, direction, speed, steps, env.physics.tool_mat.copy(), CartesianController(), descent)

    def __call__(self) -> np.ndarray:
        physics = self.env.physics
        down = self.descent if physics.tool_pos[2] > PUSH_FLOOR_Z else 0.0
        velocity = np.array([*self.direction, -down])
        goal = physics.tool_pos + 10.0 * velocity / np.linalg.norm(velocity)  # far away: the speed cap sets v
        return self.controller.joint_velocity(physics, goal, self.rotation, self.speed * np.linalg.norm(velocity))

    def describe(self) -> dict:
        return {"direction": [round(float(x), 3) for x in self.direction], "speed": round(self.speed, 3), "steps": self.steps,
                "descent": round(self.descent, 3)}


@dataclass
class SwingPush:
    """The base joint alone at a constant action toward a block beside the tool (`sign` +1: left)."""

    sign: float
    speed: float
    steps: int

    def __call__(self) -> np.ndarray:
        return np.array([self.sign * self.speed, 0, 0, 0, 0, 0, 0], dtype=float)

    def describe(self) -> dict:
        return {"swing": self.sign, "speed": round(self.speed, 3), "steps": self.steps}


def _approach_push(env, block: str | None, rng: np.random.Generator, cfg: CollectConfig,
                   swing_rng: np.random.Generator | None = None) -> ApproachPush | SwingPush | None:
    if block is None or rng.random() >= cfg.push_prob:
        return None
    speed = float(rng.uniform(*cfg.push_speed))
    steps = int(round(rng.uniform(*cfg.push_s) * FPS))
    # Drawn last, so level-push datasets recorded before this option are reproduced seed for seed.
    descent = float(rng.uniform(*cfg.push_descent)) if max(cfg.push_descent) > 0 else 0.0
    to_block = env.physics.data.body(block).xpos[:2] - env.physics.tool_pos[:2]
    if swing_rng is not None and abs(to_block[1]) > abs(to_block[0]) and swing_rng.random() < cfg.swing_prob:
        return SwingPush(float(np.sign(to_block[1])), float(swing_rng.uniform(*cfg.swing_speed)), steps)
    return ApproachPush.toward(env, block, speed, steps, descent)


def features(size: int) -> dict:
    """The demonstration dataset's schema. Not the sim recorder's (`tokensteer_sim.recorder.features`)
    by design: demos hold the expert's label beside the executed action, recordings the steering."""
    img = {"dtype": "image", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
    vec = {"dtype": "float32", "shape": (8,), "names": [f"joint_{i}" for i in range(1, 8)] + ["gripper"]}
    return {IMAGE_KEYS[0]: img, IMAGE_KEYS[1]: dict(img), STATE_KEY: dict(vec), ACTION_KEY: dict(vec), EXECUTED_KEY: dict(vec)}


def _work(args: tuple[str, int, CollectConfig]) -> Episode | None:
    return record_episode(*args)


class _Scheduler:
    """Hands out (task, seed) jobs for tasks that still need episodes, a bounded number in flight."""

    def __init__(self, cfg: CollectConfig) -> None:
        self.cfg = cfg
        self.next_seed = {t: cfg.seed_base + 100_000 * j for j, t in enumerate(cfg.episodes)}
        self.in_flight = {t: 0 for t in cfg.episodes}

    def next_job(self, done: dict[str, int]) -> tuple[str, int] | None:
        need = {t: n - done[t] - self.in_flight[t] for t, n in self.cfg.episodes.items()}
        task = max(need, key=lambda t: need[t])
        if need[task] <= 0:
            return None
        seed = self.next_seed[task]
        self.next_seed[task] += 1
        self.in_flight[task] += 1
        return task, seed


SHARD_DONE_FILE = "tokensteer_shard.json"
"""Written into a shard once LeRobot has finalised it: a shard without it was cut off mid-write."""
CONFIG_FILE = "tokensteer_collect_config.json"
_RESUMABLE = ("episodes", "workers", "time_budget_s", "root", "shard_episodes")
"""Config fields a resumed collection may change; every other one shapes the data and must match."""


def dataset_roots(root: str | Path) -> list[Path]:
    """The LeRobot dataset directories under `root`: itself (one dataset) or a collection's finished shards."""
    root = Path(root)
    if (root / "meta" / "info.json").is_file():
        return [root]
    shards = [d for d in sorted(root.glob("shard-*")) if (d / SHARD_DONE_FILE).is_file()]
    if not shards:
        raise FileNotFoundError(f"{root} is neither a LeRobot dataset nor a collection with finished shards")
    return shards


def _shaping_config(cfg: CollectConfig) -> dict:
    shaping = {k: v for k, v in json.loads(json.dumps(asdict(cfg), default=str)).items() if k not in _RESUMABLE}
    if cfg.steer_policy is not None:  # the lead-in policy's weights shape the data, not only its path
        from tokensteer_policy.policy_dir import PolicyDir

        shaping["steer_policy_weights_sha256"] = PolicyDir(cfg.steer_policy).weights_sha256()
    return shaping


def _resume(cfg: CollectConfig, report) -> tuple[dict[str, int], dict[str, int], int]:
    """Prepare `cfg.root` (new, or an earlier run of the same config): the episodes kept per task,
    the next seed per task and the next shard number. A shard cut off mid-write is removed."""
    root = Path(cfg.root)
    done, next_seed = {t: 0 for t in cfg.episodes}, {}
    if (root / "meta").exists():
        raise FileExistsError(f"{root} is a single finished dataset; collect into a new directory")
    saved = root / CONFIG_FILE
    if saved.is_file():
        before, now = json.loads(saved.read_text()), _shaping_config(cfg)
        changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
        if changed:
            raise ValueError(f"{root} was collected with other settings ({', '.join(changed)}); use a new directory")
    elif root.exists() and any(root.iterdir()):
        raise FileExistsError(f"{root} exists and is not a collection; use a new directory")
    root.mkdir(parents=True, exist_ok=True)
    saved.write_text(json.dumps(_shaping_config(cfg), indent=2))
    shards = sorted(root.glob("shard-*"))
    for shard in shards:
        if not (shard / SHARD_DONE_FILE).is_file():
            report(f"[collect] removing {shard.name}: cut off before it was finalised")
            shutil.rmtree(shard)
            continue
        for line in (shard / EPISODES_FILE).read_text().splitlines():
            e = json.loads(line)
            done[e["task"]] = done.get(e["task"], 0) + 1
            next_seed[e["task"]] = max(next_seed.get(e["task"], 0), int(e["seed"]) + 1)
    if any(done.values()):
        report(f"[collect] resuming {root}: kept so far {done}")
    number = 1 + max((int(d.name.split("-")[1]) for d in shards if d.exists()), default=-1)
    return done, next_seed, number


class _ShardWriter:
    """Episodes -> LeRobot datasets of `shard_episodes` episodes each, finalised (and marked) as they fill,
    so an interrupted collection loses at most the shard in hand."""

    def __init__(self, cfg: CollectConfig, number: int) -> None:
        self.cfg, self.number, self.ds, self.meta, self.count = cfg, number, None, None, 0

    def add(self, ep: Episode) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if self.ds is None:
            path = Path(self.cfg.root) / f"shard-{self.number:04d}"
            self.ds = LeRobotDataset.create(self.cfg.repo_id, FPS, features(self.cfg.image_size), root=path,
                                            robot_type="panda", use_videos=False, image_writer_threads=0)
            self.meta = (path / EPISODES_FILE).open("w")
        for i in range(len(ep.action)):
            self.ds.add_frame({IMAGE_KEYS[0]: ep.exterior[i], IMAGE_KEYS[1]: ep.wrist[i], STATE_KEY: ep.state[i],
                               ACTION_KEY: ep.action[i], EXECUTED_KEY: ep.executed[i], "task": ep.instruction})
        self.ds.save_episode()
        self.meta.write(json.dumps({"episode_index": self.count, "task": ep.task, "seed": ep.seed,
                                    "instruction": ep.instruction, **ep.info}) + "\n")
        self.meta.flush()
        self.count += 1
        if self.count >= self.cfg.shard_episodes:
            self.close()

    def close(self) -> None:
        if self.ds is None:
            return
        self.meta.close()
        self.ds.finalize()
        (Path(self.ds.root) / SHARD_DONE_FILE).write_text(json.dumps({"episodes": self.count}))
        self.ds, self.meta, self.count = None, None, 0
        self.number += 1


def collect(cfg: CollectConfig, report=print, stop: threading.Event | None = None) -> dict:
    """Record `cfg.episodes` successful episodes per task into `cfg.root`; returns a summary.

    The episodes go into shards (`shard-0000/`, ... each a LeRobot dataset of `cfg.shard_episodes`
    episodes). Running the same command again resumes: finished shards are kept, a shard cut off by
    a kill is removed, and the seeds go on from where the kept episodes stopped. Setting `stop` (the
    CLI sets it on SIGTERM / SIGINT) ends the run cleanly after the episode in hand, the shard in
    hand finalised."""
    t0 = time.perf_counter()
    done, resume_seed, number = _resume(cfg, report)
    tried = {t: 0 for t in cfg.episodes}
    frames = 0
    total = sum(cfg.episodes.values())
    sched = _Scheduler(cfg)
    sched.next_seed.update({t: s for t, s in resume_seed.items() if t in sched.next_seed})
    writer = _ShardWriter(cfg, number)
    pool = ProcessPoolExecutor(cfg.workers) if cfg.workers > 1 else None
    pending: list = []
    try:
        while sum(done.get(t, 0) for t in cfg.episodes) < total:
            if cfg.time_budget_s is not None and time.perf_counter() - t0 > cfg.time_budget_s:
                report(f"[collect] time budget of {cfg.time_budget_s:.0f} s reached")
                break
            if stop is not None and stop.is_set():
                report("[collect] stopped on request")
                break
            while len(pending) < max(1, 3 * cfg.workers):
                job = sched.next_job(done)
                if job is None:
                    break
                pending.append((job, pool.submit(_work, (*job, cfg)) if pool else None))
            if not pending:
                break
            (task, seed), fut = pending.pop(0)
            ep = fut.result() if pool else record_episode(task, seed, cfg)
            sched.in_flight[task] -= 1
            tried[task] += 1
            if tried[task] > 3 * cfg.episodes[task] + 20 and done[task] < tried[task] // 2:
                raise RuntimeError(f"the {task} expert fails too often under the perturbations ({done[task]}/{tried[task]})")
            if ep is None:
                continue
            writer.add(ep)
            frames += len(ep.action)
            done[ep.task] += 1
            n = sum(done.get(t, 0) for t in cfg.episodes)
            if n % 25 == 0 or n == total:
                report(f"[collect] {n}/{total} episodes, {frames} frames, {time.perf_counter() - t0:.0f} s, kept {done}, tried {tried}")
    finally:
        writer.close()
        if pool:
            pool.shutdown(cancel_futures=True)
    summary = {"episodes": done, "tried": tried, "frames": frames, "seconds": round(time.perf_counter() - t0, 1),
               "config": json.loads(json.dumps(asdict(cfg), default=str))}
    (Path(cfg.root) / "tokensteer_collect.json").write_text(json.dumps(summary, indent=2))
    return summary
