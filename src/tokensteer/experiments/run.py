"""`tokensteer experiment NAME`: plan the trials, run what is not done yet, write the report;
`tokensteer experiment report DIR`: write it again from the records alone."""

from __future__ import annotations

import dataclasses
import datetime
import json
import shlex
import subprocess
import threading
import time
from pathlib import Path
from typing import Any, Callable

from tokensteer_proto.messages import PolicySpec

from . import entropy, language, sensitivity, steering, user_study  # noqa: F401  (register the experiments)
from .base import Experiment, Params, experiment_names, make_experiment, table
from .runner import DeploymentOptions, TrialError, TrialRunner
from .store import RUN, RecordStore

REPO = Path(__file__).resolve().parents[3]
UNCHECKED = ("trials_per_cell", "params", "command", "code")
"""Setting keys a resumed directory may differ in: more or fewer trials add to it or report a
subset (keys are stable); every other key shapes a trial and must agree."""
TIMING = "timing.json"
ATTEMPTS = 2
"""A trial that cannot be judged (lost traces, missed steering) is run once more, then the run stops."""


def names_for(name: str) -> list[str]:
    if name == "all":
        return experiment_names()
    make_experiment(name)  # unknown names fail here, listing the known ones
    return [name]


def git_version() -> str:
    try:
        return subprocess.run(["git", "-C", str(REPO), "describe", "--always", "--dirty"], capture_output=True,
                              text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def checkpoint_fingerprint(options: DeploymentOptions) -> str | None:
    """sha256 (first 16 hex digits) of the weights the deployment was started with; None when joined."""
    return None if options.connect else options.policy_dir().weights_sha256()[:16]


def policy_identity(options: DeploymentOptions, spec: PolicySpec) -> dict[str, Any]:
    return {"directory": str(options.policy or "embedded (shipped)"), "weights_sha256": checkpoint_fingerprint(options),
            "spec_version": spec.spec_version, "execute_steps": spec.execute_steps, "image_size": spec.image_size}


def command_line(name: str, params: Params, options: DeploymentOptions) -> str:
    """The command that makes this run again (every option that shapes a trial)."""
    args = ["tokensteer", "experiment", name]
    if params.paper:
        args.append("--paper")
    for flag, value in (("--trials", params.trials), ("--seed-base", params.seed_base), ("--max-steps", params.max_steps),
                        ("--execute", options.execute), ("--policy", options.policy)):
        if value is not None:
            args += [flag, str(value)]
    for c in params.conditions:
        fields = ",".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in c.control.items()
                          if not (k == "enabled" and v is True))  # `Condition.parse`'s default
        args += ["--condition", f"{c.label}:{fields}"]
    s = options.sampling
    if s is not None:
        args += ["--sample-first", str(s.first)] + (["--sample-chunks", str(s.chunks)] if s.chunks is not None else [])
    if options.real_time:
        args.append("--real-time")
    return shlex.join(args)


def setting_of(exp: Experiment, policy: dict[str, Any], options: DeploymentOptions, command: str,
               code: str | None = None) -> dict[str, Any]:
    """run.json: everything that shapes this experiment's trials, as it reads back from JSON;
    `code` is the version the running command started from (default: the tree's now)."""
    sampling = dataclasses.asdict(options.sampling) if options.sampling is not None else {"mode": "greedy"}
    return _jsonable({"experiment": exp.name, "policy": policy, "deployment": options.describe()["deployment"],
                      "execute": options.execute, "sampling": sampling, "command": command, "code": code or git_version(),
                      **exp.setting()})


def run_experiments(name: str, params: Params, options: DeploymentOptions, out: Path, *, fresh: bool = False,
                    report: Callable[[str], None] = print, progress: bool = True) -> dict[str, Any]:
    """Run experiment `name` (or `all`), resuming what `out` already holds; returns a summary."""
    from tqdm import tqdm

    experiments = [make_experiment(n, params) for n in names_for(name)]
    plans = [(e, e.trials()) for e in experiments]
    started = time.perf_counter()
    code = git_version()  # the code this command runs: the tree may change under a long run
    summary: dict[str, Any] = {"experiments": {}}
    sections: list[tuple[Experiment, dict[str, Any], list[dict[str, Any]], str]] = []
    with options.deployment(report) as dep:
        spec = dep.policy_spec()
        policy = policy_identity(options, spec)
        runners = [TrialRunner(robot) for robot in dep.robots]
        try:
            for exp, trials in plans:
                where = out if len(plans) == 1 else out / exp.name
                store = RecordStore(where)
                setting = setting_of(exp, policy, options, command_line(exp.name, params, options), code)
                checked = tuple(k for k in setting if k not in UNCHECKED)
                done = {r["key"]: r for r in store.open(setting, fresh=fresh, checked=checked)}
                todo = [t for t in trials if t.key not in done]
                bar = tqdm(total=len(trials), initial=len(trials) - len(todo), desc=exp.name, unit="trial",
                           disable=not progress, dynamic_ncols=True)

                def keep(trial: Any, rec: dict[str, Any]) -> None:
                    store.append(rec)
                    done[rec["key"]] = rec
                    bar.set_postfix_str(f"{trial.key}: {rec['end']}", refresh=False)
                    bar.update()

                run_trials(runners, todo, keep, report)
                bar.close()
                records = planned(trials, done)
                sections.append((exp, setting, records, write_report(exp, setting, records, where)))
                summary["experiments"][exp.name] = {"trials": len(records), "report": str(where / "report.md")}
        finally:
            for runner in runners:
                runner.close()
    wall = time.perf_counter() - started
    (out / TIMING).write_text(json.dumps({"wall_s": round(wall, 1), "experiment": name,
                                          "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}))
    if len(plans) > 1:
        combine(out, sections, wall)
    summary.update({"wall_s": round(wall, 1), "report": str(out / "report.md")})
    return summary


def run_trials(runners: list[TrialRunner], trials: list[Any], keep: Callable[[Any, dict[str, Any]], None],
               report: Callable[[str], None]) -> None:
    """Each trial once, on whichever robot is free (one thread a robot, trials taken in plan order);
    `keep(trial, record)` runs for one record at a time. The first trial that fails for good stops
    the others from taking more and is raised once the running ones end."""
    pending = list(reversed(trials))
    lock = threading.Lock()
    failures: list[BaseException] = []

    def work(runner: TrialRunner) -> None:
        while True:
            with lock:
                if failures or not pending:
                    return
                trial = pending.pop()
            try:
                rec = _attempt(runner, trial, report)
            except BaseException as exc:  # noqa: BLE001 - handed to the caller below
                with lock:
                    failures.append(exc)
                return
            with lock:
                keep(trial, rec)

    if len(runners) == 1:
        work(runners[0])
    else:
        threads = [threading.Thread(target=work, args=(r,), name=f"robot-{i}") for i, r in enumerate(runners)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    if failures:
        raise failures[0]


def _attempt(runner: TrialRunner, trial: Any, report: Callable[[str], None]) -> dict[str, Any]:
    for attempt in range(1, ATTEMPTS + 1):
        try:
            return runner.run(trial)
        except TrialError as exc:
            if attempt == ATTEMPTS:
                raise
            report(f"{exc}; running {trial.key} once more")
    raise AssertionError("unreachable")


def planned(trials: list[Any], done: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The records of the planned trials that are done, in the plan's order: what a report is made
    of, whether it is written after a run or again from the records (a directory resumed with fewer
    trials keeps the others' records, and reports the plan's)."""
    return [done[t.key] for t in trials if t.key in done]


def write_report(exp: Experiment, setting: dict[str, Any], records: list[dict[str, Any]], where: Path) -> str:
    """`where/report.md` from the setting and the records; returns the experiment's section."""
    section = exp.report(records, where) if records else "No trials yet."
    (where / "report.md").write_text(header(exp.title, setting, records) + "\n\n" + section + "\n")
    return section


def combine(out: Path, sections: list[tuple[Experiment, dict[str, Any], list[dict[str, Any]], str]], wall_s: float | None) -> None:
    """`out/report.md` over the experiments' sections (their figures linked in their directories)."""
    parts, all_records = [], []
    for exp, _, records, section in sections:
        section = "\n".join(line.replace("](", f"]({exp.name}/") if line.startswith("![") else line for line in section.split("\n"))
        parts.append(f"## {exp.title}\n\n" + section)
        all_records += records
    first = sections[0][1]
    command = shlex.split(first["command"]) if first.get("command") else None
    if command:
        command[2] = "all"  # tokensteer experiment NAME ...: the same options made every section
    common = {k: first[k] for k in ("policy", "deployment", "code", "execute", "sampling") if k in first} | {"experiment": "all", "command": command and shlex.join(command)}
    (out / "report.md").write_text(header("All experiments", common, all_records, wall_s) + "\n\n" + "\n\n".join(parts) + "\n")


def regenerate(root: Path) -> list[Path]:
    """`tokensteer experiment report DIR`: every report under DIR written again from run.json and
    the records alone (an `all` directory: each experiment's, then the combined one)."""
    root = Path(root)
    timing = json.loads((root / TIMING).read_text()) if (root / TIMING).is_file() else {}
    dirs = [root] if (root / RUN).is_file() else [root / n for n in experiment_names() if (root / n / RUN).is_file()]
    if not dirs:
        raise FileNotFoundError(f"{root}: no {RUN} here or in an experiment's directory below it")
    sections = []
    for where in dirs:
        setting = json.loads((where / RUN).read_text())
        exp = make_experiment(setting["experiment"], Params.from_description(setting.get("params", {})))
        records = planned(exp.trials(), {r["key"]: r for r in RecordStore(where).load()})
        sections.append((exp, setting, records, write_report(exp, setting, records, where)))
    written = [d / "report.md" for d in dirs]
    if dirs != [root]:
        combine(root, sections, timing.get("wall_s"))
        written.append(root / "report.md")
    return written


def _jsonable(value: Any) -> Any:
    """The setting as it reads back from run.json (tuples become lists, paths strings), so a resume compares equal."""
    return json.loads(json.dumps(value, default=str))


def header(title: str, setting: dict[str, Any], records: list[dict[str, Any]], wall_s: float | None = None) -> str:
    """The report's first part: what produced it, so it can be reproduced."""
    sim_s = sum(r["sim_s"] for r in records)
    trial_wall = sum(r["timing"]["wall_s"] for r in records)
    p = setting["policy"]
    limits = setting.get("max_steps")
    limits = ", ".join(f"{t} {m}" for t, m in limits.items()) if isinstance(limits, dict) else str(limits)
    sampling = setting.get("sampling") or {"mode": "greedy"}
    rows = [
        ["policy", f"{p['directory']} (spec {p['spec_version']}, weights sha256 {p['weights_sha256'] or 'unknown'})"],
        ["policy runs", f"{setting.get('execute') or p['execute_steps'] or 'the sim default (8)'} actions a chunk, images "
                        f"{p['image_size']}, decoding {', '.join(f'{k} {v}' for k, v in sampling.items() if v is not None)}"],
        ["deployment", setting["deployment"]],
        ["trials", f"{len(records)} ({setting['trials_per_cell']} {setting['cell']}), seeds from {setting['seed_base']}, "
                   f"episode limits (steps at 15 Hz): {limits}" if "cell" in setting
                   else f"{len(records)} (each experiment's section says how they were drawn)"],
        ["code", f"tokensteer {setting.get('code', 'unknown')} (when the command that made the latest records started); report written by {git_version()}"],
        ["date", datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")],
        ["time", f"{sim_s:.0f} s of sim time in {trial_wall:.0f} s of trials ({sim_s / max(trial_wall, 1e-9):.2f}× real time)"
                 + (f"; {wall_s:.0f} s wall for the command" if wall_s is not None else "")],
    ]
    reproduce = f"\n\nReproduce: `{setting['command']}`" if setting.get("command") else ""
    return f"# {title}\n\n" + table(["setting", "value"], rows) + reproduce
