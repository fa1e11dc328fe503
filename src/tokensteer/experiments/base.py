"""What an experiment is: its trials, and the report section it makes of their records."""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from .trials import Trial

_REGISTRY: dict[str, type["Experiment"]] = {}


@dataclass(frozen=True)
class Condition:
    """One steering setting (a row of a table): a label and its `SteeringControl` fields."""

    label: str
    control: dict[str, Any]

    @classmethod
    def parse(cls, text: str) -> "Condition":
        """`LABEL:field=value,field=value` (values JSON, else strings) -> a row of `SteeringControl`
        fields; a rule's own parameters are `;`-separated inside its text form, e.g.

        >>> Condition.parse("soft w2:window_width=2,rule=soft:beta=2;sigma=4").control
        {'enabled': True, 'window_start': 0, 'window_width': 2, 'rule': 'soft:beta=2;sigma=4'}
        """
        label, _, rest = text.partition(":")
        if not label.strip() or not rest.strip():
            raise ValueError(f"condition {text!r}: use LABEL:field=value[,field=value...]")
        control: dict[str, Any] = {"enabled": True, "window_start": 0}
        for item in rest.split(","):
            key, eq, value = item.partition("=")
            if not eq:
                raise ValueError(f"condition {text!r}: {item!r} is not field=value")
            try:
                control[key.strip()] = json.loads(value)
            except ValueError:
                control[key.strip()] = value.strip()
        return cls(label.strip(), control)


@dataclass(frozen=True)
class Params:
    """What the command line sets for every experiment."""

    trials: int | None = None
    """Trials per cell (None: the experiment's default; see each experiment's `cell`)."""
    seed_base: int | None = None
    max_steps: int | None = None
    """Every episode's limit in 15 Hz steps (None: each task's own, as `tokensteer eval` uses, or
    the paper's where `paper` is set and the paper states one)."""
    paper: bool = False
    """Use the paper's trial counts and time limits instead of the quick defaults."""
    conditions: tuple[Condition, ...] = ()
    """Extra steering rows for the steering sweeps (window, start-index)."""

    def describe(self) -> dict[str, Any]:
        """The command-line form (run.json's `params`; `from_description` reads it back)."""
        return {"trials": self.trials, "seed_base": self.seed_base, "max_steps": self.max_steps, "paper": self.paper,
                "conditions": [{"label": c.label, "control": c.control} for c in self.conditions]}

    @classmethod
    def from_description(cls, d: dict[str, Any]) -> "Params":
        return cls(trials=d.get("trials"), seed_base=d.get("seed_base"), max_steps=d.get("max_steps"),
                   paper=bool(d.get("paper")), conditions=tuple(Condition(c["label"], c["control"]) for c in d.get("conditions", ())))


def task_limit(task: str) -> int:
    """The task's own episode limit (`Task.max_steps`), the one `tokensteer eval` and the sim use."""
    from tokensteer_sim.tasks import make_task

    return int(make_task(task).max_steps)


class Experiment(ABC):
    """A table or figure of the paper, reproduced in the sim over the services."""

    name: ClassVar[str]
    title: ClassVar[str]
    paper_ref: ClassVar[str]
    cell: ClassVar[str]
    """What one trial count is per ("per window and direction", ...)."""
    default_trials: ClassVar[int]
    paper_trials: ClassVar[int]
    default_seed_base: ClassVar[int]
    tasks: ClassVar[tuple[str, ...]]
    paper_limits: ClassVar[dict[str, int]] = {}
    """Episode limits the paper states (used with `--paper`); the rest keep the task's own."""

    def __init__(self, params: Params = Params()) -> None:
        self.params = params
        self.n = params.trials or (self.paper_trials if params.paper else self.default_trials)
        self.seed_base = self.default_seed_base if params.seed_base is None else params.seed_base

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if getattr(cls, "name", None):
            if cls.name in _REGISTRY:
                raise ValueError(f"experiment {cls.name!r} is registered twice")
            _REGISTRY[cls.name] = cls

    def limit(self, task: str) -> int:
        """Episode limit for `task`: --max-steps, else the paper's (with --paper), else the task's own."""
        if self.params.max_steps:
            return self.params.max_steps
        if self.params.paper and task in self.paper_limits:
            return self.paper_limits[task]
        return task_limit(task)

    @abstractmethod
    def trials(self) -> list[Trial]:
        """Every trial, in the order they run; keys stable across runs (resume relies on it)."""

    @abstractmethod
    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        """This experiment's section of report.md (markdown); figures and their CSVs go into `out`."""

    def protocol(self) -> dict[str, Any]:
        """What else shapes this experiment's trials (the user's script, speed, population ...)."""
        return {}

    def setting(self) -> dict[str, Any]:
        """Everything that decides a trial (run.json; a resume must agree with it, `trials_per_cell` aside)."""
        return {"trials_per_cell": self.n, "cell": self.cell, "seed_base": self.seed_base,
                "max_steps": {t: self.limit(t) for t in self.tasks}, "params": self.params.describe(),
                "protocol": self.protocol()}


def experiment_names() -> list[str]:
    return list(_REGISTRY)


def make_experiment(name: str, params: Params = Params()) -> Experiment:
    try:
        return _REGISTRY[name](params)
    except KeyError:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(_REGISTRY)}, all") from None


# ----- small helpers the reports share ------------------------------------------------------
def fmt(x: float | None, digits: int = 2, pct: bool = False) -> str:
    """A plain number (the paper's, say); – for none."""
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    return f"{100 * x:.1f} %" if pct else f"{x:.{digits}f}"


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def by(records: list[dict[str, Any]], *tags: str) -> dict[tuple, list[dict[str, Any]]]:
    """Records grouped by the values of `tags`, in first-seen order."""
    out: dict[tuple, list[dict[str, Any]]] = {}
    for r in records:
        out.setdefault(tuple(r["tags"].get(t) for t in tags), []).append(r)
    return out


def pair(a: list[dict[str, Any]], b: list[dict[str, Any]], *fields: str) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """Records of two conditions matched on `fields` (record keys, else tags): the paired design's
    pairs (same seed, same direction ...), in `a`'s order; unmatched records are left out."""
    def key(r: dict[str, Any]) -> tuple:
        return tuple(r[f] if f in r else r["tags"].get(f) for f in fields)

    index = {key(r): r for r in b}
    return [(r, index[key(r)]) for r in a if key(r) in index]


@dataclass
class Figure:
    """A matplotlib figure saved as PNG next to the report, with the numbers it plots as a CSV of
    the same name (`data`)."""

    path: Path
    caption: str = ""

    def __enter__(self) -> Any:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self._plt = plt
        return plt

    def __exit__(self, *exc: object) -> None:
        plt = self._plt
        if exc[0] is None:
            plt.tight_layout()
            plt.savefig(self.path, dpi=110)
        plt.close("all")

    @property
    def csv(self) -> Path:
        return self.path.with_suffix(".csv")

    def data(self, header: list[str], rows: list[list[Any]]) -> None:
        """Write the figure's numbers (NaN stays NaN) to `<figure>.csv`."""
        write_csv(self.csv, header, rows)

    def markdown(self) -> str:
        data = f" Data: `{self.csv.name}`." if self.csv.is_file() else ""
        return f"![{self.caption}]({self.path.name})\n\n*{self.caption}*{data}"


def write_csv(path: Path, header: list[str], rows: list[list[Any]]) -> None:
    """A CSV of a figure's numbers (or one panel's); NaN and None are written as they are."""
    import csv

    with path.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(header)
        out.writerows(rows)


def error_bars(ax: Any, xs: list[float], estimates: list[Any], label: str, fmt_: str = "o-", **kw: Any) -> None:
    """Plot estimates with their 95 % intervals as error bars (an estimate without one: a bare point)."""
    v = np.array([e.value for e in estimates], dtype=float)
    lo = np.array([e.low for e in estimates], dtype=float)
    hi = np.array([e.high for e in estimates], dtype=float)
    yerr = np.vstack([np.where(np.isfinite(lo), v - lo, 0.0), np.where(np.isfinite(hi), hi - v, 0.0)])
    ax.errorbar(xs, v, yerr=yerr, fmt=fmt_, capsize=3, label=label, **kw)
