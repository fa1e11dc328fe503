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
    paper: bool = False
    """Use the paper's trial counts and time limits instead of the quick defaults."""
    conditions: tuple[Condition, ...] = ()
    """Extra steering rows for the steering sweeps (window, start-index)."""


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
    default_max_steps: ClassVar[int]

    def __init__(self, params: Params = Params()) -> None:
        self.params = params
        self.n = params.trials or (self.paper_trials if params.paper else self.default_trials)
        self.seed_base = self.default_seed_base if params.seed_base is None else params.seed_base
        self.max_steps = params.max_steps or self.default_max_steps

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if getattr(cls, "name", None):
            if cls.name in _REGISTRY:
                raise ValueError(f"experiment {cls.name!r} is registered twice")
            _REGISTRY[cls.name] = cls

    @abstractmethod
    def trials(self) -> list[Trial]:
        """Every trial, in the order they run; keys stable across runs (resume relies on it)."""

    @abstractmethod
    def report(self, records: list[dict[str, Any]], out: Path) -> str:
        """This experiment's section of report.md (markdown); figures go into `out`."""

    def setting(self) -> dict[str, Any]:
        return {"trials_per_cell": self.n, "cell": self.cell, "seed_base": self.seed_base, "max_steps": self.max_steps}


def experiment_names() -> list[str]:
    return list(_REGISTRY)


def make_experiment(name: str, params: Params = Params()) -> Experiment:
    try:
        return _REGISTRY[name](params)
    except KeyError:
        raise ValueError(f"unknown experiment {name!r}; known: {', '.join(_REGISTRY)}, all") from None


# ----- small helpers the reports share ------------------------------------------------------
def rate(values: list[bool]) -> float | None:
    return float(np.mean(values)) if values else None


def fmt(x: float | None, digits: int = 2, pct: bool = False) -> str:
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


@dataclass
class Figure:
    """A matplotlib figure saved as PNG next to the report."""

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

    def markdown(self) -> str:
        return f"![{self.caption}]({self.path.name})\n\n*{self.caption}*"
