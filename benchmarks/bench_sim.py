"""Sim benchmark: physics-only steps/s, control steps/s with both cameras rendered, real-time factor.

    uv run python benchmarks/bench_sim.py [--task block_bowl] [--steps 300]

A control step is 33 physics substeps (1/15 s of sim time). "control+render" renders the exterior
and wrist cameras once per control step, as the recorder does; real-time factor = sim time / wall time.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from tokensteer_proto.robot import CONTROL_HZ
from tokensteer_sim import GL_BACKEND
from tokensteer_sim.env import SimEnv
from tokensteer_sim.scene import CONTROL_SUBSTEPS

CONTROL_DT = 1.0 / CONTROL_HZ


def _expert_actions(env: SimEnv, seed: int, steps: int) -> list[np.ndarray]:
    """A realistic action stream: the task's expert, replayed open loop."""
    env.reset(seed)
    expert = env.expert()
    actions = []
    for _ in range(steps):
        a = expert.act(env.physics)
        env.physics.step(a)
        actions.append(a)
    return actions


def bench(task: str, steps: int, sizes: list[int]) -> dict:
    out: dict = {"task": task, "gl": GL_BACKEND, "steps": steps}
    env = SimEnv(task, render=False)
    actions = _expert_actions(env, 0, steps)
    env.reset(0)
    t0 = time.perf_counter()
    for a in actions:
        env.physics.step(a)
    wall = time.perf_counter() - t0
    out["physics_steps_per_s"] = steps * CONTROL_SUBSTEPS / wall
    out["control_steps_per_s_no_render"] = steps / wall
    out["rtf_no_render"] = steps * CONTROL_DT / wall
    env.close()
    for side in sizes:
        with SimEnv(task, width=side, height=side, render=True) as env:
            env.reset(0)
            env.frame()  # warm up the GL context
            t0 = time.perf_counter()
            for a in actions:
                env.step(a)  # physics + both cameras
            wall = time.perf_counter() - t0
            out[f"control_steps_per_s_{side}"] = steps / wall
            out[f"rtf_{side}"] = steps * CONTROL_DT / wall
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--task", default="block_bowl")
    parser.add_argument("--steps", type=int, default=300, help="control steps per measurement")
    parser.add_argument("--sizes", type=int, nargs="*", default=[96, 224], help="square camera resolutions")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    r = bench(args.task, args.steps, args.sizes)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"task {r['task']}, GL backend {r['gl']}, {r['steps']} control steps (33 substeps of 2.02 ms each)")
    print(f"physics only        : {r['physics_steps_per_s']:9.0f} physics steps/s  "
          f"{r['control_steps_per_s_no_render']:7.1f} control steps/s  real-time factor {r['rtf_no_render']:6.1f}")
    for side in args.sizes:
        print(f"control + 2 cams {side:3d}: {r[f'control_steps_per_s_{side}']:7.1f} control steps/s  real-time factor {r[f'rtf_{side}']:6.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
