"""The `tokensteer` command for the person at the keyboard."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
import uuid
from pathlib import Path
from typing import Annotated, Optional

import typer

from .definitions import load_definitions
from .launcher import Launcher, LaunchError, RunState, state_dir
from .status import collect_status, format_status

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Token Steering: steer a pi0-FAST policy with your intent.")


def _state_file() -> Path:
    return state_dir() / "up.json"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@app.command()
def up(
    namespace: Annotated[Optional[str], typer.Option(help="Deployment namespace (default: a fresh one per run).")] = None,
    port: Annotated[int, typer.Option(help="Router port on 127.0.0.1 (0: any free port).")] = 0,
    only: Annotated[Optional[str], typer.Option(help="Comma-separated services to start (default: all).")] = None,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for every service to be alive.")] = 30.0,
) -> None:
    """Start every service as a local process and supervise them until Ctrl-C or `tokensteer down`."""
    definitions = load_definitions()
    if only:
        wanted = [s.strip() for s in only.split(",") if s.strip()]
        unknown = sorted(set(wanted) - {d.name for d in definitions})
        if unknown:
            raise typer.BadParameter(f"unknown services {unknown}; known: {[d.name for d in definitions]}")
        definitions = [d for d in definitions if d.name in wanted]
    if _state_file().exists() and _pid_alive(RunState.load(_state_file()).launcher_pid):
        typer.echo(f"a deployment is already up (state in {_state_file()}); run `tokensteer down` first", err=True)
        raise typer.Exit(2)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    report = lambda line: typer.echo(f"[tokensteer] {line}")  # noqa: E731
    launcher = Launcher(definitions, namespace=namespace or f"ts-{uuid.uuid4().hex[:8]}",
                        router_listen=f"tcp/127.0.0.1:{port}", startup_timeout_s=timeout, report=report)
    code = 0
    try:
        launcher.start().save(_state_file())
        report("up; Ctrl-C or `tokensteer down` stops everything")
        launcher.supervise(stop)
    except LaunchError as exc:
        report(f"launch failed: {exc}")
        code = 1
    finally:
        codes = launcher.stop()
        _state_file().unlink(missing_ok=True)
        report("down: " + ", ".join(f"{n}={c}" for n, c in codes.items()))
    raise typer.Exit(code)


@app.command()
def down(timeout: Annotated[float, typer.Option(help="Seconds to wait for a clean stop.")] = 20.0) -> None:
    """Stop the deployment started by `tokensteer up`; nothing is left running."""
    if not _state_file().exists():
        typer.echo("nothing is up")
        return
    state = RunState.load(_state_file())
    if _pid_alive(state.launcher_pid):
        os.kill(state.launcher_pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        while _pid_alive(state.launcher_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
    leftovers = [n for n, pid in state.pids.items() if _pid_alive(pid)]
    for name in leftovers:
        os.kill(state.pids[name], signal.SIGKILL)
        typer.echo(f"{name}: still running after the launcher stopped, killed")
    _state_file().unlink(missing_ok=True)
    typer.echo(f"down (namespace {state.namespace})")


@app.command()
def status(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON rows.")] = False,
    connect: Annotated[Optional[str], typer.Option(help="Router endpoint (default: the one `up` started).")] = None,
    namespace: Annotated[Optional[str], typer.Option(help="Namespace (default: the one `up` started).")] = None,
) -> None:
    """List live services with their heartbeat counters (in, out, rejected, ...)."""
    if connect is None or namespace is None:
        if not _state_file().exists():
            typer.echo("nothing is up (or pass --connect and --namespace)", err=True)
            raise typer.Exit(1)
        state = RunState.load(_state_file())
        connect, namespace = connect or state.router[0], namespace or state.namespace
    rows = collect_status([connect], namespace)
    typer.echo(json.dumps(rows) if as_json else format_status(rows))


@app.command()
def router(listen: Annotated[str, typer.Option(help="Endpoint to listen on.")] = "tcp/127.0.0.1:7447") -> None:
    """Run a Zenoh router (for multi-machine setups without the eclipse/zenoh image)."""
    from .router import run_router

    raise typer.Exit(run_router([listen]))
