"""`tokensteer steer` as a person uses it: in a real terminal (tmux), keys typed with send-keys,
the status line read off the screen. A held arrow key steers chunks and moves the arm that way;
`q` ends the session with a summary and leaves no process behind (services, router, view, rerun)."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tokensteer_proto import codec
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DecodeTrace, RobotState
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import free_port

pytestmark = [pytest.mark.e2e, pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux"), pytest.mark.timeout(1800)]
REPO = Path(__file__).resolve().parents[1]
# Deadlines, not durations: on a loaded 2-core box the services take minutes to come up and a decode
# can take a second, so the key is held until the arm has been seen steered (or HOLD_S has passed).
STARTUP_S, HOLD_S = 600, 180


def _descendants(pid: int) -> set[int]:
    """Every live process below `pid` (from /proc)."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parents[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return not Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"


def test_steer_in_a_terminal(tmp_path):
    state_dir, out = tmp_path / "state", tmp_path / "out"
    env = {"TOKENSTEER_STATE_DIR": str(state_dir), "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "PATH": os.environ["PATH"], "HOME": os.environ.get("HOME", "/root"), "LANG": "C.UTF-8", "TERM": "xterm",
           # the services inherit these: a decode on a starved CPU can take a second, past the sim's 0.5 s chunk
           # deadline (the arm would hold, correctly, and never move steered) and the policy's 0.3 s queue wait
           "TOKENSTEER_CHUNK_TIMEOUT_S": "3.0", "TOKENSTEER_INFER_MAX_WAIT_S": "2.0"}
    command = [sys.executable, "-m", "tokensteer", "steer", "--out", str(out), "--viewer", "web", "--max-steps", "20000", "--timeout", str(STARTUP_S),
               "--grpc-port", str(free_port()), "--web-port", str(free_port())]
    script = tmp_path / "pane.sh"
    script.write_text("\n".join(f"export {k}={shlex.quote(v)}" for k, v in env.items()) + f"""
cd {shlex.quote(str(REPO))}
stty -a > {tmp_path}/before.txt
{shlex.join(command)} 2> {tmp_path}/stderr.txt
echo $? > {tmp_path}/exit.txt
stty -a > {tmp_path}/after.txt
sleep 60
""")
    sock = f"steer-{os.getpid()}-{int(time.time())}"
    tmux = lambda *a: subprocess.run(["tmux", "-L", sock, *a], check=True, capture_output=True, text=True).stdout  # noqa: E731
    screen = lambda: tmux("capture-pane", "-p", "-J", "-t", "steer", "-S", "-200")  # noqa: E731
    tmux("new-session", "-d", "-s", "steer", "-x", "220", "-y", "50", f"sh {script}")
    try:
        deadline = time.monotonic() + STARTUP_S + 120
        while "episode 1:" not in screen():
            assert time.monotonic() < deadline and not (tmp_path / "exit.txt").exists(), \
                screen() + (tmp_path / "stderr.txt").read_text()[-3000:]
            time.sleep(0.5)
        state = json.loads((state_dir / "up.json").read_text())
        launcher_pid = state["launcher_pid"]
        keys = Keys(state["namespace"])
        states: list[RobotState] = []
        traces: list[DecodeTrace] = []
        with zenoh.open(ZenohSettings(mode="client", connect=state["router"]).to_config()) as z:
            subs = [z.declare_subscriber(keys.robot_state, lambda s: states.append(codec.decode(s.payload.to_bytes(), RobotState))),
                    z.declare_subscriber(keys.policy_trace, lambda s: traces.append(codec.decode(s.payload.to_bytes(), DecodeTrace)))]
            deadline = time.monotonic() + 60
            while not states:  # our subscriptions are in place and the episode runs
                assert time.monotonic() < deadline, screen()
                time.sleep(0.1)
            processes = _descendants(launcher_pid) | {launcher_pid}
            assert len(processes) >= 7, processes  # router, 4 services, the view and its rerun
            lines_seen = []
            held_from = time.time()

            def steered_forward() -> bool:
                """Chunks steered, executed actions steered forward, and the tool gone +x (as asserted below)."""
                now = time.time()
                if sum(held_from <= t.stamp <= now and t.forced.sum() > 0 for t in list(traces)) < 3:
                    return False
                if sum(s.steered for s in list(states)) < 8:
                    return False
                before = [s for s in list(states) if s.stamp < held_from] or list(states)[:1]
                moved = list(states)[-1].ee_position - before[-1].ee_position
                return moved[0] > 0.05 and moved[0] > 2 * abs(moved[1])

            # The terminal's auto-repeat: a key every 35 ms through one tmux control-mode client, on its own
            # thread. A gap over the keyboard plugin's 0.15 s repeat hold is a release (a process spawned
            # per key, or reading the screen in between, makes such gaps on a loaded box).
            control = subprocess.Popen(["tmux", "-L", sock, "-C", "attach-session", "-f", "ignore-size,no-output", "-t", "steer"],
                                       stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True)
            releasing = threading.Event()

            def hold_up() -> None:
                while not releasing.is_set():
                    control.stdin.write("send-keys -t steer Up\n")
                    control.stdin.flush()
                    time.sleep(0.035)

            holder = threading.Thread(target=hold_up, daemon=True)
            holder.start()
            try:
                while not steered_forward() and time.time() - held_from < HOLD_S:
                    lines_seen.append(screen().rstrip().splitlines()[-1])
                    time.sleep(0.2)
                lines_seen.append(screen().rstrip().splitlines()[-1])
            finally:
                releasing.set()
                holder.join(timeout=10)
                control.stdin.close()
                control.wait(timeout=10)
            held_to = time.time()
            deadline = time.monotonic() + 60
            while "intent none" not in (released_line := screen().rstrip().splitlines()[-1]):  # the repeats stopped
                assert time.monotonic() < deadline, released_line
                time.sleep(0.2)
            for s in subs:
                s.undeclare()
        status = [l for l in lines_seen if l.startswith("ep 1")]
        assert any("intent forward 0.50 m/s" in l for l in status), status[-5:]
        assert any("(steered)" in l for l in status), status[-5:]
        assert re.search(r"chunk tokens forced/decoded [1-9]\d*/\d+", " ".join(status)), status[-5:]

        # steered chunks while the key was held, and the arm went forward (+x) while steered
        steered_traces = [t for t in traces if held_from <= t.stamp <= held_to + 0.5 and t.forced.sum() > 0]
        assert len(steered_traces) >= 3, [(t.stamp - held_from, int(t.forced.sum())) for t in traces]
        steps = [s for s in states if s.steered]
        assert len(steps) >= 8 and all(s.direction == "forward" for s in steps)
        before = [s for s in states if s.stamp < held_from]
        during = [s for s in states if held_from <= s.stamp <= held_to + 0.5]
        moved = during[-1].ee_position - (before[-1] if before else during[0]).ee_position
        assert moved[0] > 0.05 and moved[0] > 2 * abs(moved[1]), moved

        tmux("send-keys", "-t", "steer", "q")
        deadline = time.monotonic() + 180
        while not (tmp_path / "after.txt").exists():
            assert time.monotonic() < deadline, screen()
            time.sleep(0.2)
        text = screen()
        assert (tmp_path / "exit.txt").read_text().strip() == "0", text + (tmp_path / "stderr.txt").read_text()[-3000:]
        assert "session: 1 episode(s) of block_bowl" in text and "chunks steered" in text, text
        summary = json.loads((out / "session.json").read_text())
        assert summary["episodes"][0]["steered_chunks"] >= 3 and summary["key_to_steered_action_ms"]["n"] >= 1
        assert list((out / "rrd").glob("*.rrd"))
        deadline = time.monotonic() + 30
        while (left := [p for p in processes if _alive(p)]) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not left, [Path(f"/proc/{p}/cmdline").read_text().replace("\0", " ") for p in left]
        assert (tmp_path / "before.txt").read_text() == (tmp_path / "after.txt").read_text()  # terminal restored
        assert not (state_dir / "up.json").exists()
    finally:
        subprocess.run(["tmux", "-L", sock, "kill-server"], capture_output=True)
