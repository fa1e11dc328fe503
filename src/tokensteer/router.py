"""A Zenoh router run from Python, for local deployments (compose uses the `eclipse/zenoh` image).

`zenohd` is not on PyPI; zenoh-python opens a full router session, which is all a single machine
needs. The first line on stdout is `{"listen": [...]}` with the locators actually bound.
"""

from __future__ import annotations

import json
import sys
import threading

import zenoh

from tokensteer_proto.runtime import on_stop_signals
from tokensteer_proto.settings import ServiceSettings


def run_router(listen: list[str], lease_ms: int = 10_000) -> int:
    """Route until SIGTERM/SIGINT. Multicast scouting stays off. The access control, user
    dictionary and TLS settings come from the environment (`TOKENSTEER_ZENOH__ACL_FILE`,
    `..._USRPWD_DICTIONARY_FILE`, `..._TLS_CERT`/`_TLS_KEY`: see tokensteer/secure.py)."""
    settings = ServiceSettings().zenoh.model_copy(update={"mode": "router", "listen": listen, "lease_ms": lease_ms})
    stop = threading.Event()
    on_stop_signals(stop.set)
    with zenoh.open(settings.to_config()) as session:
        locators: list[str] = []
        for reply in session.get(f"@/{session.zid()}/router", timeout=2.0):
            if reply.ok is not None:
                locators = json.loads(reply.ok.payload.to_string()).get("locators", [])
        print(json.dumps({"listen": locators}), flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(run_router(sys.argv[1:] or ["tcp/127.0.0.1:0"]))
