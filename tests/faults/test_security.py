"""The secured profile (`tokensteer up --secure`) against peers that should not be there.

The deployment runs over TLS with a login per service and a deny-by-default ACL. A peer without
credentials (or with a wrong password, or over plain TCP) cannot even connect, so it can neither
publish intents or steering nor read anything; a service that is logged in cannot publish on
another service's keys, serve another's queries (to read the observations the sim sends the
policy) or read what it has no use for; only the operator may command the launcher.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tokensteer.secure import OPERATOR, Profile
from tokensteer_proto import codec
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import (
    DirectionIntent, EpisodeCommand, EpisodeEvent, LauncherCommand, RobotState, SteeringTokens,
)
from tokensteer_proto.settings import ZenohSettings, startup_timeout_s
from tokensteer_proto.testing import sample_messages

from .conftest import Measurements

# `slow`: a second, secured deployment (another torch import for its policy: minutes on a loaded
# 2-core box); run with ./run test tests/faults/test_security.py -m slow
pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(startup_timeout_s() + 600)]
REPO = Path(__file__).resolve().parents[2]


class SecureUp:
    """`tokensteer up --secure` as a process, its output collected."""

    def __init__(self, state_dir: Path) -> None:
        self.env = {**os.environ, "TOKENSTEER_STATE_DIR": str(state_dir), "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
                    "TOKENSTEER_COMPOSE_FILE": str(REPO / "compose.yaml")}
        self.state_file = state_dir / "up.json"
        self.lines: list[str] = []
        self.proc = subprocess.Popen([sys.executable, "-m", "tokensteer", "up", "--secure"], cwd=REPO,
                                     env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        threading.Thread(target=lambda: [self.lines.append(line.rstrip()) for line in self.proc.stdout], daemon=True).start()

    def wait_up(self) -> dict:
        timeout_s = startup_timeout_s() + 60
        deadline = time.monotonic() + timeout_s
        while not any("] up; " in line for line in self.lines):
            assert time.monotonic() < deadline and self.proc.poll() is None, "\n".join(self.lines)
            time.sleep(0.1)
        return json.loads(self.state_file.read_text())

    def cli(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "tokensteer", *args], cwd=REPO, env=self.env, capture_output=True,
                              text=True, timeout=120)


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    up = SecureUp(tmp_path_factory.mktemp("secure-state"))
    try:
        state = up.wait_up()
        yield up, state, Profile.load(Path(state["secure_dir"]))
    finally:
        up.proc.send_signal(signal.SIGINT)
        up.proc.wait(timeout=60)


def _cannot_connect(settings: ZenohSettings) -> str:
    try:
        zenoh.open(settings.to_config()).close()
    except zenoh.ZError as exc:
        return str(exc)
    raise AssertionError(f"a session connected with {settings}")


def test_a_peer_without_credentials_cannot_connect(secured, measured: Measurements) -> None:
    up, state, profile = secured
    router = state["router"]
    assert all(e.startswith("tls/127.0.0.1:") for e in router)
    tcp = [e.replace("tls/", "tcp/") for e in router]
    refusals = {
        "no login": _cannot_connect(ZenohSettings(mode="client", connect=router, tls_root_ca=profile.ca)),
        "wrong password": _cannot_connect(ZenohSettings(mode="client", connect=router, usrpwd_user="policy",
                                                        usrpwd_password="guess", tls_root_ca=profile.ca)),
        "plain tcp": _cannot_connect(ZenohSettings(mode="client", connect=tcp, usrpwd_user="policy",
                                                   usrpwd_password=profile.passwords["policy"])),
        "no CA (untrusted)": _cannot_connect(ZenohSettings(mode="client", connect=router, usrpwd_user="policy",
                                                           usrpwd_password=profile.passwords["policy"])),
    }
    assert all("Unable to connect" in text for text in refusals.values()), refusals
    rows = json.loads(up.cli("status", "--json").stdout)  # the operator's tools log in with the operator's password
    assert sorted(r["service"] for r in rows) == ["intent", "kinematics", "policy", "sim"]
    assert oct(profile.users_file.stat().st_mode & 0o777) == "0o600" and oct(profile.directory.stat().st_mode & 0o777) == "0o700"
    measured.add("peer without credentials / wrong password / plain TCP / untrusted CA", "cannot connect",
                 refused=len(refusals), connected=0)


def test_a_service_cannot_use_another_services_keys(secured, measured: Measurements) -> None:
    up, state, profile = secured
    keys = Keys(state["namespace"])
    router = state["router"]
    sessions = {u: zenoh.open(profile.client_settings(u, router).to_config()) for u in ("operator", "sim", "kinematics", "policy", "intent")}
    seen: dict[str, list] = {"steering": [], "intent": [], "state": [], "events": []}

    def watch(name: str, model):
        def on(sample: zenoh.Sample) -> None:
            seen[name].append(codec.decode(sample.payload.to_bytes(), model))
        return on

    op = sessions[OPERATOR]
    subs = [op.declare_subscriber(keys.steering_tokens, watch("steering", SteeringTokens)),
            op.declare_subscriber(keys.intent_direction, watch("intent", DirectionIntent)),
            op.declare_subscriber(keys.robot_state, watch("state", RobotState)),
            op.declare_subscriber(keys.sim_events, watch("events", EpisodeEvent))]
    # forbidden: reading what one has no use for, and impersonating the policy to read observations
    stolen: list[str] = []
    snoop = sessions["policy"].declare_subscriber(keys.robot_state, lambda s: stolen.append("robot_state"))
    snoop2 = sessions["intent"].declare_subscriber(keys.steering_tokens, lambda s: stolen.append("steering"))
    impostor = sessions["kinematics"].declare_queryable(keys.policy_infer, lambda q: (stolen.append("observation"), q.drop()))
    time.sleep(1.0)
    samples = {type(m).__name__: m for m in sample_messages(sender="forger")}
    forged = [("sim", keys.steering_tokens, samples["SteeringTokens"]), ("policy", keys.steering_tokens, samples["SteeringTokens"]),
              ("sim", keys.intent_direction, samples["DirectionIntent"]), ("kinematics", keys.intent_direction, samples["DirectionIntent"]),
              ("kinematics", keys.robot_state, samples["RobotState"]), ("policy", keys.sim_events, samples["EpisodeEvent"])]
    for user, key, msg in forged:
        for _ in range(20):
            sessions[user].put(key, codec.encode(msg))
    # forbidden: a service commanding the launcher or the sim
    restart = codec.encode(LauncherCommand.now("forger", 1, action="restart", service="policy"))
    launcher_replies = [r for r in sessions["sim"].get(keys.launcher, payload=restart, timeout=3.0)]
    start = codec.encode(EpisodeCommand.now("forger", 1, action="start", task="block_bowl", max_steps=30))
    sim_replies = [r for r in sessions["kinematics"].get(keys.sim_episode, payload=start, timeout=3.0)]
    # allowed: the operator starts an episode; the sim asks the real policy for chunks
    replies = list(op.get(keys.sim_episode, payload=start, timeout=60.0))
    assert replies and replies[0].ok is not None, replies[0].err.payload.to_string() if replies else "no reply"
    started = codec.decode(replies[0].ok.payload.to_bytes(), EpisodeEvent)
    deadline = time.monotonic() + 90
    while not any(e.episode_id == started.episode_id and e.kind == "timeout" for e in seen["events"]) and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    for s in subs + [snoop, snoop2, impostor]:
        s.undeclare()
    for s in sessions.values():
        s.close()
    senders = {m.sender for ms in seen.values() for m in ms}
    assert "forger" not in senders, senders
    states = [m for m in seen["state"] if m.episode_id == started.episode_id]
    assert len(states) >= 30 and {m.sender for m in seen["state"]} == {"sim.sim"}  # the real sim ran the episode
    assert not stolen, stolen
    assert not launcher_replies and not sim_replies  # denied queries reach nobody: no answer at all
    measured.add("logged-in services on each other's keys", "forged puts, snooping and impostor queryables denied",
                 forged_puts=len(forged) * 20, delivered=0, snooped=len(stolen), launcher_or_sim_commands_answered=0,
                 legit_states=len(states))


def test_multicast_scouting_is_off_everywhere(secured) -> None:
    up, state, profile = secured
    configs = [ZenohSettings().to_config(), profile.client_settings("sim", state["router"]).to_config()]
    assert all(json.loads(c.get_json("scouting/multicast/enabled")) is False for c in configs)
    assert json.loads((profile.directory / "router.json5").read_text())["scouting"]["multicast"]["enabled"] is False
