"""The keyboard plugin in a real terminal: the intent service runs in a tmux pane, keys go in with
`tmux send-keys`, DirectionIntents come out on Zenoh, and the terminal is restored afterwards."""

from __future__ import annotations

import json
import shlex
import shutil
import subprocess
import time

import pytest

from tokensteer_proto import codec
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DirectionIntent
from tokensteer_proto.testing import service_env, wait_alive, wait_heard

pytest.importorskip("tokensteer_plugin_keyboard")
pytestmark = [pytest.mark.e2e, pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")]


def _env_lines(env: dict[str, str]) -> str:
    keep = {k: v for k, v in env.items() if k.startswith(("TOKENSTEER_", "PYTHON", "PATH", "VIRTUAL_ENV", "OMP_", "HOME", "LANG"))}
    return "\n".join(f"export {k}={shlex.quote(v)}" for k, v in keep.items())


def test_keys_in_a_tmux_pane_steer_and_the_terminal_is_restored(router, namespace, client, tmp_path):
    import sys

    keys = Keys(namespace)
    env = service_env(router, namespace, "intent-kb", TOKENSTEER_INTENT_PLUGINS="keyboard",
                      TOKENSTEER_PLUGIN_OPTIONS=json.dumps({"keyboard": {"first_hold_s": 0.5, "repeat_hold_s": 0.15}}),
                      TOKENSTEER_OUTPUT__IDLE_RATE_HZ="0")
    script = tmp_path / "pane.sh"
    script.write_text(f"""{_env_lines(env)}
trap 'true' INT
stty -a > {tmp_path}/before.txt
{shlex.quote(sys.executable)} -m tokensteer_intent 2> {tmp_path}/service.log
echo $? > {tmp_path}/exit.txt
stty -a > {tmp_path}/after.txt
sleep 30
""")
    sock = f"ts-{namespace}"
    tmux = lambda *args: subprocess.run(["tmux", "-L", sock, *args], check=True, capture_output=True)  # noqa: E731
    got: list[tuple[float, DirectionIntent]] = []
    sub = client.declare_subscriber(keys.intent_direction, lambda s: got.append(
        (time.time(), codec.decode(s.payload.to_bytes(), DirectionIntent))))
    tmux("new-session", "-d", "-s", "kb", "-x", "100", "-y", "30", f"sh {script}")
    try:
        wait_alive(client, keys.alive("intent"), 60)
        wait_heard(client, keys, "intent")  # its messages reach this session's subscription

        def held(key: str, presses: int) -> None:  # a held key: first press, then auto-repeat
            for _ in range(presses):
                tmux("send-keys", "-t", "kb", key)
                time.sleep(0.03)

        def seen(direction, timeout=3.0) -> float:
            deadline = time.time() + timeout
            while time.time() < deadline:
                for t, m in list(got):
                    if (m.direction if m.active else None) == direction and t >= mark:
                        return t
                time.sleep(0.02)
            raise AssertionError(f"no {direction or 'release'} after mark; got {[(m.active, m.direction) for _, m in got]}")

        mark = time.time()
        held("d", 12)
        seen("right")
        t_last = time.time()
        mark = t_last
        released_at = seen(None)                 # repeats stopped -> released (no key-up in a terminal)
        assert released_at - t_last < 0.6
        for key, direction in [("Up", "forward"), ("Left", "left"), ("s", "back"), ("r", "up"), ("f", "down")]:
            mark = time.time()
            tmux("send-keys", "-t", "kb", key)
            seen(direction)
        mark = time.time()
        tmux("send-keys", "-t", "kb", "Space")    # space releases at once
        assert seen(None, timeout=1.0) - mark < 0.3
        tmux("send-keys", "-t", "kb", "C-c")     # quit: the service stops cleanly
        deadline = time.time() + 30
        while not (tmp_path / "after.txt").exists() and time.time() < deadline:
            time.sleep(0.1)
        log = (tmp_path / "service.log").read_text()
        pane = subprocess.run(["tmux", "-L", sock, "capture-pane", "-p", "-t", "kb"], capture_output=True, text=True).stdout
        assert (tmp_path / "after.txt").exists(), f"service did not stop after Ctrl-C\n{pane}\n{log[-3000:]}"
        assert (tmp_path / "exit.txt").read_text().strip() == "0", log[-2000:]
        before, after = (tmp_path / "before.txt").read_text(), (tmp_path / "after.txt").read_text()
        assert " icanon" in before and " echo" in before
        assert after == before                    # the terminal is exactly as it was
    finally:
        sub.undeclare()
        subprocess.run(["tmux", "-L", sock, "kill-server"], capture_output=True)
