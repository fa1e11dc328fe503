"""Loopback-only LSL: a liblsl configuration that discovers and talks on 127.0.0.1 only, in a session of its own.

LSL finds streams by UDP multicast and broadcast queries on the local network (`ResolveScope =
site` by default), and an outlet answers anyone who asks in the same `SessionID` (`default`).
Tests, benchmarks and the local demo must neither send to the network nor see another run's
streams, so every process of one run uses the same file, pointed to by the `LSLAPICFG`
environment variable (read by liblsl when the process first uses LSL):

    [ports]      IPv6 = disable                        no IPv6 multicast groups
    [multicast]  ResolveScope = machine                queries go to MachineAddresses = {127.0.0.1} only
                 ListenAddress = 127.0.0.1             the outlet's query responder binds loopback
                 Interfaces = {127.0.0.1}              no multicast group is joined on a real interface
    [lab]        KnownPeers = {127.0.0.1}              unicast queries to this machine only
                 SessionID = <unique per run>          two runs never see each other's streams

liblsl has no setting for the address of an outlet's data (TCP) and time-service (UDP) ports: it
binds them on the wildcard address (ports 16572+). With this file nothing is sent anywhere but
127.0.0.1, and no peer elsewhere can find them, but the ports are open; a firewall or a network
namespace is what closes them.
"""

from __future__ import annotations

import os
import tempfile
import uuid
from pathlib import Path

ENV = "LSLAPICFG"
"""The environment variable liblsl reads its configuration file from (it wins over the others)."""

TEMPLATE = """\
; tokensteer: LSL on loopback only, session {session}
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
ListenAddress = 127.0.0.1
Interfaces = {{127.0.0.1}}
[lab]
KnownPeers = {{127.0.0.1}}
SessionID = {session}
[log]
level = {log_level}
"""


def unique_session(prefix: str = "tokensteer") -> str:
    """A session id no other run uses."""
    return f"{prefix}-{uuid.uuid4().hex[:12]}"


def write_config(session: str, path: Path | None = None, log_level: int = -2) -> Path:
    """Write the loopback configuration for `session` (default: a file in the temp directory)."""
    if not session or any(c in session for c in "\n\r[]=;"):
        raise ValueError(f"bad LSL session id {session!r}")
    path = path or Path(tempfile.gettempdir()) / f"tokensteer-lsl-{session}.cfg"
    path.write_text(TEMPLATE.format(session=session, log_level=log_level))
    return path


def configure(session: str | None = None, *, override: bool = False) -> Path:
    """Point this process (and the children it starts) at a loopback configuration.

    Keeps a `LSLAPICFG` that is already set (a lab's own file, or the file of the run that started
    this process) unless `override`. Call it before anything in this process uses LSL: liblsl
    reads its configuration once."""
    current = os.environ.get(ENV)
    if current and not override:
        return Path(current)
    path = write_config(session or unique_session())
    os.environ[ENV] = str(path)
    return path


_isolated: Path | None = None
ISOLATED_ENV = "TOKENSTEER_LSL_ISOLATED"
"""Set by `isolate()` to the file it made, so that a child process calling it joins the same session."""


def isolate() -> Path:
    """For tests and benchmarks: a fresh loopback session for this process and its children,
    whatever `LSLAPICFG` said before (a lab's file must not leak into a test). Idempotent within a
    process, so every test module of one run shares one session, and a child process that calls
    it (a benchmark's helper) joins its parent's session instead of making its own."""
    global _isolated
    inherited = os.environ.get(ISOLATED_ENV)
    if inherited and os.environ.get(ENV) == inherited:  # a child of an isolated run: join its session
        _isolated = Path(inherited)
    if _isolated is None or os.environ.get(ENV) != str(_isolated):
        _isolated = configure(unique_session("test"), override=True)
        os.environ[ISOLATED_ENV] = str(_isolated)
    return _isolated


def session_of(path: Path | str) -> str | None:
    """The SessionID a configuration file sets, if any."""
    for line in Path(path).read_text().splitlines():
        key, _, value = line.partition("=")
        if key.strip() == "SessionID":
            return value.strip()
    return None
