"""`tokensteer up / status / down` with real service processes over a real Zenoh router."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tokensteer.definitions import load_definitions
from tokensteer_proto.settings import ZenohSettings, startup_timeout_s
from tokensteer_proto.testing import wait_until

pytestmark = pytest.mark.e2e  # starts processes over a real Zenoh router (the quick tier skips it)

REPO = Path(__file__).resolve().parents[1]
TOKENSTEER = [sys.executable, "-m", "tokensteer"]
UP_S = startup_timeout_s() + 30
"""How long a test waits for `up` to say it is up: the launcher's own start deadline (it reports a
service that is not alive by then, or one that died, and exits), plus its router and reporting."""


class Up:
    """A `tokensteer up` process whose output is collected line by line."""

    def __init__(self, state_dir: Path, *args: str, compose: Path | None = None, **extra_env: str) -> None:
        env = {**os.environ, "TOKENSTEER_STATE_DIR": str(state_dir), "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", **extra_env}
        if compose is not None:
            env["TOKENSTEER_COMPOSE_FILE"] = str(compose)
        self.env = env
        self.lines: list[str] = []
        self.proc = subprocess.Popen([*TOKENSTEER, "up", *args], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def wait_for(self, pattern: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines:
                if re.search(pattern, line):
                    return line
            if self.proc.poll() is not None and not any(re.search(pattern, l) for l in self.lines):
                break
            time.sleep(0.05)
        raise AssertionError(f"{pattern!r} not seen; output:\n" + "\n".join(self.lines))

    def cli(self, *args: str) -> str:
        return subprocess.run([*TOKENSTEER, *args], cwd=REPO, env=self.env, capture_output=True, text=True, timeout=60, check=True).stdout

    def state(self) -> dict:
        return json.loads((Path(self.env["TOKENSTEER_STATE_DIR"]) / "up.json").read_text())


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped) counts as gone
    return Path(f"/proc/{pid}/stat").exists() and Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


def test_compose_defines_every_service():
    names = [d.name for d in load_definitions(REPO / "compose.yaml")]
    assert names == ["kinematics", "intent", "policy", "sim"]


def test_compose_file_validates(tmp_path):
    """`docker-compose config` parses and validates the files without a Docker engine (the secured
    overlay against a profile made by `tokensteer secure-init`)."""
    tool = next((t for t in ("docker-compose", "podman-compose") if subprocess.run(["which", t], capture_output=True).returncode == 0), None)
    if tool is None:
        pytest.fail("docker-compose is not installed; `./run test` installs it (Debian package docker-compose)")
    subprocess.run([*TOKENSTEER, "secure-init", str(tmp_path / "secure")], cwd=REPO, check=True, capture_output=True, timeout=60)
    env = {**os.environ, "TOKENSTEER_SECURE_DIR": str(tmp_path / "secure")}
    for files in (["compose.yaml"], ["compose.yaml", "compose.gpu.yaml"], ["compose.yaml", "compose.secure.yaml"],
                  ["compose.yaml", "compose.robots.yaml"]):
        args = [a for f in files for a in ("-f", f)]
        result = subprocess.run([tool, *args, "config"], cwd=REPO, capture_output=True, text=True, env=env)
        assert result.returncode == 0, result.stderr
        if "compose.secure.yaml" in files:
            assert "tls/router:7447" in result.stdout and "/secure/router.json5" in result.stdout
        if "compose.robots.yaml" in files:  # robot 1: the same commands, its own id
            assert result.stdout.count("TOKENSTEER_ROBOT") == 3 and "sim-1:" in result.stdout


@pytest.mark.timeout(UP_S + 150)
def test_up_status_reject_kill_down(tmp_path):
    """All four services come up as processes, reject garbage, are reported when killed, and go down cleanly."""
    up = Up(tmp_path)  # torch + LeRobot + the embedded policy took 150 s on the loaded 2-core box
    try:
        up.wait_for(r"\] up; ", timeout_s=UP_S)  # printed once the state file is written
        up.wait_for(r"all 4 services alive in", timeout_s=1)
        state = up.state()
        rows = json.loads(up.cli("status", "--json"))
        assert sorted(r["service"] for r in rows) == ["intent", "kinematics", "policy", "sim"]

        # Garbage on every key each service listens on: rejected, counted, service keeps running.
        with zenoh.open(ZenohSettings(mode="client", connect=state["router"]).to_config()) as session:
            for row in rows:
                for key in row["keys"]:
                    session.put(key, b"\xc1not msgpack")
                for key in row["served"]:
                    replies = list(session.get(key, payload=b"\xc1not msgpack", timeout=5.0))
                    assert replies and all(r.err is not None for r in replies), key
            time.sleep(2.5)  # > 2 heartbeats
        after = {r["service"]: r for r in json.loads(up.cli("status", "--json"))}
        assert sorted(after) == ["intent", "kinematics", "policy", "sim"]
        listening = {r["service"] for r in rows if r["keys"] or r["served"]}
        assert {"kinematics", "policy", "sim"} <= listening  # intent only listens to its plugins
        for row in rows:
            expected = len(row["keys"]) + len(row["served"])
            assert after[row["service"]]["counters"].get("rejected", 0) >= expected, after[row["service"]]

        os.kill(state["pids"]["intent"], signal.SIGKILL)
        up.wait_for(r"intent: liveliness lost", timeout_s=15)
        up.wait_for(r"intent: killed by SIGKILL", timeout_s=15)
        assert "intent" not in {r["service"] for r in json.loads(up.cli("status", "--json"))}

        assert "down" in up.cli("down")
        assert up.proc.wait(timeout=30) == 0
        up.wait_for(r"down: ", timeout_s=5)
        for name, pid in state["pids"].items():
            assert not _pid_alive(pid), f"{name} (pid {pid}) outlived `tokensteer down`"
    finally:
        if up.proc.poll() is None:
            up.proc.kill()


def test_a_sim_that_cannot_render_fails_the_launch_with_its_reason(tmp_path):
    """A PyOpenGL platform that contradicts the sim's EGL backend: the sim exits before going alive
    and `up` says why in one line."""
    up = Up(tmp_path, "--only", "sim", PYOPENGL_PLATFORM="osmesa")
    try:
        line = up.wait_for(r"launch failed: ", timeout_s=UP_S)
        assert re.search(r"sim exited with code 3 before it was alive: tokensteer_sim: cannot start: MuJoCo cannot render", line), line
        assert up.proc.wait(timeout=30) == 1
    finally:
        if up.proc.poll() is None:
            up.proc.kill()


def test_a_failed_start_leaves_nothing_running(tmp_path, monkeypatch):
    """Found by the fault suite: a start that timed out left the router and every service running,
    and the test process that caught the LaunchError could not exit."""
    from tokensteer.launcher import Launcher, LaunchError
    from tokensteer_proto.testing import unique_namespace

    monkeypatch.setenv("TOKENSTEER_STATE_DIR", str(tmp_path))
    monkeypatch.chdir(REPO)
    launcher = Launcher(load_definitions(REPO / "tests/support/compose.echo.yaml"), namespace=unique_namespace("failstart"),
                        startup_timeout_s=0.01, report=lambda line: None)
    with pytest.raises(LaunchError, match="not alive after"):
        launcher.start()
    procs = launcher.processes
    assert set(procs) == {"router", "echo"} and all(p.poll() is not None for p in procs.values())
    assert not launcher.connected and launcher.stop() == {"echo": procs["echo"].returncode}


def test_restart_on_request_replaces_one_process_and_keeps_the_router(tmp_path):
    """`tokensteer restart <service>` asks the running launcher (over Zenoh) to restart one process."""
    up = Up(tmp_path, compose=REPO / "tests/support/compose.echo.yaml")
    try:
        up.wait_for(r"\] up; ", timeout_s=UP_S)
        before = up.state()
        out = up.cli("restart", "echo")
        assert re.match(r"echo: restarted, pid \d+, alive in [\d.]+ s", out), out
        after = up.state()
        assert after["pids"]["echo"] != before["pids"]["echo"] and after["pids"]["router"] == before["pids"]["router"]
        assert not _pid_alive(before["pids"]["echo"])
        assert [r["service"] for r in json.loads(up.cli("status", "--json"))] == ["echo"]
        refused = subprocess.run([*TOKENSTEER, "restart", "nosuch"], cwd=REPO, env=up.env, capture_output=True, text=True, timeout=60)
        assert refused.returncode == 1 and "LaunchError: unknown service 'nosuch'" in refused.stderr
        _kill_the_router_and_see_it_back(up, before)
    finally:
        up.proc.send_signal(signal.SIGINT)
        assert up.proc.wait(timeout=30) == 0


def _kill_the_router_and_see_it_back(up: Up, before: dict) -> None:
    """The router killed from outside: the launcher brings it back on the same port, the service reconnects."""
    os.kill(before["pids"]["router"], signal.SIGKILL)
    up.wait_for(r"router: restarted, pid", timeout_s=30)
    assert up.state()["router"] == before["router"]
    wait_until(lambda: [r["service"] for r in json.loads(up.cli("status", "--json"))] == ["echo"], 30,
               "the service never reconnected to the restarted router", interval_s=0.5)


ZENOHD = os.environ.get("TOKENSTEER_ZENOHD") or shutil.which("zenohd")


@pytest.mark.skipif(ZENOHD is None, reason="no zenohd here (not on PyPI: `cargo install zenohd --version <eclipse-zenoh's>`, "
                                           "or TOKENSTEER_ZENOHD=PATH)")
def test_zenohd_as_the_router_is_restarted_on_its_port_and_the_service_reconnects(tmp_path):
    up = Up(tmp_path, "--zenohd", str(ZENOHD), compose=REPO / "tests/support/compose.echo.yaml")
    try:
        up.wait_for(r"router \(zenohd\) listening on tcp/127\.0\.0\.1:\d+", timeout_s=60)
        up.wait_for(r"\] up; ", timeout_s=UP_S)
        before = up.state()
        assert [r["service"] for r in json.loads(up.cli("status", "--json"))] == ["echo"]
        _kill_the_router_and_see_it_back(up, before)
    finally:
        up.proc.send_signal(signal.SIGINT)
        assert up.proc.wait(timeout=30) == 0


def test_two_deployments_at_once_do_not_hear_each_other(tmp_path):
    compose = REPO / "tests/support/compose.echo.yaml"
    a, b = Up(tmp_path / "a", "--namespace", "run-a", compose=compose), Up(tmp_path / "b", "--namespace", "run-b", compose=compose)
    try:
        for up in (a, b):
            up.wait_for(r"\] up; ", timeout_s=UP_S)
        state_a, state_b = a.state(), b.state()
        assert state_a["router"] != state_b["router"]
        # Ask a's router about b's namespace, and b's about a's: nobody is there.
        assert json.loads(a.cli("status", "--json", "--namespace", "run-b", "--connect", state_a["router"][0])) == []
        assert json.loads(b.cli("status", "--json", "--namespace", "run-a", "--connect", state_b["router"][0])) == []
        assert [r["service"] for r in json.loads(a.cli("status", "--json"))] == ["echo"]

        # A frozen service keeps its liveliness (its lease has not run out) but misses heartbeats.
        echo_pid = state_a["pids"]["echo"]
        os.kill(echo_pid, signal.SIGSTOP)
        try:
            a.wait_for(r"echo: no heartbeat for [\d.]+ s", timeout_s=10)
        finally:
            os.kill(echo_pid, signal.SIGCONT)
        a.wait_for(r"echo: heartbeat resumed", timeout_s=10)
        assert not any("echo:" in line for line in b.lines if "heartbeat" in line)
    finally:
        for up in (a, b):
            up.proc.send_signal(signal.SIGINT)
        for up in (a, b):
            assert up.proc.wait(timeout=30) == 0
