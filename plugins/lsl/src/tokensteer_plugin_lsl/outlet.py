"""`python -m tokensteer_plugin_lsl.outlet`: a test velocity outlet — try the plugin without a BCI.

Publishes a constant (or slowly turning) velocity as an LSL stream with labelled channels
(`vx`, `vy`, `vz`, and `counter` with `--counter`), at `--rate` Hz, for `--seconds`, pushed in
blocks of `--chunk` samples (each with its own timestamp) as amplifiers deliver them. Faults for
tests: `--nan-after S` sends NaN from then on, `--future S` stamps every sample S seconds ahead,
`--format string` publishes text. It prints one JSON line when the outlet is up.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
import pylsl

FORMATS = {"float32": pylsl.cf_float32, "double64": pylsl.cf_double64, "string": pylsl.cf_string}


def make_outlet(name: str, labels: list[str], rate_hz: float, *, stream_type: str = "Velocity", source_id: str = "",
                channel_format: str = "float32", unit: str = "normalized", chunk: int = 1) -> pylsl.StreamOutlet:
    """An outlet with `desc/channels/channel/label` (and unit) set, as LSL's conventions ask."""
    info = pylsl.StreamInfo(name, stream_type, len(labels), rate_hz, FORMATS[channel_format], source_id or name)
    channels = info.desc().append_child("channels")
    for label in labels:
        ch = channels.append_child("channel")
        ch.append_child_value("label", label)
        ch.append_child_value("unit", unit)
    return pylsl.StreamOutlet(info, chunk_size=chunk)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--name", default="tokensteer-velocity")
    p.add_argument("--type", default="Velocity")
    p.add_argument("--source-id", default="")
    p.add_argument("--vector", default="1,0,0", help="x,y[,z] in the stream's units")
    p.add_argument("--turn-deg-s", type=float, default=0.0, help="turn the vector about z at this rate")
    p.add_argument("--rate", type=float, default=100.0, help="samples per second")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--counter", action="store_true", help="add a `counter` channel (sample number)")
    p.add_argument("--nan-after", type=float, default=None)
    p.add_argument("--future", type=float, default=0.0, help="stamp samples this many seconds ahead")
    p.add_argument("--format", choices=sorted(FORMATS), default="float32")
    p.add_argument("--wait-consumer", type=float, default=0.0, help="wait up to this long for an inlet first")
    p.add_argument("--chunk", type=int, default=None,
                   help="samples a push, each with its own timestamp, as amplifiers deliver blocks (default: rate/100, at least 1)")
    a = p.parse_args(argv)
    v = np.array([float(x) for x in a.vector.split(",")])
    labels = ["vx", "vy", "vz"][: len(v)] + (["counter"] if a.counter else [])
    chunk = a.chunk or max(1, int(round(a.rate / 100)))
    outlet = make_outlet(a.name, labels, a.rate, stream_type=a.type, source_id=a.source_id, channel_format=a.format,
                         chunk=chunk)
    print(json.dumps({"outlet": a.name, "channels": labels, "rate_hz": a.rate}), flush=True)
    if a.wait_consumer:
        outlet.wait_for_consumers(a.wait_consumer)
    period, t0, i = 1.0 / a.rate, time.monotonic(), 0
    block: list = []
    stamps: list[float] = []
    while (elapsed := time.monotonic() - t0) < a.seconds:
        angle = math.radians(a.turn_deg_s * elapsed)
        row = v.copy()
        row[:2] = [v[0] * math.cos(angle) - v[1] * math.sin(angle), v[0] * math.sin(angle) + v[1] * math.cos(angle)]
        if a.nan_after is not None and elapsed >= a.nan_after:
            row[:] = np.nan
        sample = list(row) + ([float(i)] if a.counter else [])
        if a.format == "string":
            sample = [str(x) for x in sample]
        block.append(sample)
        stamps.append(pylsl.local_clock() + a.future)
        if len(block) >= chunk:
            outlet.push_chunk(block, stamps)
            block, stamps = [], []
        i += 1
        delay = t0 + i * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    print(json.dumps({"sent": i}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
