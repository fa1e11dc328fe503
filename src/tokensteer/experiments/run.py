"""`tokensteer experiment NAME`: plan the trials, run what is not done yet, write the report."""

from __future__ import annotations

import datetime
import subprocess
import time
from pathlib import Path
from typing import Any, Callable

from tokensteer_proto.messages import PolicySpec

from . import entropy, language, steering, user_study  # noqa: F401  (register the experiments)
from .base import Params, experiment_names, make_experiment, table
from .runner import DeploymentOptions, TrialRunner
from .store import RecordStore

REPO = Path(__file__).resolve().parents[3]
CHECKED = ("policy", "deployment", "seed_base", "max_steps")
"""A resumed directory must agree on these; more or fewer trials simply add to it (keys are stable)."""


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


def run_experiments(name: str, params: Params, options: DeploymentOptions, out: Path, *, fresh: bool = False,
                    report: Callable[[str], None] = print, progress: bool = True) -> dict[str, Any]:
    """Run experiment `name` (or `all`), resuming what `out` already holds; returns a summary."""
    from tqdm import tqdm

    experiments = [make_experiment(n, params) for n in names_for(name)]
    plans = [(e, e.trials()) for e in experiments]
    started = time.perf_counter()
    sections, summary = [], {"experiments": {}}
    with options.deployment(report) as dep:
        spec = dep.policy_spec()
        policy = policy_identity(options, spec)
        deployment = options.describe()["deployment"]
        runner = TrialRunner(dep)
        try:
            for exp, trials in plans:
                where = out if len(plans) == 1 else out / exp.name
                store = RecordStore(where)
                setting = _jsonable({"experiment": exp.name, "policy": policy, "deployment": deployment, **exp.setting()})
                done = {r["key"]: r for r in store.open(_jsonable(setting), fresh=fresh, checked=CHECKED)}
                todo = [t for t in trials if t.key not in done]
                bar = tqdm(total=len(trials), initial=len(trials) - len(todo), desc=exp.name, unit="trial",
                           disable=not progress, dynamic_ncols=True)
                for trial in todo:
                    rec = runner.run(trial)
                    store.append(rec)
                    done[rec["key"]] = rec
                    bar.set_postfix_str(f"{trial.key}: {rec['end']}", refresh=False)
                    bar.update()
                bar.close()
                records = [done[t.key] for t in trials if t.key in done]
                section = exp.report(records, where) if records else "No trials yet."
                (where / "report.md").write_text(header(exp.title, setting, records) + "\n\n" + section + "\n")
                sections.append((exp, records, section, setting))
                summary["experiments"][exp.name] = {"trials": len(records), "report": str(where / "report.md")}
        finally:
            runner.close()
    wall = time.perf_counter() - started
    if len(plans) > 1:
        body = "\n\n".join(f"## {exp.title}\n\n" + "\n".join(
            line.replace("](", f"]({exp.name}/") if line.startswith("![") else line for line in section.split("\n"))
            for exp, _, section, _ in sections)
        all_records = [r for _, rs, _, _ in sections for r in rs]
        common = {k: sections[0][3][k] for k in ("policy", "deployment")} | {"experiment": "all"}
        (out / "report.md").write_text(header("All experiments", common, all_records, wall)
                                       + "\n\n" + body + "\n")
    summary.update({"wall_s": round(wall, 1), "report": str(out / "report.md")})
    return summary


def _jsonable(value: Any) -> Any:
    """The setting as it reads back from run.json (tuples become lists), so a resume compares equal."""
    import json

    return json.loads(json.dumps(value))


def header(title: str, setting: dict[str, Any], records: list[dict[str, Any]], wall_s: float | None = None) -> str:
    """The report's first part: what produced it, so it can be reproduced."""
    sim_s = sum(r["sim_s"] for r in records)
    trial_wall = sum(r["timing"]["wall_s"] for r in records)
    p = setting["policy"]
    rows = [
        ["policy", f"{p['directory']} (spec {p['spec_version']}, weights sha256 {p['weights_sha256'] or 'unknown'})"],
        ["policy runs", f"{p['execute_steps'] or 'the sim default (8)'} actions a chunk, images {p['image_size']}"],
        ["deployment", setting["deployment"]],
        ["trials", f"{len(records)} ({setting['trials_per_cell']} {setting['cell']}), seeds from "
                   f"{setting['seed_base']}, at most {setting['max_steps']} steps an episode" if "cell" in setting
                   else f"{len(records)} (each experiment's section says how they were drawn)"],
        ["code", f"tokensteer {git_version()}"],
        ["date", datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")],
        ["time", f"{sim_s:.0f} s of sim time in {trial_wall:.0f} s of trials ({sim_s / max(trial_wall, 1e-9):.2f}× real time)"
                 + (f"; {wall_s:.0f} s wall for this command" if wall_s is not None else "")],
    ]
    return f"# {title}\n\n" + table(["setting", "value"], rows) + (
        "\n\nReproduce: `tokensteer experiment "
        + f"{setting['experiment']} --seed-base {setting.get('seed_base')} --trials {setting.get('trials_per_cell')}"
        + (f" --policy {p['directory']}" if not p["directory"].startswith("embedded") else "") + "`"
        if setting["experiment"] != "all" else "")
