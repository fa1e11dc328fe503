"""The training pipeline (tokensteer.training): chunk building, job scheduling, summaries (fast); collect -> train -> eval (slow)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tokensteer.training.data import Demos


def _demos(lengths):
    n = sum(lengths)
    ep = np.concatenate([np.full(k, i) for i, k in enumerate(lengths)])
    act = np.arange(n * 8, dtype=np.float32).reshape(n, 8)
    z = np.zeros((n, 4, 4, 3), np.uint8)
    return Demos(z, z, np.zeros((n, 8), np.float32), act, ep, ["x"] * n, [])


def test_chunks_stay_in_their_episode_and_pad_with_a_hold():
    d = _demos([3, 5])
    c = d.chunks(4)
    assert c.shape == (8, 4, 8)
    np.testing.assert_array_equal(c[0, :3], d.action[0:3])
    # past the end of episode 0: zero joint velocity, last gripper command
    np.testing.assert_array_equal(c[0, 3, :7], 0.0)
    assert c[0, 3, 7] == d.action[2, 7]
    np.testing.assert_array_equal(c[3], d.action[3:7])
    assert c[7, 1:, 7].tolist() == [d.action[7, 7]] * 3


def test_scheduler_never_over_asks():
    from tokensteer.training.collect import CollectConfig, _Scheduler

    cfg = CollectConfig(root="unused", episodes={"block_bowl": 2, "scattered_blocks": 1})
    s = _Scheduler(cfg)
    done = {"block_bowl": 0, "scattered_blocks": 0}
    jobs = [s.next_job(done) for _ in range(4)]
    assert sorted(j[0] for j in jobs[:3]) == ["block_bowl", "block_bowl", "scattered_blocks"]
    assert jobs[3] is None
    assert len({j[1] for j in jobs[:3]}) == 3


def test_steered_jobs_start_at_the_steer_seed_base():
    from tokensteer.training.evaluate import EvalConfig, jobs

    for base in (10_000, 50_000):
        todo = jobs(EvalConfig(checkpoint=Path("unused"), seeds=0, steer_seeds=2, steer_seed_base=base, tasks=()))
        assert [(j[2], j[4]) for j in todo] == [(base + s, d) for d in ("forward", "back", "left", "right") for s in (0, 1)]


def test_summary_counts_sir_and_modes():
    from tokensteer.training.evaluate import summarise

    row = dict(task="block_bowl", instruction="i", steer="left", success=True, mode="success", steps=10,
               picked="b", picked_direction="left", target=None, chunks=2, invalid={}, clipped_actions=0,
               decode_ms=[40.0, 50.0], tokens=[20, 20], steered_tokens=4, wall_s=1.0)
    rows = [row, {**row, "success": False, "mode": "dropped", "picked_direction": "back"}]
    s = summarise(rows)
    g = s["block_bowl | i | steer left"]
    assert g["SIR"] == 0.5 and g["modes"] == {"success": 1, "dropped": 1}
    assert g["steered_token_fraction"] == pytest.approx(8 / 80)
    assert s["latency"]["decode_ms_median"] == 45.0
    # 1 of 2 with the Wilson interval, closed form at p = 0.5, n = 2: 0.5 ± z sqrt(p(1-p)/n + z²/4n²) / (1 + z²/n)
    z = 1.959964
    half = z * np.sqrt(0.25 / 2 + z**2 / 16) / (1 + z**2 / 2)
    assert g["SIR_95"] == pytest.approx([0.5 - half, 0.5 + half], abs=1e-3)
    assert g["success_95"] == g["SIR_95"]


def test_train_config_refuses_a_device_it_cannot_train_on():
    import torch

    from tokensteer.training.train import TrainConfig

    for device, why in (("tpu", "device 'tpu'"), ("gpu0", "Invalid device string"), ("meta", "cpu or cuda")):
        with pytest.raises(ValueError, match=why):
            TrainConfig(data=Path("unused"), out=Path("unused"), device=device)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU here"):
            TrainConfig(data=Path("unused"), out=Path("unused"), device="cuda")
    assert TrainConfig(data=Path("unused"), out=Path("unused")).device == "cpu"


def _episodes(path: Path, outcomes: dict[tuple[int, str], bool]) -> Path:
    """An evaluation directory with one episode per (seed, steer); an outcome is the SIR (steered) or success."""
    import json

    path.mkdir()
    with (path / "episodes.jsonl").open("w") as f:
        for (seed, steer), ok in outcomes.items():
            picked = (steer if ok else "back") if steer else None
            f.write(json.dumps(dict(task="block_bowl", instruction="i", seed=seed, steer=steer or None,
                                    success=ok, picked_direction=picked)) + "\n")
    return path


def test_compare_pairs_episodes_and_tests_the_discordant_ones(tmp_path):
    from tokensteer.training.compare import compare, table

    seeds = range(10)
    a = _episodes(tmp_path / "a", {**{(s, "left"): s < 3 for s in seeds}, **{(s, ""): True for s in seeds}})
    b = _episodes(tmp_path / "b", {**{(s, "left"): s < 9 for s in seeds}, **{(s, ""): True for s in seeds}})
    rows = {r.group: r for r in compare(a, b)}
    left = rows["block_bowl steer left"]
    assert (left.a.value, left.b.value, left.only_a, left.only_b) == (0.3, 0.9, 0, 6)
    assert left.test.p == pytest.approx(2 * 0.5**6)  # exact McNemar: all six discordant pairs one way
    assert rows["block_bowl"].test.p == 1.0 and rows["block_bowl"].a.value == 1.0
    assert rows["all steered"].a.n == 10
    assert "| block_bowl steer left | 0.30 [" in table(list(rows.values()), "A", "B")


def test_compare_refuses_evaluations_of_different_episodes(tmp_path):
    from tokensteer.training.compare import MismatchedEvaluations, compare

    a = _episodes(tmp_path / "a", {(0, "left"): True, (1, "left"): True})
    b = _episodes(tmp_path / "b", {(0, "left"): True, (2, "left"): True})
    with pytest.raises(MismatchedEvaluations, match="different episodes"):
        compare(a, b)
    with pytest.raises(FileNotFoundError, match="not an evaluation directory"):
        compare(a, tmp_path / "missing")


@pytest.mark.e2e
def test_collect_train_eval_end_to_end(tmp_path):
    """The pipeline at its smallest: 3 demonstrations at 32 px, 4 training steps of a one-layer
    model, a closed-loop evaluation of 5 three-step episodes from the policy directory it wrote."""
    from tokensteer.training.collect import CollectConfig, collect
    from tokensteer.training.evaluate import EvalConfig, evaluate
    from tokensteer.training.train import TrainConfig, train
    from tokensteer_policy.policy_dir import PolicyDir

    data = tmp_path / "demos"
    summary = collect(CollectConfig(root=data, episodes={"block_bowl": 2, "scattered_blocks": 1}, image_size=32))
    assert sum(summary["episodes"].values()) == 3
    out = tmp_path / "run"
    res = train(TrainConfig(data=data, out=out, steps=4, eval_every=2, val_batches=1, batch_size=4, fast_vocab=200,
                            val_fraction=0.34, depth=1, width=64, mlp_dim=64, num_heads=2))
    best = PolicyDir(out / "best")
    assert res["step"] == 4 and best.is_complete() and best.built_here and (out / "loss.png").is_file()
    # one checkpoint writer: LeRobot's processor files too, their normaliser holding the same statistics
    assert sorted(best.checkpoint.glob("policy_*processor*.json")) and best.read_stats()["action"]["q99"][-1] == 1.0
    ev = evaluate(EvalConfig(checkpoint=best.root, seeds=1, steer_seeds=1, tasks=("block_bowl",), max_steps=3, image_size=32))
    assert ev["results"]["latency"]["decodes"] >= 5


@pytest.mark.parametrize("descent", [0.0, 1.0])
def test_approach_push_moves_the_tool_toward_the_experts_block(descent: float):
    """Real physics: the push is a tool velocity at the drawn speed toward the block the expert
    will pick: level, or descending as fast as it goes across until PUSH_FLOOR_Z."""
    from tokensteer.training.collect import PUSH_FLOOR_Z, CollectConfig, _approach_push, _chosen_block
    from tokensteer_sim.env import SimEnv

    cfg = CollectConfig(root="unused", push_prob=1.0, push_speed=(0.3, 0.3), push_s=(0.6, 0.6), push_descent=(descent, descent))
    with SimEnv("block_bowl", render=False) as env:
        env.reset(5)
        block = _chosen_block(env)
        assert block in env.task.blocks
        push = _approach_push(env, block, np.random.default_rng(0), cfg)
        assert push.steps == 9 and push.descent == descent
        start = env.physics.tool_pos
        to_block = env.physics.data.body(block).xpos[:2] - start[:2]
        for _ in range(push.steps):
            env.step(np.r_[push(), 0.0])
        moved = env.physics.tool_pos - start
        cos = moved[:2] @ to_block / (np.linalg.norm(moved[:2]) * np.linalg.norm(to_block))
        assert cos > 0.95
        across = np.linalg.norm(moved[:2])
        if descent == 0.0:
            assert abs(moved[2]) < 0.02 and 0.5 * 0.3 * 0.6 < across < 1.1 * 0.3 * 0.6
        else:
            assert 0.7 < -moved[2] / across < 1.3
            for _ in range(60):  # far longer than the descent to the floor takes
                env.step(np.r_[push(), 0.0])
            assert PUSH_FLOOR_Z - 0.03 < env.physics.tool_pos[2] < PUSH_FLOOR_Z + 0.03
    # no push: outside the bowl tasks, or when the draw says so
    assert _approach_push(env, block, np.random.default_rng(0), CollectConfig(root="unused")) is None
    for bad in ({"push_speed": (0.5, 0.1)}, {"push_descent": (1.0, 0.5)}):
        with pytest.raises(ValueError):
            CollectConfig(root="unused", **bad)


def test_a_swing_push_turns_the_base_toward_a_side_block_only():
    """Real physics: with swing_prob 1 a push toward a block beside the tool is the base joint alone
    (the tool swings on an arc toward that side); a block ahead or behind still gets a straight push."""
    from tokensteer.training.collect import ApproachPush, CollectConfig, SwingPush, _approach_push
    from tokensteer_sim.env import SimEnv

    cfg = CollectConfig(root="unused", push_prob=1.0, swing_prob=1.0, swing_speed=(0.3, 0.3), push_s=(1.0, 1.0))
    with SimEnv("block_bowl", render=False) as env:
        env.reset(5)
        for direction, block in env.task.block_in.items():
            push = _approach_push(env, block, np.random.default_rng(0), cfg, np.random.default_rng(1))
            if direction in ("forward", "back"):
                assert isinstance(push, ApproachPush)
                continue
            assert isinstance(push, SwingPush) and push.sign == (1.0 if direction == "left" else -1.0)
            env.reset(5)
            start = env.physics.tool_pos
            for _ in range(push.steps):
                env.step(np.r_[push(), 0.0])
            moved = env.physics.tool_pos - start
            assert moved[1] * push.sign > 0.08 and abs(moved[2]) < 0.02 and moved[0] < 0  # an arc: sideways, and back
        assert _approach_push(env, block, np.random.default_rng(0), cfg) is not None  # no swing stream: straight


@pytest.mark.parametrize("carried", [False, True])
def test_a_recovery_episode_starts_after_an_empty_grasp_and_is_labelled_with_the_re_grasp(carried: bool):
    """Real physics: the unrecorded lead-in aims beside the block, closes on nothing (and carries
    the empty gripper to the bowl when drawn); the recording starts there and the expert's labels
    open the gripper and pick the block after all."""
    from tokensteer.training.collect import CollectConfig, _chosen_block, missed_grasp, record_episode

    cfg = CollectConfig(root="unused", miss_prob=1.0, miss_carry_prob=float(carried), miss_offset=(0.035, 0.035))
    for seed in range(20):  # the first seed whose miss misses (a bar between the fingers can be caught anyway)
        ep = record_episode("block_bowl", 9_600_000 + seed, cfg)
        if ep is not None:
            break
    assert ep is not None
    miss = ep.info["miss"]
    assert miss["carried"] is carried and miss["distance"] == 0.035 and not miss["grasped"]
    closed = ep.state[0][-1] > 0.9  # the gripper as the recording starts: shut on nothing, or opened over the bowl
    assert closed is not carried
    assert ep.action[0][-1] == 0.0 and ep.info["picked"] is not None and ep.info["push"] is None
    # no miss: outside the block tasks, or when the draw says so
    from tokensteer_sim.env import SimEnv

    with SimEnv("drawer", render=False) as env:
        env.reset(0)
        assert missed_grasp(env, _chosen_block(env), np.random.default_rng(0), cfg) is None
    for bad in ({"miss_prob": 1.5}, {"miss_offset": (0.05, 0.01)}):
        with pytest.raises(ValueError):
            CollectConfig(root="unused", **bad)


def test_a_steered_lead_in_is_the_policy_driving_toward_the_experts_block_with_the_experts_labels():
    """The embedded policy drives the first second(s), steered toward the block the expert will
    pick (the paper's protocol); every step is labelled by the expert, and the expert drives after."""
    from tokensteer.training.collect import CollectConfig, _env, record_episode
    from tokensteer_policy.policy_dir import PolicyDir

    cfg = CollectConfig(root="unused", noise=(0.0,), steer_policy=PolicyDir.embedded().root, steer_prob=1.0, steer_free_s=(0.5, 0.5))
    ep = record_episode("block_bowl", 1000, cfg)
    assert ep is not None and ep.info["push"] is None
    lead = ep.info["lead"]
    assert lead["steer"] == ep.info["picked_direction"] and lead["steps"] == round(1.5 * 15) and lead["chunks"] == 6
    n = lead["steps"]
    assert not np.allclose(ep.executed[:n], ep.action[:n], atol=1e-3)  # the policy ran, not the expert
    np.testing.assert_allclose(ep.executed[n:], ep.action[n:])  # then the expert (no noise drawn here)
    env = _env("block_bowl", cfg.image_size)
    path = np.asarray(env.task.ee_path)
    env.reset(1000)  # the same placement: where the block stood
    to_block = env.physics.data.body(env.task.block_in[lead["steer"]]).xpos[:2] - path[0, :2]
    moved = path[15, :2] - path[0, :2]  # the steered second
    assert moved @ to_block / (np.linalg.norm(moved) * np.linalg.norm(to_block)) > 0.7 and np.linalg.norm(moved) > 0.05


def test_a_lead_in_ends_at_an_invalid_chunk_and_needs_a_policy():
    from types import SimpleNamespace

    from tokensteer.training.collect import CollectConfig, SteeredLeadIn

    invalid = SimpleNamespace(chunk=SimpleNamespace(valid=False))
    runner = SimpleNamespace(infer=lambda *a: invalid, cfg=SimpleNamespace(execute=4))
    lead = SteeredLeadIn(runner, "left", steps=30)
    assert lead(None, None, 3) is None and lead.steps == 3 and lead(None, None, 4) is None
    with pytest.raises(ValueError, match="steer_policy"):
        CollectConfig(root="unused", steer_prob=0.5)
    with pytest.raises(FileNotFoundError, match="checkpoint"):
        CollectConfig(root="unused", steer_policy=Path("/nonexistent"), steer_prob=0.5)


def test_a_collection_with_lead_ins_resumes_only_with_the_same_policy_weights(tmp_path):
    from tokensteer.training.collect import CollectConfig, _resume
    from tokensteer_policy.policy_dir import PolicyDir

    policy = PolicyDir(tmp_path / "policy")
    policy.checkpoint.mkdir(parents=True)
    policy.weights.write_bytes(b"weights one")
    cfg = CollectConfig(root=tmp_path / "demos", steer_policy=policy.root, steer_prob=0.5)
    _resume(cfg, report=lambda _: None)
    _resume(cfg, report=lambda _: None)  # the same weights: resumes
    policy.weights.write_bytes(b"weights two")  # retrained in place
    with pytest.raises(ValueError, match="steer_policy_weights_sha256"):
        _resume(cfg, report=lambda _: None)


def test_expert_demonstrations_approach_level_first():
    """The expert's first third of a second toward any block is a level transit (what a steering chunk looks like)."""
    from tokensteer.training.diagnose import expert_first_chunk
    from tokensteer_sim.env import SimEnv
    from tokensteer_sim.tasks.blocks import DIRECTIONS

    with SimEnv("block_bowl", render=False) as env:
        for direction in DIRECTIONS:
            start = env.reset(3) and env.physics.tool_pos
            chunk = expert_first_chunk(env, 3, direction, 5)
            env.reset(3)
            for a in chunk:
                env.step(a)
            moved = env.physics.tool_pos - start
            to_block = env.physics.data.body(env.task.block_in[direction]).xpos[:2] - start[:2]
            assert moved[:2] @ to_block / (np.linalg.norm(moved[:2]) * np.linalg.norm(to_block)) > 0.95
            assert abs(moved[2]) < 0.25 * np.linalg.norm(moved[:2]), (direction, moved)


def test_coupling_counts_a_chunk_toward_the_block_and_not_a_descent():
    from tokensteer.training.diagnose import chunk_displacement, moves_toward, summarise
    from tokensteer_kinematics.model import default_model
    from tokensteer_proto import robot

    to_left = np.array([0.0, 0.15])
    assert moves_toward(np.array([0.01, 0.10, -0.05]), to_left)
    assert not moves_toward(np.array([0.0, 0.05, -0.2]), to_left)      # mostly down
    assert not moves_toward(np.array([0.08, 0.05, 0.0]), to_left)      # 58 degrees off
    # joint 1 (base yaw) positive turns the tool to the robot's left (+y) at home
    qd = np.zeros((10, 8))
    qd[:, 0] = 0.3
    d = chunk_displacement(robot.HOME_Q, qd)
    assert d[1] > 0.05 and moves_toward(d, to_left)
    assert np.allclose(chunk_displacement(robot.HOME_Q, np.zeros((10, 8))), 0.0)
    assert default_model() is default_model()
    rows = [{"kind": "coupling", "direction": "left", "demo": {"toward": True}, "steer": {"toward": False}},
            {"kind": "commitment", "direction": "left", "distance": 0.08, "picked_direction": "left"},
            {"kind": "commitment", "direction": "left", "distance": 0.08, "picked_direction": "back"}]
    assert summarise(rows) == {"left": {"commitment_8cm": 0.5, "coupling_demo": 1.0, "coupling_steer": 0.0}}


def test_collect_stops_cleanly_on_request_with_a_loadable_dataset(tmp_path):
    """A stop (the CLI's SIGTERM / SIGINT) ends collection with the dataset finalised, not corrupt."""
    import threading

    from tokensteer.training.collect import EPISODES_FILE, CollectConfig, collect
    from tokensteer.training.data import load_demos

    stop = threading.Event()
    root = tmp_path / "demos"
    kept: list[str] = []

    def stop_after_two_episodes():  # a person pressing Ctrl-C mid-run
        side = root / "shard-0000" / EPISODES_FILE
        while not stop.is_set():
            if side.is_file() and len(side.read_text().splitlines()) >= 2:
                stop.set()
            stop.wait(0.05)

    watcher = threading.Thread(target=stop_after_two_episodes, daemon=True)
    watcher.start()
    summary = collect(CollectConfig(root=root, episodes={"scattered_blocks": 50}, image_size=16), report=kept.append, stop=stop)
    stop.set()
    n = summary["episodes"]["scattered_blocks"]
    assert "[collect] stopped on request" in kept and 2 <= n < 50
    demos = load_demos(root)
    assert len(set(demos.episode.tolist())) == n and len(demos.episodes) == n


def test_an_interrupted_collection_resumes_with_the_same_episodes(tmp_path):
    """A kill mid-shard costs that shard only: the same command again keeps the finished shards and
    records the rest, ending with the seeds an uninterrupted run keeps."""
    import json

    from tokensteer.training.collect import EPISODES_FILE, CollectConfig, collect
    from tokensteer.training.data import load_demos

    def config(root, n):
        return CollectConfig(root=root, episodes={"scattered_blocks": n}, image_size=16, shard_episodes=2)

    def seeds(root):
        return [json.loads(line)["seed"] for d in sorted(root.glob("shard-*")) for line in (d / EPISODES_FILE).read_text().splitlines()]

    collect(config(tmp_path / "once", 4))
    cut = tmp_path / "cut"
    collect(config(cut, 2))
    (cut / "shard-0001" / "data").mkdir(parents=True)  # what a kill leaves: a shard LeRobot never finalised
    logs: list[str] = []
    collect(config(cut, 4), report=logs.append)
    assert any("removing shard-0001" in line for line in logs)
    assert seeds(cut) == seeds(tmp_path / "once") and len(set(seeds(cut))) == 4
    assert len(load_demos(cut).episodes) == 4
    with pytest.raises(ValueError, match="image_size"):
        collect(CollectConfig(root=cut, episodes={"scattered_blocks": 5}, image_size=24))


def test_load_demos_keeps_only_the_chosen_tasks(tmp_path):
    from tokensteer.training.collect import CollectConfig, collect
    from tokensteer.training.data import load_demos

    collect(CollectConfig(root=tmp_path / "d", episodes={"block_bowl": 1, "scattered_blocks": 2}, image_size=16))
    everything = load_demos(tmp_path / "d")
    scattered = load_demos(tmp_path / "d", tasks=("scattered_blocks",))
    assert {e["task"] for e in scattered.episodes} == {"scattered_blocks"} and len(scattered.episodes) == 2
    keep = np.isin(everything.episode, [e["episode_index"] for e in everything.episodes if e["task"] == "scattered_blocks"])
    np.testing.assert_array_equal(scattered.action, everything.action[keep])
    np.testing.assert_array_equal(scattered.wrist, everything.wrist[keep])
    assert scattered.instruction == [i for i, k in zip(everything.instruction, keep) if k]
    per_dataset = load_demos(f"{tmp_path / 'd'}:scattered_blocks")
    np.testing.assert_array_equal(per_dataset.action, scattered.action)
    assert len(load_demos(f"{tmp_path / 'd'},{tmp_path / 'd'}:block_bowl").episodes) == 4


def test_sources_name_a_dataset_and_optionally_some_of_its_tasks():
    from tokensteer.training.data import parse_sources

    assert parse_sources("runs/a, runs/b:drawer+sponge_swap") == [(Path("runs/a"), None), (Path("runs/b"), ("drawer", "sponge_swap"))]


def test_soup_averages_only_weights_and_refuses_policies_that_differ_otherwise(tmp_path):
    import torch
    from safetensors.torch import load_file, save_file
    from tokensteer.training.soup import SoupError, average
    from tokensteer_policy.policy_dir import PolicyDir

    def policy(name: str, value: float, stats: str = "{}") -> Path:
        d = PolicyDir(tmp_path / name)
        for part in d.shared_parts():
            part.parent.mkdir(parents=True, exist_ok=True)
            if part.suffix:
                part.write_text(stats if part == d.stats_file else "{}")
            else:
                part.mkdir()
                (part / "tokenizer.json").write_text("{}")
        save_file({"w": torch.full((2, 3), value), "steps": torch.tensor([7])}, d.weights)
        return d.root

    a, b = policy("a", 1.0), policy("b", 2.0)
    out = average([a, b], tmp_path / "soup")
    mixed = load_file(PolicyDir(out).weights)
    assert torch.equal(mixed["w"], torch.full((2, 3), 1.5)) and torch.equal(mixed["steps"], torch.tensor([7]))
    assert (PolicyDir(out).fast_tokenizer / "tokenizer.json").is_file()
    other = policy("c", 3.0, stats='{"mean": 1}')
    with pytest.raises(SoupError, match=PolicyDir(a).stats_file.name):
        average([a, other], tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    with pytest.raises(SoupError, match="exists"):
        average([a, b], out)


def test_soup_grows_a_shallower_ingredient_with_identity_layers_and_refuses_other_differences(tmp_path):
    import json

    import torch
    from safetensors.torch import load_file, save_file
    from tokensteer.training.soup import SoupError, average
    from tokensteer_policy.policy_dir import PolicyDir

    def policy(name: str, depth: int, width: int = 8) -> Path:
        d = PolicyDir(tmp_path / name)
        for part in d.shared_parts():
            part.parent.mkdir(parents=True, exist_ok=True)
            if part.suffix:
                part.write_text(json.dumps({"depth": depth, "vision_depth": 1, "width": width}) if part == d.arch_file else "{}")
            else:
                part.mkdir()
                (part / "tokenizer.json").write_text("{}")
        tensors = {}
        for i in range(depth):
            tensors[f"lm.layers.{i}.self_attn.q_proj.weight"] = torch.full((2, 2), float(i + depth))
            tensors[f"lm.layers.{i}.self_attn.o_proj.weight"] = torch.full((2, 2), float(i + depth))
        save_file(tensors, d.weights)
        return d.root

    deep, shallow = policy("deep", 3), policy("shallow", 2)
    with pytest.raises(SoupError, match="needs grow"):
        average([deep, shallow], tmp_path / "refused")
    mixed = load_file(PolicyDir(average([deep, shallow], tmp_path / "soup", grow=True)).weights)
    assert torch.equal(mixed["lm.layers.0.self_attn.q_proj.weight"], torch.full((2, 2), 2.5))  # (3 + 2) / 2
    # the shallow one's new layer 2: its last layer's q (3.0), its output projection zeroed
    assert torch.equal(mixed["lm.layers.2.self_attn.q_proj.weight"], torch.full((2, 2), (5.0 + 3.0) / 2))
    assert torch.equal(mixed["lm.layers.2.self_attn.o_proj.weight"], torch.full((2, 2), 5.0 / 2))
    with pytest.raises(SoupError, match="arch"):
        average([deep, policy("wide", 2, width=16)], tmp_path / "wider", grow=True)
