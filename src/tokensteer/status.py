"""`tokensteer status`: who is alive in a namespace, and their latest heartbeat counters."""

from __future__ import annotations

import time

import zenoh

from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import ServiceHealth
from tokensteer_proto.settings import ZenohSettings


def collect_status(router: list[str], namespace: str, listen_s: float = 1.5, settings: ZenohSettings | None = None) -> list[dict]:
    """One row per live service: liveliness plus its newest ServiceHealth (heard within `listen_s`).
    `settings` joins a secured deployment (default: a plain client of `router`)."""
    keys = Keys(namespace)
    health: dict[str, ServiceHealth] = {}

    def on_health(sample: zenoh.Sample) -> None:
        try:
            beat = codec.decode(sample.payload.to_bytes(), ServiceHealth)
        except DecodeError:
            return
        health[f"{beat.service}/{beat.instance}"] = beat

    with zenoh.open((settings or ZenohSettings(mode="client", connect=router)).to_config()) as session:
        subscriber = session.declare_subscriber(keys.health(), on_health)
        alive = sorted("/".join(str(r.ok.key_expr).split("/")[-2:]) for r in session.liveliness().get(keys.alive(), timeout=1.0) if r.ok)
        time.sleep(listen_s)
        subscriber.undeclare()
    rows = []
    for name in alive:
        beat = health.get(name)
        service, instance = name.split("/")
        rows.append({
            "service": service,
            "instance": instance,
            "state": beat.state if beat else "no heartbeat",
            "uptime_s": round(beat.uptime_s, 1) if beat else None,
            "counters": beat.counters if beat else {},
            "keys": beat.keys if beat else [],
            "served": beat.served if beat else [],
        })
    return rows


def format_status(rows: list[dict]) -> str:
    if not rows:
        return "no live services"
    lines = [f"{'service':<12} {'instance':<16} {'state':<13} {'uptime':>8}  counters"]
    for r in rows:
        counters = " ".join(f"{k}={v}" for k, v in sorted(r["counters"].items()))
        uptime = f"{r['uptime_s']:.0f}s" if r["uptime_s"] is not None else "-"
        lines.append(f"{r['service']:<12} {r['instance']:<16} {r['state']:<13} {uptime:>8}  {counters}")
    return "\n".join(lines)
