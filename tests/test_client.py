"""tokensteer.client without processes: typed settings -> the services' definitions, refusals, light imports."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from tokensteer.client import (DeploymentSettings, IntentSetup, PolicySetup, Sampling, SimSetup, ViewSetup,
                               default_startup_timeout_s, episode_deadline_s, service_definitions)
from tokensteer.client.environment import policy_model
from tokensteer_policy.policy_dir import PolicyDir, PolicyDirError

REPO = Path(__file__).resolve().parents[1]


def _env(settings: DeploymentSettings) -> dict[str, dict[str, str]]:
    """Per service, the TOKENSTEER_* variables the settings add to compose.yaml's."""
    base = {d.name: d.environment for d in service_definitions(DeploymentSettings())}
    return {d.name: {k: v for k, v in d.environment.items() if base.get(d.name, {}).get(k) != v}
            for d in service_definitions(settings)}


def test_typed_settings_become_exactly_these_service_variables(tmp_path):
    settings = DeploymentSettings(
        intent=IntentSetup(plugins=("scripted",), plugin_options={"scripted": {"script": "1.0 left", "on_episode": True}},
                           magnitude=0.8),
        policy=PolicySetup(window_start=1, window_width=3, execute_steps=4, infer_max_wait_s=2.0,
                           sampling=Sampling("sample", first=2, chunks=1, seed=0)),
        sim=SimSetup(real_time=False, record_root=tmp_path / "rec", interrupt_on_steering=True, camera_size=48, view_hz=0),
        view=ViewSetup(viewer="none", save_dir=tmp_path / "rrd"))
    env = _env(settings)
    assert env["intent"] == {"TOKENSTEER_INTENT_PLUGINS": "scripted", "TOKENSTEER_FILTER__MAGNITUDE": "0.8",
                             "TOKENSTEER_PLUGIN_OPTIONS": json.dumps({"scripted": {"script": "1.0 left", "on_episode": True}})}
    assert env["policy"] == {"TOKENSTEER_WINDOW_START": "1", "TOKENSTEER_WINDOW_WIDTH": "3", "TOKENSTEER_EXECUTE_STEPS": "4",
                             "TOKENSTEER_INFER_MAX_WAIT_S": "2.0", "TOKENSTEER_SAMPLING": "sample",
                             "TOKENSTEER_SAMPLE_FIRST": "2", "TOKENSTEER_SAMPLE_CHUNKS": "1", "TOKENSTEER_SEED": "0"}
    assert env["sim"] == {"TOKENSTEER_RECORD": "true", "TOKENSTEER_RECORD_ROOT": str((tmp_path / "rec").resolve()),
                          "TOKENSTEER_REAL_TIME": "false", "TOKENSTEER_INTERRUPT_ON_STEERING": "true",
                          "TOKENSTEER_WIDTH": "48", "TOKENSTEER_HEIGHT": "48", "TOKENSTEER_VIEW_HZ": "0"}
    assert env["kinematics"] == {}
    assert env["view"]["TOKENSTEER_VIEWER"] == "none" and env["view"]["TOKENSTEER_SAVE_DIR"] == str((tmp_path / "rrd").resolve())
    # nothing set: compose.yaml's definitions as they are, the embedded policy
    assert _env(DeploymentSettings()) == {"kinematics": {}, "intent": {}, "policy": {}, "sim": {}}


def test_a_policy_directory_is_served_as_one_setting_and_runs_as_the_embedded_one():
    embedded = PolicyDir.embedded()
    env = _env(DeploymentSettings(policy=PolicySetup(policy=embedded)))["policy"]
    # built by this project (an architecture override): its chunks run 4 at a time, as the embedded policy's
    assert env == {"TOKENSTEER_BACKEND": "checkpoint", "TOKENSTEER_POLICY_DIR": str(embedded.root.resolve()),
                   "TOKENSTEER_EXECUTE_STEPS": "4"}
    assert "tiny random" in policy_model(PolicySetup(tiny=True))[1]
    assert "embedded policy" in policy_model(PolicySetup())[1]


def test_bad_settings_are_refused_with_the_reason(tmp_path):
    with pytest.raises(PolicyDirError, match="no checkpoint/"):
        PolicySetup(policy=PolicyDir(tmp_path))
    with pytest.raises(ValueError, match="not both"):
        PolicySetup(policy=PolicyDir.embedded(), tiny=True)
    with pytest.raises(ValueError, match="namespace"):
        DeploymentSettings(connect=("tcp/127.0.0.1:7447",))
    with pytest.raises(ValueError, match=r"unknown services \['nosuch'\]; known: \['kinematics', 'intent', 'policy', 'sim'\]"):
        service_definitions(DeploymentSettings(only=("sim", "nosuch")))
    assert [d.name for d in service_definitions(DeploymentSettings(only=("sim",)))] == ["sim"]


def test_one_default_for_each_deadline(monkeypatch):
    monkeypatch.delenv("TOKENSTEER_STARTUP_TIMEOUT_S", raising=False)
    assert default_startup_timeout_s() == 300.0 == DeploymentSettings().startup_deadline_s
    monkeypatch.setenv("TOKENSTEER_STARTUP_TIMEOUT_S", "900")
    assert DeploymentSettings().startup_deadline_s == 900.0
    assert replace(DeploymentSettings(), startup_timeout_s=5.0).startup_deadline_s == 5.0
    assert episode_deadline_s(600) == 720.0


def test_the_command_line_imports_no_service_package():
    """`tokensteer status` and `down` stay light: neither the sim (MuJoCo's GL choice) nor torch."""
    code = ("import sys, tokensteer.cli, tokensteer.client; "
            "print(sorted(m for m in ('tokensteer_sim', 'mujoco', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO, check=True)
    assert out.stdout.strip() == "[]"


def test_each_robot_gets_its_own_sim_intent_and_kinematics_and_one_policy_serves_them():
    from tokensteer.client import DeploymentSettings, SimSetup, service_definitions
    from tokensteer.client.settings import MANY_ROBOTS_BATCH_WINDOW_S

    defs = {d.name: d for d in service_definitions(DeploymentSettings(robots=3, sim=SimSetup(record_root=Path("/tmp/rec"))))}
    assert sorted(defs) == sorted(["policy", "sim", "sim-1", "sim-2", "intent", "intent-1", "intent-2",
                                   "kinematics", "kinematics-1", "kinematics-2"])
    assert "TOKENSTEER_ROBOT" not in defs["sim"].environment and defs["intent-2"].environment["TOKENSTEER_ROBOT"] == "2"
    assert defs["sim-1"].environment["TOKENSTEER_RECORD_ROOT"] == "/tmp/rec/robot-1"  # no two sims write one dataset
    assert defs["policy"].environment["TOKENSTEER_BATCH_WINDOW_S"] == str(MANY_ROBOTS_BATCH_WINDOW_S)
    assert "TOKENSTEER_BATCH_WINDOW_S" not in {d.name: d for d in service_definitions(DeploymentSettings())}["policy"].environment
    assert DeploymentSettings(robots=2, only=("policy", "sim")).instances == ("policy", "sim", "sim-1")
    with pytest.raises(ValueError):
        DeploymentSettings(robots=0)
