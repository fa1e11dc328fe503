"""Contract test over every registered task (dm_control style)."""

from __future__ import annotations

import numpy as np
import pytest

from tokensteer_sim.env import SimEnv, run_expert
from tokensteer_sim.errors import TaskError
from tokensteer_sim.tasks import make_task, task_names

TASKS = task_names()


def test_registry_has_the_papers_tasks() -> None:
    assert set(TASKS) >= {"block_bowl", "scattered_blocks", "language_blocks", "drawer", "sponge_swap"}
    with pytest.raises(TaskError, match="registered tasks"):
        make_task("no_such_task")


@pytest.fixture(scope="module", params=TASKS)
def env(request):
    with SimEnv(request.param, width=48, height=48) as e:
        yield e


def _object_state(env: SimEnv) -> np.ndarray:
    return np.concatenate([env.physics.data.qpos, env.physics.data.mocap_pos.ravel()])


def test_deterministic_per_seed(env: SimEnv) -> None:
    env.reset(3)
    a, instr_a = _object_state(env), env.instruction
    env.reset(4)
    b = _object_state(env)
    env.reset(3)
    assert np.array_equal(a, _object_state(env)) and env.instruction == instr_a
    assert not np.array_equal(a, b)


def test_observations_finite_and_success_false_at_reset(env: SimEnv) -> None:
    frame = env.reset(0)
    assert frame.exterior.shape == frame.wrist.shape == (48, 48, 3) and frame.exterior.dtype == np.uint8
    assert frame.exterior.std() > 1.0  # not a blank image
    for arr in (frame.state.q, frame.state.qd, frame.state.ee_pos, frame.state.ee_quat):
        assert np.all(np.isfinite(arr))
    assert 0.0 <= frame.state.gripper <= 1.0
    assert not env.success() and env.progress() == 0.0


def test_success_after_scripted_expert(env: SimEnv) -> None:
    ok, steps = run_expert(env, seed=1)
    assert ok and env.progress() == 1.0 and steps <= env.task.max_steps


def test_bad_instruction_is_a_typed_error(env: SimEnv) -> None:
    with pytest.raises(TaskError):
        env.reset(0, instruction="do a backflip")


def test_block_bowl_expert_picks_the_requested_block() -> None:
    with SimEnv("block_bowl", render=False) as env:
        for direction in ("left", "back"):
            ok, _ = run_expert(env, seed=2, direction=direction)
            info = env.info()
            assert ok and info["picked_direction"] == info["placed_direction"] == direction
            assert info["placed"] == info["picked"] == env.task.block_in[direction]
        path = np.array(env.task.ee_path)
        assert path.shape[1] == 3 and len(path) > 10
        env.reset(3)
        assert (env.info()["placed"], env.info()["placed_direction"]) == (None, None)  # nothing in the bowl yet


def test_pick_path_efficiency_is_measured_from_the_start_to_the_lift() -> None:
    """The paper's MPE per trial: straight line over travelled tool path, start -> block lifted."""
    with SimEnv("block_bowl", render=False) as env:
        env.reset(4)
        assert env.info()["pick_path_efficiency"] == 0.0  # nothing picked yet
        ok, _ = run_expert(env, seed=4, direction="right")
        info = env.info()
        path = np.array(env.task.ee_path[: env.task.pick_step + 1])
        travelled = np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))
        assert ok and info["pick_path_efficiency"] == pytest.approx(np.linalg.norm(path[-1] - path[0]) / travelled)
        # level transit then descent: an L-shaped approach, between a straight line and a detour
        assert 0.45 < info["pick_path_efficiency"] < 0.9
        assert info["pick_path_efficiency"] > info["path_efficiency"]  # the whole episode also carries to the bowl


def test_the_bowl_is_directly_under_the_gripper_and_each_block_where_its_direction_points() -> None:
    """The paper's injection-window layout: steering 'left' points straight at the left block, at
    its ring distance (20 cm; 15 cm back, the arm's reach near its base)."""
    from tokensteer_sim.tasks.blocks import BOWL_CENTRE, DIRECTIONS, RING, nominal_block_xy

    with SimEnv("block_bowl", render=False) as env:
        env.reset(0)
        tool = env.physics.tool_pos[:2]
        assert np.linalg.norm(tool - BOWL_CENTRE) < 0.005
        for direction, block in env.task.block_in.items():
            d = env.physics.data.body(block).xpos[:2] - tool
            assert abs(np.linalg.norm(d) - RING[direction]) < 0.04, direction
            assert np.dot(d / np.linalg.norm(d), DIRECTIONS[direction]) > 0.98, direction
            # the plots' nominal place, within the bowl's and the block's jitter
            assert np.linalg.norm(env.physics.data.body(block).xpos[:2] - nominal_block_xy(direction)) < 0.045


def test_language_hint_steers_only_while_the_tool_heads_to_a_wrong_block() -> None:
    """The simulated operator of the language experiment: nothing while the policy hovers or heads
    for the named block; the named block (level, at the tool's height) while it heads elsewhere."""
    with SimEnv("language_blocks", render=False) as env:
        env.reset(5, "pick up the green cube and place it in the bowl")
        task = env.task
        assert task.user_goal(env.physics) == (None, "not heading to a wrong block")  # hovering at the start
        for block, wanted in (("blue_bar", True), ("green_cube", False)):
            env.reset(5, "pick up the green cube and place it in the bowl")
            expert = task.block_expert(env.physics, block)
            hints = []
            for _ in range(12):  # the expert flies toward `block`: 0.8 s
                env.step(expert.act(env.physics))
                hints.append(task.user_goal(env.physics))
            goal, reason = hints[-1]
            if wanted:
                target = env.physics.data.body("green_cube").xpos
                assert goal is not None and reason == "heading to blue_bar"
                np.testing.assert_allclose(goal, [target[0], target[1], env.physics.tool_pos[2]], atol=1e-9)
            else:
                assert goal is None


def test_user_study_hints_start_at_the_object_to_move() -> None:
    with SimEnv("drawer", render=False) as env:
        env.reset(1)
        goal, reason = env.task.user_goal(env.physics)
        banana = env.physics.data.body("banana").xpos
        assert reason == "go to the banana" and np.allclose(goal[:2], banana[:2])
    with SimEnv("sponge_swap", render=False) as env:
        env.reset(2)
        goal, reason = env.task.user_goal(env.physics)
        blue = env.physics.data.body("sponge_blue").xpos
        assert reason == "go to the sponge_blue" and np.allclose(goal[:2], blue[:2])
        assert set(env.task.layout()) == {f"plate{i}_{a}" for i in range(3) for a in "xy"}
