"""Helpers for tests and examples: one valid message of every type, isolated Zenoh settings.

Tests bind loopback only and get a fresh namespace each, so concurrent runs never hear each other.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
import uuid
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from .messages import (
    ActionChunk,
    DecodeTrace,
    DirectionIntent,
    EpisodeCommand,
    EpisodeEvent,
    LauncherCommand,
    LauncherEvent,
    Message,
    NormStats,
    Observation,
    PolicySpec,
    RawIntentSample,
    RobotState,
    CameraFrames,
    SceneState,
    ServiceHealth,
    SimTime,
    SteeringRelease,
    SteeringControl,
    SteeringRule,
    SteeringTokens,
    UserGoal,
)
from .settings import ServiceSettings, ZenohSettings, startup_timeout_s

T = TypeVar("T")


def unique_namespace(prefix: str = "test") -> str:
    """A namespace no other run uses."""
    return f"{prefix}-{uuid.uuid4().hex[:10]}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def peer_settings(namespace: str, instance: str, *, listen: bool = True, connect: list[str] | None = None) -> ServiceSettings:
    """Settings for a loopback peer in `namespace` (listening on a free port if `listen`)."""
    return ServiceSettings(
        namespace=namespace,
        instance=instance,
        zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"] if listen else [], connect=connect or []),
    )


def sample_messages(sender: str = "test", seed: int = 0) -> list[Message]:
    """One valid, non-trivial instance of every message type."""
    rng = np.random.default_rng(seed)
    now = time.time()
    head = lambda i: {"stamp": now, "seq": i, "sender": sender}  # noqa: E731
    img = lambda: rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)  # noqa: E731
    chunk = rng.uniform(-1, 1, (10, 8))
    return [
        RawIntentSample(**head(1), source="replay", kind="continuous", velocity=rng.normal(size=2), frame="screen", source_stamp=now),
        RawIntentSample(**head(2), source="keyboard", kind="discrete", direction="left", confidence=0.9, source_stamp=now),
        DirectionIntent(**head(3), active=True, source="keyboard", direction="up", vector=np.array([0.0, 0.0, 1.0]), magnitude=0.5, confidence=1.0),
        DirectionIntent(**head(4), active=False, source="keyboard"),
        SteeringTokens(
            **head(5), ids=np.array([300, 12, 999], dtype=np.int64), chunk=chunk, direction="left",
            vector=np.array([0.0, 1.0, 0.0]), magnitude=1.0, speed_scale=0.8, q=rng.normal(size=7),
            horizon=10, spec_version="spec-1", episode_id="ep-1", expires=now + 0.5,
        ),
        RobotState(
            **head(6), episode_id="ep-1", step=3, joint_position=rng.normal(size=7), joint_velocity=rng.normal(size=7),
            gripper_position=0.5, ee_position=rng.normal(size=3), ee_quat=np.array([1.0, 0, 0, 0]), progress=0.25,
            steered=True, direction="left",
        ),
        Observation(
            **head(7), episode_id="ep-1", step=3, exterior_image=img(), wrist_image=img(),
            joint_position=rng.normal(size=7), gripper_position=1.0, instruction="pick up the block and place it in the bowl",
        ),
        ActionChunk(**head(8), episode_id="ep-1", step=3, valid=True, actions=chunk, steered=True, window_start=0, window_width=2, direction="left", spec_version="spec-1", decode_ms=41.5),
        ActionChunk(**head(9), episode_id="ep-1", step=11, valid=False, reason="decoded 72 of 80 coefficients", spec_version="spec-1"),
        PolicySpec(
            **head(10), spec_version="spec-1", horizon=10, action_dim=8, normalization="quantile",
            stats=NormStats(q01=-np.ones(8), q99=np.ones(8)), tokenizer_files={"processor_config.json": b"{}", "tokenizer.json": b"{}"},
            prompt_format="Task: {prompt}, State: {state};\n", image_size=(224, 224), execute_steps=8,
        ),
        DecodeTrace(
            **head(11), episode_id="ep-1", step=3, ids=np.array([5, 6, 7], dtype=np.int64), forced=np.array([True, True, False]),
            entropy_action=np.array([0.0, 0.0, 1.2]), entropy_full=np.array([0.0, 0.0, 1.5]), masked_mass=np.array([0.0, 0.0, 0.01]),
            window_start=0, window_width=2, rule=SteeringRule(kind="soft", beta=2.0), valid=True, spec_version="spec-1",
            prefill_ms=10.0, per_token_ms=1.0, total_ms=20.0,
        ),
        SteeringControl(**head(12), enabled=True, window_start=1, window_width=4, rule=SteeringRule(kind="adaptive", tau=0.5)),
        EpisodeCommand(**head(13), action="start", task="block_bowl", seed=7, instruction="pick up the block and place it in the bowl"),
        EpisodeEvent(**head(14), episode_id="ep-1", kind="success", task="block_bowl", seed=7, step=120, detail={"picked": "left", "path_efficiency": 0.71}),
        SteeringRelease(**head(16), episode_id="ep-1", reason="released"),
        SceneState(
            **head(17), episode_id="ep-1", step=3, task="block_bowl", names=["block_red", "bowl"], kinds=["box", "cylinder"],
            sizes=np.array([[0.02, 0.02, 0.02], [0.07, 0.004, 0.0]]), positions=rng.normal(size=(2, 3)),
            quats=np.array([[1.0, 0, 0, 0], [0.0, 1.0, 0, 0]]), colors=np.array([[0.8, 0.1, 0.1, 1.0], [0.1, 0.1, 0.4, 1.0]]),
            links=rng.normal(size=(9, 3)),
        ),
        CameraFrames(**head(18), episode_id="ep-1", step=3, exterior_image=img(), wrist_image=img()),
        SimTime(**head(19), time=12.4, step=6, episode_id="ep-1"),
        UserGoal(**head(20), episode_id="ep-1", step=6, goal=np.array([0.5, 0.1, 0.2]), reason="heading to a wrong object"),
        EpisodeCommand(**head(21), action="start", task="block_bowl", seed=8, detail={"user": "script", "script": "1 left"}),
        ServiceHealth(**head(15), service="sim", instance="sim-0", state="ok", uptime_s=3.5, counters={"in": 4, "rejected": 1}, listen=["tcp/127.0.0.1:7447"], keys=["a/b"], served=["a/c"]),
        LauncherCommand(**head(16), action="restart", service="policy"),
        LauncherEvent(**head(17), service="policy", kind="restarted", pid=4242, seconds=7.5),
    ]


def service_env(router: list[str], namespace: str, instance: str, **extra: str) -> dict[str, str]:
    """Environment that makes a service process join `router` (client mode) in `namespace`."""
    import json
    import os

    return {
        **os.environ,
        "TOKENSTEER_NAMESPACE": namespace,
        "TOKENSTEER_INSTANCE": instance,
        "TOKENSTEER_ZENOH__MODE": "client",
        "TOKENSTEER_ZENOH__CONNECT": json.dumps(router),
        "PYTHONUNBUFFERED": "1",
        "OMP_NUM_THREADS": "1",
        **extra,
    }


LAG_S = float(os.environ.get("TOKENSTEER_TEST_LAG_S", 60))
"""Extra seconds a test allows a process on a loaded machine for what takes a second on an idle one
(an event, a clean exit after SIGTERM, a real-time stream): a deadline for a hang, not a timing check."""


def wait_until(condition: Callable[[], T], timeout_s: float = LAG_S, message: str | Callable[[], str] = "",
               *, interval_s: float = 0.02) -> T:
    """Poll `condition()` until it returns something truthy, and return that; after `timeout_s`
    raise AssertionError with `message` (a callable is asked then, for what the test saw). The
    one wait of the suite: a deadline for a hang, never a fixed sleep that decides a verdict."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() >= deadline:
            text = message() if callable(message) else message
            raise AssertionError(f"not within {timeout_s:.1f} s" + (f": {text}" if text else ""))
        time.sleep(interval_s)


def wait_heard(session, keys, service: str, timeout_s: float = LAG_S) -> None:
    """Until `service` is heard on `session`: declare a subscriber to its heartbeat, after every
    other subscription, and wait for one beat. A service only sends what someone subscribed to, and
    it learns a session's declarations in the order they were made, so then it knows every
    subscription `session` declared before this call (what a sleep "to let subscriptions
    propagate" used to hope for)."""
    import threading

    beat = threading.Event()
    sub = session.declare_subscriber(keys.health(service), lambda _sample: beat.set())
    try:
        if not beat.wait(timeout_s):
            raise AssertionError(f"no heartbeat of {service} within {timeout_s:.0f} s")
    finally:
        sub.undeclare()


def wait_alive(session, key: str, timeout_s: float | None = None, proc: subprocess.Popen | None = None) -> None:
    """Block until a liveliness token matching `key` exists on `session`.

    `timeout_s` defaults to `startup_timeout_s()` (TOKENSTEER_STARTUP_TIMEOUT_S, else 300 s: long
    enough for a loaded machine); with `proc`, a process that exits first ends the wait at once.
    """
    timeout_s = startup_timeout_s() if timeout_s is None else timeout_s
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the process for {key} exited with code {proc.returncode} before it was alive")
        if any(r.ok for r in session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.05)
    raise TimeoutError(f"no liveliness on {key} after {timeout_s} s")


class RouterProcess:
    """A private Zenoh router process (`python -m tokensteer.router`) on 127.0.0.1:<free port>.

    `with RouterProcess() as endpoints:` yields the endpoints clients connect to.
    """

    def __enter__(self) -> list[str]:
        import json
        import subprocess
        import sys

        self._proc = subprocess.Popen([sys.executable, "-m", "tokensteer.router", "tcp/127.0.0.1:0"], stdout=subprocess.PIPE, text=True)
        return json.loads(self._proc.stdout.readline())["listen"]

    def __exit__(self, *exc: object) -> None:
        self._proc.terminate()
        self._proc.wait(timeout=10)
