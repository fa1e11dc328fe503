"""The paper's experiments over the real services: lockstep equivalence, every experiment end to end, resume.

Real processes over a real Zenoh router, the shipped embedded policy, MuJoCo: the same path
`tokensteer experiment` takes. Episodes are kept short; the full-length equivalence check is `slow`.
"""

from __future__ import annotations

import doctest
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("tokensteer_policy")
from tokensteer.training.evaluate import EvalConfig, Runner  # noqa: E402
from tokensteer.experiments.base import Condition, Params, experiment_names, make_experiment  # noqa: E402
from tokensteer.experiments.run import run_experiments  # noqa: E402
from tokensteer.client import Deployment  # noqa: E402
from tokensteer.experiments.runner import DeploymentOptions, TrialRunner  # noqa: E402
from tokensteer.experiments.store import RecordStore, SettingMismatch  # noqa: E402
from tokensteer.experiments.trials import Trial, control, steer_script  # noqa: E402
from tokensteer.experiments.users import population  # noqa: E402
from tokensteer_policy.policy_dir import PolicyDir
from tokensteer_policy.settings import EMBEDDED_EXECUTE_STEPS  # noqa: E402
from tokensteer_proto.messages import SteeringControl  # noqa: E402
from tokensteer_proto.settings import startup_timeout_s  # noqa: E402
from tokensteer_proto.testing import wait_until  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CASES = [(10000, "left"), (10001, None), (10002, "forward")]
"""(seed, steered direction or autonomous): the embedded policy steers forward well and left not."""


def _trial(seed: int, direction: str | None, max_steps: int) -> Trial:
    return Trial(key=f"s{seed}-{direction}", task="block_bowl", seed=seed, max_steps=max_steps,
                 control=control(direction is not None, 0, 2),
                 user=steer_script(direction, 1.0, 1.0) if direction else {"user": "none"})


def _in_process(cases, max_steps: int) -> list[tuple[dict, np.ndarray]]:
    """`tokensteer eval`'s own episode loop: decoder, steering tokens and sim in one process."""
    runner = Runner(EvalConfig(checkpoint=PolicyDir.embedded().root, execute=EMBEDDED_EXECUTE_STEPS, max_steps=max_steps, w=2, b=0, magnitude=1.0, steer_s=1.0))
    out = []
    for seed, direction in cases:
        result = runner.episode("block_bowl", seed, None, direction)
        out.append((result, np.asarray(runner.env("block_bowl").task.ee_path)))
    return out


def _run(dep: Deployment, cases, max_steps: int) -> list[dict]:
    runner = TrialRunner(dep)
    try:
        return [runner.run(_trial(seed, d, max_steps)) for seed, d in cases]
    finally:
        runner.close()


def _services(cases, max_steps: int, real_time: bool) -> list[dict]:
    with DeploymentOptions(real_time=real_time).deployment(report=lambda line: None) as dep:
        return _run(dep, cases, max_steps)


@pytest.fixture(scope="module")
def fast():
    """One deployment as `tokensteer experiment` starts it (sim time, lockstep, as fast as possible)."""
    with DeploymentOptions().deployment(report=lambda line: None) as dep:
        yield dep


def _same_episode(service: dict, in_process: tuple[dict, np.ndarray], trajectory: bool = True) -> None:
    result, path = in_process
    assert (service["steps"], service["success"], service.get("picked")) == (result["steps"], result["success"], result["picked"])
    assert service["tokens_forced"] == result["steered_tokens"]
    if trajectory:  # greedy decoding and MuJoCo are deterministic: the same trajectory, step for step
        np.testing.assert_allclose(np.asarray(service["path"]), path, atol=6e-5)


@pytest.mark.e2e
@pytest.mark.timeout(1800)  # two deployments: minutes each to start on a loaded machine
def test_lockstep_services_give_the_in_process_episode_fast_and_at_15_hz(fast):
    """A seed gives the same episode through the services as fast as possible, at 15 Hz wall
    clock, and in-process (`tokensteer eval`): steered and autonomous, the same trajectory."""
    steps = 60  # 4 s of sim time: the steering second and the policy's own motion after it
    expected = _in_process(CASES, steps)
    for service, reference in zip(_run(fast, CASES, steps), expected):
        _same_episode(service, reference)
    service = _services(CASES[:1], steps, real_time=True)[0]
    _same_episode(service, expected[0])
    assert service["timing"]["wall_s"] >= steps / 15.0 * 0.95  # it did run on the wall clock's 15 Hz


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_lockstep_full_episodes_pick_the_same_block():
    cases = [(10000 + i, d) for i in range(3) for d in ("forward", "left", None)]
    expected = _in_process(cases, 300)
    for mode in (False, True):
        for service, reference in zip(_services(cases, 300, real_time=mode), expected):
            _same_episode(service, reference)


# ----- every experiment, and resuming -------------------------------------------------------
QUICK = Params(trials=1, max_steps=12)


@pytest.fixture(scope="module")
def all_run(tmp_path_factory, fast):
    """`tokensteer experiment all --trials 1 --max-steps 12 --connect ...`: joining a running deployment."""
    out = tmp_path_factory.mktemp("experiments") / "all"
    options = DeploymentOptions(connect=fast.router_endpoints, namespace=fast.keys.namespace)
    summary = run_experiments("all", QUICK, options, out, report=lambda line: None, progress=False)
    return out, summary


@pytest.mark.e2e
@pytest.mark.timeout(1800)
def test_every_experiment_runs_end_to_end_and_writes_its_report(all_run):
    out, summary = all_run
    assert list(summary["experiments"]) == experiment_names() == ["window", "start-index", "entropy", "language", "user-study",
                                                                  "user-sensitivity"]
    combined = (out / "report.md").read_text()
    for name in experiment_names():
        exp = make_experiment(name, QUICK)
        records = RecordStore(out / name).load()
        assert [r["key"] for r in records] == [t.key for t in exp.trials()]
        assert all(r["end"] in ("success", "timeout") and len(r["path"]) == r["steps"] + 1 for r in records)
        assert all(r["max_steps"] == 12 and r["key_s"] is not None and r["steered_steps"] is not None for r in records)
        report = (out / name / "report.md").read_text()
        assert "joined" in report and "paper" in report and "Where we differ" in report
        figures = [line.split("](")[1].rstrip(")") for line in report.splitlines() if line.startswith("![")]
        assert figures and all((out / name / f).stat().st_size > 5000 for f in figures)
        assert exp.title in combined
    steered = RecordStore(out / "window").load()
    assert all(r["tokens_forced"] == r["tags"]["w"] * r["steered_chunks"] > 0 for r in steered)
    language = [r for r in RecordStore(out / "language").load() if r["tags"]["condition"] == "autonomous"]
    assert all(r["tokens_forced"] == 0 for r in language)
    entropy = RecordStore(out / "entropy").load()
    assert all(r["traces"][0]["forced"][:2] == ([1, 1] if r["tags"]["condition"] == "steered" else [0, 0]) for r in entropy)
    assert {r["tags"]["condition"] for r in entropy} == {"steered", "unsteered"}
    oracle = [r for r in RecordStore(out / "user-study").load() if r["tags"]["condition"] == "steered"]
    assert all(r["user"]["user_id"] == "u1" and r["user"]["reaction_s"] == population()[0].reaction_s for r in oracle)
    # the report again from the records alone: the same tables
    before = (out / "window" / "report.md").read_text()
    subprocess.run([sys.executable, "-m", "tokensteer", "experiment", "report", str(out)], cwd=REPO, check=True,
                   capture_output=True, timeout=300)
    after = (out / "window" / "report.md").read_text()
    assert after.split("Reproduce:")[1] == before.split("Reproduce:")[1] and "SIR (pick)" in after


@pytest.mark.e2e
@pytest.mark.timeout(2400)
def test_a_killed_run_resumed_ends_with_the_records_of_an_uninterrupted_one(all_run, fast, tmp_path):
    """`tokensteer experiment` killed mid-run and run again resumes its records. It joins the
    module's deployment (as `all_run` did): what is under test is the record store, not a start."""
    out, _ = all_run
    command = [sys.executable, "-m", "tokensteer", "experiment", "window", "--trials", "1", "--max-steps", "12",
               "--out", str(tmp_path / "window"), "--connect", fast.router_endpoints[0], "--namespace", fast.keys.namespace]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    records = tmp_path / "window" / "records.jsonl"
    wait_until(lambda: proc.poll() is not None or (records.is_file() and len(records.read_text().splitlines()) >= 5),
               startup_timeout_s(), interval_s=0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)  # in the middle of a trial (the deployment it joined goes on)
    proc.wait(10)
    partial = len(RecordStore(tmp_path / "window").load())
    assert 5 <= partial < 16
    subprocess.run(command, cwd=REPO, env=env, check=True, capture_output=True, timeout=1500)
    resumed = RecordStore(tmp_path / "window").load()
    uninterrupted = RecordStore(out / "window").load()
    # Every trial once, none lost or repeated, with the sim's verdict and the same steering (every
    # steered chunk forced the same number of tokens: the lockstep start race is fixed).
    judged = lambda rs: [{k: r[k] for k in ("key", "seed", "tags", "end", "success", "picked", "steps",  # noqa: E731
                                            "tokens_forced", "steered_chunks")} for r in rs]
    assert judged(resumed) == judged(uninterrupted)


# ----- the parts, without services ----------------------------------------------------------
def test_record_store_mends_a_cut_line_and_refuses_another_setting(tmp_path):
    store = RecordStore(tmp_path)
    assert store.open({"policy": "a", "trials": 1}, checked=("policy",)) == []
    store.append({"key": "x", "v": 1})
    with store.path.open("a") as f:
        f.write('{"key": "y", "v"')  # a kill in the middle of a write
    assert store.open({"policy": "a", "trials": 2}, checked=("policy",)) == [{"key": "x", "v": 1}]
    store.append({"key": "y", "v": 2})
    assert [r["key"] for r in store.load()] == ["x", "y"]
    with pytest.raises(SettingMismatch, match="policy"):
        store.open({"policy": "b"}, checked=("policy",))
    assert store.open({"policy": "b"}, fresh=True, checked=("policy",)) == []


def test_trials_have_stable_unique_keys_and_steering_rows_pass_through():
    rule = Condition.parse("w3 wide:window_width=3")
    assert rule.control == {"enabled": True, "window_start": 0, "window_width": 3}
    for name in experiment_names():
        a = make_experiment(name, Params(trials=2, conditions=(rule,))).trials()
        b = make_experiment(name, Params(trials=2, conditions=(rule,))).trials()
        assert [t.key for t in a] == [t.key for t in b] and len({t.key for t in a}) == len(a)
    window = make_experiment("window", Params(trials=1, conditions=(rule,))).trials()
    assert [t.control["window_width"] for t in window if t.tags["condition"] == "w3 wide"] == [3] * 4
    with pytest.raises(Exception, match="no_such_field"):
        make_experiment("window", Params(trials=1, conditions=(Condition.parse("x:no_such_field=1"),))).trials()
    with pytest.raises(ValueError, match="LABEL"):
        Condition.parse("no colon")


def test_condition_docstring_example_builds_a_soft_rule_control():
    (example,) = doctest.DocTestFinder().find(Condition.parse, "Condition.parse", globs={"Condition": Condition})
    result = doctest.DocTestRunner().run(example)
    assert result.attempted == 1 and result.failed == 0
    control = SteeringControl(stamp=0.0, seq=0, sender="test", **Condition.parse("soft w2:window_width=2,rule=soft:beta=2;sigma=4").control)
    assert (control.window_width, control.rule.kind, control.rule.beta, control.rule.sigma) == (2, "soft", 2.0, 4.0)
    assert make_experiment("window", Params(paper=True)).n == 4 and make_experiment("user-study", Params(paper=True)).limit("sponge_swap") == 3600


def test_an_unknown_experiment_is_named(tmp_path):
    result = subprocess.run([sys.executable, "-m", "tokensteer", "experiment", "nope", "--out", str(tmp_path)],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "window" in result.stderr and "nope" in result.stderr
