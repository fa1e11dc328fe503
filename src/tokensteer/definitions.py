"""Service definitions, read from `compose.yaml` — the one place commands and settings live."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

SERVICE_LABEL = "tokensteer.service"
_VAR = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?::-(?P<default>[^}]*))?\}")


@dataclass(frozen=True)
class ServiceDefinition:
    """How to start one service: its command and environment, as compose has them."""

    name: str
    command: list[str]
    environment: dict[str, str] = field(default_factory=dict)


def default_compose_file() -> Path:
    """`compose.yaml` at the repository root (the launcher's working tree)."""
    return Path(os.environ.get("TOKENSTEER_COMPOSE_FILE", Path(__file__).resolve().parents[2] / "compose.yaml"))


def _interpolate(value: str, env: dict[str, str]) -> str:
    return _VAR.sub(lambda m: env.get(m["name"]) or (m["default"] or ""), value)


def load_definitions(path: Path | None = None, env: dict[str, str] | None = None) -> list[ServiceDefinition]:
    """Every service labelled `tokensteer.service` in the compose file, in file order.

    `${VAR:-default}` is interpolated from `env` (default: os.environ), as compose does.
    """
    env = dict(os.environ) if env is None else env
    doc = yaml.safe_load((path or default_compose_file()).read_text())
    out: list[ServiceDefinition] = []
    for name, spec in (doc.get("services") or {}).items():
        if str((spec.get("labels") or {}).get(SERVICE_LABEL, "")).lower() != "true":
            continue
        command = spec.get("command")
        if not isinstance(command, list) or not all(isinstance(c, str) for c in command):
            raise ValueError(f"compose service {name!r} needs `command` as a list of strings")
        environment = {str(k): _interpolate(str(v), env) for k, v in (spec.get("environment") or {}).items()}
        out.append(ServiceDefinition(name, command, environment))
    if not out:
        raise ValueError(f"no service labelled {SERVICE_LABEL} in {path}")
    return out
