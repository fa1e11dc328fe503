"""The report maths on synthetic records with known answers: intervals, tests, the metrics' filters,
the entropy aggregation, the per-user analysis, the loud failures, and a report made again from
its records alone. No services: these are the numbers a reader of a report has to trust."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from tokensteer.experiments import metrics, stats
from tokensteer.experiments.base import Params, make_experiment
from tokensteer.experiments.entropy import first_chunks
from tokensteer.experiments.run import UNCHECKED, regenerate, setting_of, write_report
from tokensteer.experiments.runner import DeploymentOptions, TrialError, check, held_s
from tokensteer.experiments.store import RECORDS, RecordStore, SettingMismatch
from tokensteer.experiments.users import RANGES, USERS, population
from tokensteer_proto.messages import DecodeTrace, DirectionIntent, EpisodeEvent, RobotState

DIRECTIONS = ("forward", "back", "left", "right")
OTHER = {"forward": "back", "back": "forward", "left": "right", "right": "left"}


def rec(key: str, tags: dict, *, task: str = "block_bowl", seed: int = 0, success: bool = False, steps: int = 100,
        **fields) -> dict:
    """A trial record as `runner.record` writes it, with what a test does not care about filled in."""
    r = {"key": key, "task": task, "seed": seed, "tags": tags, "control": {}, "user": {}, "end": "success" if success else "timeout",
         "success": success, "steps": steps, "sim_s": steps / 15.0, "progress": float(success), "path": [[0.45, 0.0, 0.36]] * 3,
         "tokens_forced": 0, "tokens_total": 0, "steered_chunks": 0, "layout": {}, "cameras": [64, 64], "execute_steps": 4,
         "max_steps": 600, "key_s": None, "steered_steps": None, "timing": {"wall_s": 1.0, "decode_ms_median": 40.0}}
    r.update(fields)
    return r


def sweep(label: str, axis: str, value: int, picks: dict[str, list[bool]], efficiency: float = 0.6, base: int = 0) -> list[dict]:
    """Window/start-index records: picks[direction][i] says whether seed base + i picked the steered block."""
    out = []
    for d, hits in picks.items():
        for i, hit in enumerate(hits, start=base):
            picked = d if hit else OTHER[d]
            out.append(rec(f"{label}/{d}/s{i}", {"condition": label, "direction": d, "w": value if axis == "w" else 2,
                                                  "b": value if axis == "b" else 0}, seed=i, success=True,
                           picked_direction=picked, placed_direction=picked, pick_path_efficiency=efficiency,
                           tokens_forced=2, tokens_total=20, steered_chunks=1))
    return out


# ----- intervals and tests: known answers ---------------------------------------------------
def test_wilson_interval_is_the_score_interval():
    z = 1.959963984540054
    for k, n in ((6, 16), (0, 4), (16, 16), (29, 40)):
        p = k / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        e = stats.proportion(k, n)
        assert (e.value, e.n) == (p, n)
        assert e.low == pytest.approx(centre - half, abs=1e-9) and e.high == pytest.approx(centre + half, abs=1e-9)
    assert stats.proportion(0, 4).cell() == "0.00 [0.00, 0.49] (n 4)"
    empty = stats.proportion(0, 0)
    assert math.isnan(empty.value) and empty.cell() == "– (n 0)"
    with pytest.raises(ValueError):
        stats.proportion(5, 4)


def test_bootstrap_intervals_and_their_edges():
    e = stats.bootstrap([1.0, 2.0, 3.0, 4.0, 5.0])
    assert e.value == 3.0 and 1.0 <= e.low < 3.0 < e.high <= 5.0 and e.n == 5
    assert stats.bootstrap([1.0, 2.0, 3.0, 4.0, 5.0]) == e  # seeded: a report regenerates to the same digits
    med = stats.bootstrap([10, 20, 30, 40, 1000], "median")
    assert med.value == 30 and med.high <= 1000
    assert stats.bootstrap([0.4] * 5).row() == [0.4, 0.4, 0.4, 5]
    one = stats.bootstrap([0.7])
    assert one.value == 0.7 and math.isnan(one.low) and one.cell() == "0.70 (n 1)"
    few = stats.bootstrap([0.5, 0.6, 0.7, 0.8])  # too few to resample: the value and its n, no interval
    assert few.value == pytest.approx(0.65) and few.cell() == "0.65 (n 4)"
    assert math.isnan(stats.bootstrap([]).value)
    with pytest.raises(ValueError, match="non-finite"):
        stats.bootstrap([0.5, float("nan")])


def test_exact_tests_give_their_textbook_p_values():
    assert stats.fisher(4, 4, 1, 4).p == pytest.approx(1 / 7)  # hypergeometric: the "4/4 vs 1/4" of the old docs
    assert stats.mcnemar([False] * 6, [True] * 6).p == pytest.approx(2 * 0.5 ** 6)
    assert stats.mcnemar([True, False, True], [True, False, True]).p == 1.0  # no discordant pair
    assert stats.signed_rank([0.0] * 7, [1, 2, 3, 4, 5, 6, 7]).p == pytest.approx(2 / 2 ** 7)
    assert stats.signed_rank([0.3, 0.3], [0.3, 0.3]).p == 1.0
    assert stats.mann_whitney([1, 2, 3], [4, 5, 6]).p == pytest.approx(0.1)  # exact: 2 of C(6, 3) = 20 arrangements
    rank_sum = stats.paper_rank_sum([0.0, 0.0], [0.0, 1.0])
    assert rank_sum.p == pytest.approx(0.439, abs=1e-3) and "the paper's" in rank_sum.name  # the old report's p at n = 2
    with pytest.raises(ValueError, match="paired"):
        stats.mcnemar([True], [True, False])


def test_the_trend_test_is_cochran_armitage_for_rates():
    t = stats.trend([0, 0, 1, 1], [1, 1, 0, 0])
    assert "Cochran-Armitage" in t.name and t.statistic == pytest.approx(-1.0)
    assert t.p == pytest.approx(1 / 3)  # 2 of the 6 arrangements are as extreme
    flat = stats.trend([0, 1, 2, 3], [1, 1, 1, 1])
    assert flat.p == 1.0 and not flat.significant
    words = stats.trend_words("SIR", "b", t, stats.proportion(2, 2), stats.proportion(0, 2))
    assert "no trend of SIR with b is shown" in words and "falls" not in words
    falling = stats.trend([0] * 16 + [3] * 16, [1] * 15 + [0] + [0] * 14 + [1] * 2)
    assert falling.significant and falling.statistic < 0
    assert stats.trend_words("SIR", "b", falling, stats.proportion(15, 16), stats.proportion(2, 16)).startswith("SIR falls with b")
    assert "linear trend" in stats.trend([1, 2, 3, 4], [0.9, 0.7, 0.6, 0.2]).name


def test_the_trend_test_agrees_with_the_textbook_cochran_armitage():
    """Past 7 trials the permutation p is Monte Carlo: it must match the asymptotic Cochran-Armitage
    test, chi2 = N r^2 on 1 df (the conditional variance), on a table large enough for both."""
    from scipy.stats import norm

    b = [0] * 40 + [1] * 40 + [2] * 40 + [3] * 40
    hits = [1] * 30 + [0] * 10 + [1] * 26 + [0] * 14 + [1] * 22 + [0] * 18 + [1] * 19 + [0] * 21
    x, y = np.asarray(b, float), np.asarray(hits, float)
    n, k = len(y), y.sum()
    t_stat = float(np.sum(y * (x - x.mean())))
    var = k * (n - k) / n * np.sum((x - x.mean()) ** 2) / n
    p_textbook = 2 * norm.sf(abs(t_stat) / math.sqrt(var))  # Armitage (1955), conditional on the totals
    got = stats.trend(b, hits)
    assert got.statistic < 0 and got.p == pytest.approx(p_textbook, abs=0.004)


# ----- the metrics as the paper defines them ------------------------------------------------
def test_mpe_averages_the_sir_successes_only_and_a_success_without_a_path_fails():
    rs = [rec("a", {"direction": "left"}, success=True, picked_direction="left", pick_path_efficiency=0.5),
          rec("b", {"direction": "left"}, success=True, picked_direction="left", pick_path_efficiency=0.7),
          rec("c", {"direction": "left"}, success=True, picked_direction="right", pick_path_efficiency=0.9),
          rec("d", {"direction": "left"}, picked_direction=None, pick_path_efficiency=0.0)]
    assert metrics.mpe_values(rs) == [0.5, 0.7]  # not the other block's 0.9, not the no-pick's 0
    assert stats.bootstrap(metrics.mpe_values(rs)).value == pytest.approx(0.6)
    with pytest.raises(metrics.RecordError, match="e"):
        metrics.mpe_values([rec("e", {"direction": "left"}, picked_direction="left", pick_path_efficiency=0.0)])


def test_both_sirs_pick_and_pick_and_place():
    lifted_then_other = rec("x", {"direction": "left"}, success=True, picked_direction="left", placed_direction="back")
    assert metrics.sir_pick(lifted_then_other) and not metrics.sir_place(lifted_then_other)
    assert metrics.sir_place(rec("y", {"direction": "left"}, picked_direction="left")) is None  # an old record: unknown, not False
    assert metrics.token_fraction(rec("z", {}, tokens_forced=3, tokens_total=0)) is None


def test_entropy_is_over_action_positions_only_and_nan_is_never_zero():
    trace = {"step": 0, "ids": [5, 6, 7, 8, -1], "forced": [1, 1, 0, 0, 0], "entropy_action": [0.1, 0.2, 3.0, None, 9.9]}
    after = metrics.after_window(trace, 2)
    assert after[0] == 3.0 and math.isnan(after[1]) and len(after) == 2  # the end marker's 9.9 is not an action position
    rows = [np.array([1.0, 2.0, 3.0]), np.array([5.0, float("nan")]), np.array([7.0])]
    assert metrics.by_position(rows) == [[1.0, 5.0, 7.0], [2.0], [3.0]]
    assert metrics.by_position(rows, from_end=True) == [[3.0, 7.0], [2.0, 5.0], [1.0]]
    assert metrics.nan_count(rows) == 1
    with pytest.raises(metrics.RecordError, match="ids"):
        metrics.action_entropy({"step": 3, "ids": [1, 2], "entropy_action": [0.1]})


# ----- reports from synthetic records -------------------------------------------------------
def _cells(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def test_window_report_cells_tests_and_figure_data(tmp_path):
    exp = make_experiment("window", Params(trials=4))
    records = (sweep("w1", "w", 1, {d: [False] * 4 for d in DIRECTIONS}, 0.7)
               + sweep("w2", "w", 2, {d: [True] * 4 for d in DIRECTIONS}, 0.6)
               + sweep("w4", "w", 4, {d: [True] * 4 for d in DIRECTIONS}, 0.5)
               + sweep("w6", "w", 6, {d: [True, True, True, False] for d in DIRECTIONS}, 0.4))
    text = exp.report(records, tmp_path)
    assert "| w1 | 16 | 0.00 [0.00, 0.19] (n 16) |" in text and "1.00 [0.81, 1.00] (n 16)" in text
    assert "0/4 / 0/4 / 0/4 / 0/4" in text and "| w6 | 16 | 0.75 [" in text and "0.400 [0.400, 0.400] (n 12)" in text
    assert "SIR at w = 2 is higher than SIR at w = 1" in text and f"p = {2 * 0.5 ** 16:.3g}" in text  # McNemar, 16 pairs one way
    assert "MPE falls with w" in text  # every successful w2 trial 0.6, every w6 0.4: a trend the test finds
    assert "Where we differ" in text and "4 of each 10-action chunk" in text and "executes 8" in text
    data = {(r["condition"], r["metric"]): r for r in _cells(tmp_path / "window_mpe.csv")}
    assert float(data[("w1", "sir")]["value"]) == 0.0 and int(data[("w1", "sir")]["n"]) == 16
    assert data[("w1", "mpe")]["value"] == "nan"  # no SIR success: no MPE, never 0
    assert float(data[("w2", "sir")]["paper"]) == 1.0
    assert len(_cells(tmp_path / "window_paths.csv")) == 3 * len(records)


def test_start_index_says_falls_only_when_the_trend_test_does(tmp_path):
    exp = make_experiment("start-index", Params(trials=4))
    falling = [r for b, hits in enumerate(([True] * 4, [True, True, True, False], [True, False, False, False], [False] * 4))
               for r in sweep(f"b{b}", "b", b, {d: hits for d in DIRECTIONS})]
    assert "SIR (pick) falls with b" in exp.report(falling, tmp_path)
    noisy = [r for b, hits in enumerate(([True, False] * 2, [False, True] * 2, [True, True, False, False], [True, False] * 2))
             for r in sweep(f"b{b}", "b", b, {d: hits for d in DIRECTIONS})]
    text = exp.report(noisy, tmp_path)
    assert "no trend of SIR (pick) with b is shown" in text and "SIR (pick) falls" not in text


def _entropy_records(n_scenes: int, drop: float) -> list[dict]:
    """Steered first chunks whose first free position is `drop` nats below the unsteered one's."""
    rng = np.random.default_rng(1)
    out = []
    for s in range(n_scenes):
        base = [float(x) for x in rng.uniform(2.0, 4.0, 6)]
        out.append(rec(f"unsteered/s{s}", {"condition": "unsteered", "direction": None, "scene": s}, task="scattered_blocks", seed=s,
                       traces=[{"step": 0, "ids": list(range(6)) + [-1], "forced": [0] * 7, "entropy_action": base + [0.01]}]))
        for d in DIRECTIONS:
            ent = [0.0, 0.0, base[2] - drop * (1 + 0.01 * s), *base[3:]]  # no tied differences: the exact test
            out.append(rec(f"{d}/s{s}", {"condition": "steered", "direction": d, "scene": s}, task="scattered_blocks", seed=s,
                           traces=[{"step": 0, "ids": [s % 3, 1, 2, 3, 4, 5, -1], "forced": [1, 1, 0, 0, 0, 0, 0],
                                    "entropy_action": ent + [0.01]}]))
    return out


def test_entropy_against_the_unsteered_baseline_on_the_same_scenes(tmp_path):
    exp = make_experiment("entropy", Params(trials=20))
    text = exp.report(_entropy_records(20, drop=1.0), tmp_path)
    assert "steered entropy is lower than the unsteered policy's" in text
    assert "| forward | 20 | 3 |" in text and "| unsteered (baseline) | 20 | 1 |" in text  # ids s % 3 steered, one unsteered
    assert f"p = {2 / 2 ** 20:.3g} (n 20)" in text  # every scene lower: the exact signed-rank's smallest p
    curve = {(r["alignment"], r["position"], r["condition"]): r for r in _cells(tmp_path / "entropy.csv")}
    assert int(curve[("start", "3", "steered")]["n"]) == 80 and int(curve[("start", "3", "unsteered")]["n"]) == 20
    assert "end" in {a for a, _, _ in curve}
    same = exp.report(_entropy_records(20, drop=0.0), tmp_path)
    assert "not shown to differ from the unsteered" in same


def test_a_steered_entropy_trial_whose_steering_was_missed_fails_loudly():
    broken = _entropy_records(2, 1.0)
    broken[1]["traces"][0]["forced"] = [0] * 7
    with pytest.raises(metrics.RecordError, match="forward/s0"):
        first_chunks(broken)


def test_user_study_deals_users_and_tests_per_user(tmp_path):
    users = population()
    assert len(users) == USERS == len({u.id for u in users})
    for u in users:
        for k, (lo, hi) in RANGES.items():
            assert lo <= getattr(u, k) <= hi
    exp = make_experiment("user-study", Params(trials=14))
    trials = [t for t in exp.trials() if t.tags["condition"] == "steered" and t.task == "drawer"]
    assert [t.tags["user"] for t in trials[:8]] == [u.id for u in users] + ["u1"]
    assert trials[2].user["reaction_s"] == users[2].reaction_s and trials[0].max_steps == 900  # the task's own limit
    assert make_experiment("user-study", Params(paper=True)).limit("sponge_swap") == 3600
    records = []
    for t in exp.trials():
        steered = t.tags["condition"] == "steered"
        ok = steered and t.seed % 14 != 3  # steering wins on 13 of 14 seeds, autonomy on none
        records.append(rec(t.key, t.tags, task=t.task, seed=t.seed, success=ok and t.task == "drawer", steps=300 if ok else 900,
                           progress=(1.0 if ok else 1 / 3) if t.task == "sponge_swap" else float(ok), tokens_forced=40 if steered else 0,
                           tokens_total=400, key_s=6.0 if steered else 0.0, steered_steps=120 if steered else 0))
    text = exp.report(records, tmp_path)
    assert "drawer: steering raises success" in text and "sponge_swap: steering raises stage progress" in text
    assert f"McNemar exact: p = {2 * 0.5 ** 13:.3g} (n 14)" in text
    assert f"Wilcoxon signed-rank: p = {2 / 2 ** 7:.3g} (n 7)" in text  # all seven users better: the per-user test
    assert "rank-sum (the paper's test)" in text and "10.0 %" in text  # tokens forced 40 of 400
    rows = _cells(tmp_path / "user_study_users.csv")
    assert len(rows) == 2 * USERS and {r["user"] for r in rows} == {u.id for u in users}
    with pytest.raises(metrics.RecordError, match="progress"):
        exp.report([{**records[-1], "progress": None}, *records[:-1]], tmp_path)


def test_the_sensitivity_grid_runs_every_cell_on_the_same_seeds():
    exp = make_experiment("user-sensitivity", Params(trials=2))
    trials = exp.trials()
    assert len(trials) == 2 * 9 * 2 and len({t.key for t in trials}) == len(trials)
    cell = [t for t in trials if t.tags["reaction_s"] == 0.8 and t.tags["error_rate"] == 0.15]
    assert {t.seed for t in cell} == {40_000, 40_001} and cell[0].user["reaction_s"] == 0.8 and cell[0].user["error_rate"] == 0.15


# ----- the runner's loud failures and the user's key time -----------------------------------
def _trace(step: int, forced: list[int], width: int) -> DecodeTrace:
    n = len(forced)
    return DecodeTrace(stamp=0.0, seq=step, sender="policy", episode_id="e", step=step, ids=np.arange(n), forced=np.array(forced, bool),
                       entropy_action=np.zeros(n), entropy_full=np.zeros(n), window_width=width, valid=True, spec_version="x")


def _state(step: int, steered: bool = False) -> RobotState:
    z = np.zeros(7)
    return RobotState(stamp=0.0, seq=step, sender="sim", episode_id="e", step=step, joint_position=z, joint_velocity=z,
                      gripper_position=0.0, ee_position=np.zeros(3), ee_quat=np.array([1.0, 0, 0, 0]), steered=steered)


def test_a_trial_with_lost_traces_or_states_or_missed_steering_fails_loudly():
    steered = make_experiment("window", Params(trials=1)).trials()[0]
    end = EpisodeEvent(stamp=1.0, seq=1, sender="sim", episode_id="e", kind="timeout", step=8, detail={"chunks": 2})
    states = [_state(i) for i in range(9)]
    check(steered, end, states, [_trace(0, [1, 0, 0], 1), _trace(4, [1, 0, 0], 1)])  # all there: no error
    with pytest.raises(TrialError, match="1 of 2 decode traces lost"):
        check(steered, end, states, [_trace(0, [1, 0, 0], 1)])
    with pytest.raises(TrialError, match="robot states lost"):
        check(steered, end, states[:-2], [_trace(0, [1, 0, 0], 1), _trace(4, [0, 0, 0], 0)])
    with pytest.raises(TrialError, match="steering was missed"):
        check(steered, end, states, [_trace(0, [0, 0, 0], 0), _trace(4, [1, 0, 0], 1)])
    autonomous = make_experiment("language", Params(trials=1)).trials()[0]
    check(autonomous, end, states, [_trace(0, [0, 0, 0], 0), _trace(4, [0, 0, 0], 0)])  # no steering expected


def test_key_time_is_the_active_intent_within_the_episode():
    def intent(t: float, active: bool) -> DirectionIntent:
        return DirectionIntent(stamp=t, seq=int(t * 100), sender="intent", active=active, source="scripted",
                               direction="left" if active else None, vector=np.array([0.0, 1.0, 0.0]) if active else None,
                               magnitude=0.5 if active else 0.0)
    msgs = [intent(0.5, True), intent(1.05, True), intent(1.0, True), intent(1.5, False), intent(2.0, True), intent(2.5, False)]
    assert held_s(msgs, 1.0, 3.0) == pytest.approx(1.0)  # [1.0, 1.5) and [2.0, 2.5)
    assert held_s([intent(2.8, True)], 1.0, 3.0) == pytest.approx(0.2)  # still held at the end
    assert held_s([], 0.0, 5.0) == 0.0


# ----- run.json, resume, and a report from the records alone --------------------------------
def test_resume_refuses_any_setting_that_shapes_a_trial(tmp_path):
    from tokensteer.client import Sampling

    exp = make_experiment("window", Params(trials=1))
    policy = {"directory": "embedded (shipped)", "weights_sha256": "abc", "spec_version": "s", "execute_steps": 4, "image_size": [64, 64]}
    greedy = setting_of(exp, policy, DeploymentOptions(), "tokensteer experiment window")
    assert greedy["max_steps"] == {"block_bowl": 600} and greedy["sampling"] == {"mode": "greedy"}
    checked = tuple(k for k in greedy if k not in UNCHECKED)
    store = RecordStore(tmp_path)
    store.open(greedy, checked=checked)
    store.append({"key": "w1/forward/s10000"})
    more = setting_of(make_experiment("window", Params(trials=3)), policy, DeploymentOptions(), "tokensteer experiment window --trials 3")
    assert store.open(more, checked=checked) == [{"key": "w1/forward/s10000"}]  # more trials add to the directory
    for other in (setting_of(exp, policy, DeploymentOptions(sampling=Sampling("sample", first=2, seed=0)), "x"),
                  setting_of(exp, policy, DeploymentOptions(execute=8), "x"),
                  setting_of(make_experiment("window", Params(trials=1, max_steps=300)), policy, DeploymentOptions(), "x")):
        with pytest.raises(SettingMismatch):
            store.open(other, checked=checked)


def test_the_reproduce_line_parses_back_to_the_same_run(tmp_path, monkeypatch):
    """The Reproduce line, run through the real command line, asks for the same trials and deployment."""
    import shlex

    from typer.testing import CliRunner

    from tokensteer.cli import app
    from tokensteer.client import Sampling
    from tokensteer.experiments import run as run_module
    from tokensteer.experiments.base import Condition
    from tokensteer.experiments.run import command_line

    params = Params(trials=3, seed_base=5, max_steps=240, paper=True,
                    conditions=(Condition.parse("soft w2:window_width=2,rule=soft:beta=2;sigma=4"),))
    options = DeploymentOptions(execute=8, sampling=Sampling("sample", first=2, chunks=1, seed=0))
    line = command_line("window", params, options)
    asked = {}
    monkeypatch.setattr(run_module, "run_experiments", lambda name, p, o, out, **kw: asked.update(name=name, params=p, options=o) or {})
    result = CliRunner().invoke(app, shlex.split(line)[1:] + ["--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert asked["name"] == "window" and asked["params"] == params
    assert (asked["options"].execute, asked["options"].sampling) == (8, options.sampling)


def test_a_report_is_made_again_from_its_records_alone(tmp_path):
    exp = make_experiment("window", Params(trials=4))
    policy = {"directory": "embedded (shipped)", "weights_sha256": "abc", "spec_version": "s", "execute_steps": 4, "image_size": [64, 64]}
    setting = setting_of(exp, policy, DeploymentOptions(), "tokensteer experiment window --trials 4")
    where = tmp_path / "window"
    where.mkdir()
    (where / "run.json").write_text(json.dumps(setting))
    records = [r for w in (1, 2, 4, 6) for r in sweep(f"w{w}", "w", w, {d: [w > 1] * 4 for d in DIRECTIONS}, base=10_000)]
    assert [r["key"] for r in records] == [t.key for t in exp.trials()]  # the plan's trials, as a run records them
    (where / RECORDS).write_text("".join(json.dumps(r) + "\n" for r in records))
    first = write_report(exp, setting, records, where)
    assert regenerate(tmp_path) == [where / "report.md", tmp_path / "report.md"]
    again = (where / "report.md").read_text()
    assert first in again and "Reproduce: `tokensteer experiment window --trials 4`" in again
    combined = (tmp_path / "report.md").read_text()
    assert "Reproduce: `tokensteer experiment all --trials 4`" in combined
    assert f"tokensteer {setting['code']} (" in combined and "decoding mode greedy" in combined  # the run's, not "unknown"
    import gzip

    (where / (RECORDS + ".gz")).write_bytes(gzip.compress((where / RECORDS).read_bytes()))
    (where / RECORDS).unlink()  # a published run: the records compressed
    assert regenerate(where) == [where / "report.md"] and first in (where / "report.md").read_text()
    with pytest.raises(FileNotFoundError):
        regenerate(tmp_path / "nothing")
    fewer = setting_of(make_experiment("window", Params(trials=2)), policy, DeploymentOptions(), "tokensteer experiment window --trials 2")
    (where / "run.json").write_text(json.dumps(fewer))  # resumed with fewer trials: the plan's records are reported
    regenerate(where)
    assert "| w2 | 8 |" in (where / "report.md").read_text()
