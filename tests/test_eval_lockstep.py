"""`tokensteer eval --batch K`: episodes in lockstep against the batched decoder give, row for row,
the results of the same episodes run one at a time (embedded policy, greedy, real MuJoCo)."""

from __future__ import annotations

import numpy as np
import pytest

from tokensteer.training.evaluate import EvalConfig, Runner, evaluate
from tokensteer.training.lockstep import run_lockstep
from tokensteer_policy.policy_dir import PolicyDir

TIMING = {"decode_ms", "wall_s"}
"""What differs by construction: a batched row's decode time is its share of the batch's passes."""


def _config(**kw) -> EvalConfig:
    return EvalConfig(checkpoint=PolicyDir.embedded().root, execute=4, max_steps=40, w=2, b=0, magnitude=1.0, steer_s=1.0, **kw)


JOBS = [("block_bowl", 0, None, None), ("block_bowl", 10_000, None, "left"), ("block_bowl", 10_001, None, "forward"),
        ("language_blocks", 0, "pick up the green cube and place it in the bowl", None), ("block_bowl", 10_002, None, "back")]


@pytest.fixture(scope="module")
def one_at_a_time():
    """The runner, its jobs, and each job's row and end-effector path run alone (batch 1)."""
    cfg = _config()
    jobs = [(cfg, *j) for j in JOBS]
    runner = Runner(cfg)
    alone = []
    for _, task, seed, instruction, steer in jobs:
        alone.append((runner.episode(task, seed, instruction, steer), np.asarray(runner.env(task).task.ee_path).copy()))
    assert any(r["steered_tokens"] for r, _ in alone) and any(not r["steer"] for r, _ in alone)
    return runner, jobs, alone


# 3 slots for 5 episodes (slots are refilled), each decode joining the running batch as soon as it is
# asked; 4 slots with `--batch 4`'s default (rounds: the four decodes start together)
@pytest.mark.parametrize("k, min_join", [(3, 1), (4, None)])
def test_lockstep_rows_equal_one_at_a_time(one_at_a_time, k, min_join):
    runner, jobs, alone = one_at_a_time
    seen: list[int] = []
    paths: dict[int, np.ndarray] = {}

    def on_row(i: int, row: dict) -> None:
        seen.append(i)
        env = next(e for key, e in runner.envs.items() if row["task"] in (key, key[0]) and e.seed == row["seed"])
        paths[i] = np.asarray(env.task.ee_path).copy()  # the slot's env, right after its episode ended

    together = run_lockstep(runner, jobs, k=k, on_row=on_row, min_join=min_join)
    assert sorted(seen) == list(range(len(jobs)))
    for i, ((a, path), b) in enumerate(zip(alone, together, strict=True)):
        assert {k: v for k, v in a.items() if k not in TIMING} == {k: v for k, v in b.items() if k not in TIMING}
        np.testing.assert_array_equal(path, paths[i])


def test_lockstep_refuses_no_slots(one_at_a_time):
    runner, jobs, _ = one_at_a_time
    with pytest.raises(ValueError, match="k must be"):
        run_lockstep(runner, jobs, k=0)
    with pytest.raises(ValueError, match="batch and workers"):
        _config(batch=0)


def test_eval_with_batch_reports_every_episode_and_the_rate(tmp_path):
    lines: list[str] = []
    cfg = _config(seeds=2, steer_seeds=1, tasks=("block_bowl",), batch=3, out=tmp_path)
    summary = evaluate(cfg, report=lines.append)
    assert len(lines) == 2 + 4 and all("episodes/h" in line for line in lines)
    assert summary["results"]["block_bowl | pick up the block and place it in the bowl"]["episodes"] == 2
    assert summary["episodes_per_core_hour"] > 0
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 6
