"""Typed settings shared by every service, read from the environment (compose passes env vars).

`TOKENSTEER_<FIELD>` sets a service field, `TOKENSTEER_ZENOH__<FIELD>` a Zenoh field; lists are
JSON (`TOKENSTEER_ZENOH__CONNECT='["tcp/127.0.0.1:7447"]'`).
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from .keys import DEFAULT_NAMESPACE, DEFAULT_ROBOT, Keys, check_chunk


class ZenohSettings(BaseModel):
    """How a service joins the Zenoh network. Defaults are safe for one machine: loopback only."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = "peer"
    """`client` to join through a router (the launcher and compose do this); `peer` for a mesh."""
    listen: list[str] = Field(default_factory=list)
    """Endpoints to listen on, e.g. `tcp/127.0.0.1:0` (port 0 = any free port)."""
    connect: list[str] = Field(default_factory=list)
    """Endpoints to connect to, e.g. the router `tcp/127.0.0.1:7447`."""
    multicast_scouting: bool = False
    """Off by default: multicast would auto-connect to any Zenoh node on the LAN."""
    lease_ms: int = Field(default=10_000, ge=100, le=600_000)
    """Transport lease: how long a silent peer is kept before it is declared gone."""
    acl_file: Path | None = None
    """JSON5 file holding an `access_control` section, applied as is."""
    usrpwd_user: str | None = None
    usrpwd_password: str | None = None
    usrpwd_dictionary_file: Path | None = None
    """User/password authentication (authenticates, does not encrypt: use TLS for that)."""
    tls_root_ca: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None

    @model_validator(mode="after")
    def _check(self) -> "ZenohSettings":
        if self.mode == "client" and not self.connect:
            raise ValueError("client mode needs at least one connect endpoint (the router)")
        for path in (self.acl_file, self.usrpwd_dictionary_file, self.tls_root_ca, self.tls_cert, self.tls_key):
            if path is not None and not path.is_file():
                raise ValueError(f"file {path} does not exist")
        if (self.usrpwd_user is None) != (self.usrpwd_password is None):
            raise ValueError("usrpwd needs both user and password")
        return self

    def to_config(self) -> zenoh.Config:
        """Build the zenoh.Config these settings describe."""
        conf = zenoh.Config()
        put = lambda key, value: conf.insert_json5(key, json.dumps(value))  # noqa: E731
        put("mode", self.mode)
        put("listen/endpoints", self.listen)
        put("connect/endpoints", self.connect)
        put("scouting/multicast/enabled", self.multicast_scouting)
        put("transport/link/tx/lease", self.lease_ms)
        # Read-only admin space: lets a service report the locators it actually bound (port 0).
        put("adminspace", {"enabled": True, "permissions": {"read": True, "write": False}})
        if self.acl_file is not None:
            conf.insert_json5("access_control", self.acl_file.read_text())
        if self.usrpwd_user is not None:
            put("transport/auth/usrpwd/user", self.usrpwd_user)
            put("transport/auth/usrpwd/password", self.usrpwd_password)
        if self.usrpwd_dictionary_file is not None:
            put("transport/auth/usrpwd/dictionary_file", str(self.usrpwd_dictionary_file))
        if self.tls_root_ca is not None:
            put("transport/link/tls/root_ca_certificate", str(self.tls_root_ca))
        if self.tls_cert is not None and self.tls_key is not None:
            put("transport/link/tls/listen_certificate", str(self.tls_cert))
            put("transport/link/tls/listen_private_key", str(self.tls_key))
            put("transport/link/tls/connect_certificate", str(self.tls_cert))
            put("transport/link/tls/connect_private_key", str(self.tls_key))
        return conf


DEFAULT_STARTUP_TIMEOUT_S = 300.0
"""How long a service may take to be alive. Generous on purpose: the policy imports torch and
LeRobot (~15 s on an idle laptop, 150 s and more on a loaded 2-core box). Whoever waits also
watches the process, so one that dies while starting is reported at once; only one that hangs
while starting waits this long."""


def startup_timeout_s() -> float:
    """Seconds a service may take to come up: `TOKENSTEER_STARTUP_TIMEOUT_S`, else 300. Used by the
    launcher (`tokensteer up`, restarts) and by the tests that start services themselves."""
    value = float(os.environ.get("TOKENSTEER_STARTUP_TIMEOUT_S", DEFAULT_STARTUP_TIMEOUT_S))
    if not value > 0:
        raise ValueError(f"TOKENSTEER_STARTUP_TIMEOUT_S must be > 0, got {value}")
    return value


def _default_instance() -> str:
    host = "".join(c if c.isalnum() or c in "-_." else "-" for c in socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


class ServiceSettings(BaseSettings):
    """Settings every service has. Subclass it to add a service's own fields."""

    model_config = SettingsConfigDict(env_prefix="TOKENSTEER_", env_nested_delimiter="__", extra="ignore")

    namespace: str = DEFAULT_NAMESPACE
    """Deployment namespace: services only hear others in the same one."""
    instance: str = Field(default_factory=_default_instance)
    """This process's id, unique within the namespace."""
    robot: str = DEFAULT_ROBOT
    """The robot this service works for (its sim, intent and kinematics: one set per robot). The
    policy serves every robot of the namespace whatever this says; on sim time it follows this
    robot's clock for its own timers."""
    heartbeat_s: float = Field(default=1.0, gt=0.0, le=60.0)
    """Period of the health heartbeat; a service silent for 3 periods is reported unhealthy."""
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    use_sim_time: bool = False
    """Act on the sim's clock (`keys.clock`) instead of the wall clock, like ROS 2's `use_sim_time`:
    stamps, expiry, freshness, dwell and release timers all follow sim time (`clock.py`)."""
    sync_timeout_s: float = Field(default=10.0, gt=0.0, le=60.0)
    """With sim time: longest (wall) wait for this service's own threads at a lockstep clock sync.
    Past it the sync is answered anyway (counted `clock_sync_timeouts`) and the episode may differ
    from an unhurried one: generous, because a loaded machine can starve a plugin thread for seconds."""
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)

    @field_validator("namespace", "instance", "robot")
    @classmethod
    def _one_chunk(cls, value: str) -> str:
        check_chunk("value", value)  # same rule as a key chunk
        return value

    @property
    def keys(self) -> Keys:
        return Keys(self.namespace, self.robot)
