"""The plugin contract, as a function: run it on any plugin (the test suite runs it on all installed).

A plugin may offer `SELFTEST_OPTIONS` (a dict attribute on its factory) that make it run on its
own, without a terminal, a file or another service; then its samples are checked too.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from typing import Any

from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import RawIntentSample

from .plugin import IntentPlugin, PluginContext, PluginFactory
from .samples import SampleValidator


class _NoMessages:
    def get(self) -> None:
        return None

    def age(self) -> float:
        return float("inf")


def check_plugin(name: str, factory: PluginFactory, max_samples: int = 20, max_s: float = 3.0) -> list[RawIntentSample]:
    """Assert the contract for `factory`; returns the validated samples of its self-test (if any)."""
    plugin = factory({})
    assert isinstance(plugin, IntentPlugin), f"{name}: factory({{}}) is not an IntentPlugin"
    plugin.close()
    plugin.close()  # idempotent, and harmless before start()
    options: Mapping[str, Any] | None = getattr(factory, "SELFTEST_OPTIONS", None)
    if options is None:
        return []
    plugin = factory(dict(options))
    ctx = PluginContext(name, dict(options), Keys("contract"), logging.getLogger(f"contract.{name}"),
                        subscriber=lambda key, model, wakes: _NoMessages())
    plugin.start(ctx)
    items: list[object] = []
    error: list[BaseException] = []

    def pump() -> None:
        try:
            for item in plugin.samples():
                items.append(item)
                if len(items) >= max_samples:
                    return
        except BaseException as exc:  # reported below
            error.append(exc)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    thread.join(max_s)
    ctx.stop.set()
    t0 = time.monotonic()
    plugin.close()
    thread.join(2.0)
    assert not thread.is_alive(), f"{name}: samples() did not return within 2 s of close()"
    assert time.monotonic() - t0 < 2.0, f"{name}: close() blocked"
    assert not error, f"{name}: samples() raised {error[0]!r}"
    validator = SampleValidator()
    seq = iter(range(1, 10**9))
    make = lambda **f: RawIntentSample.now("contract", next(seq), **f)  # noqa: E731
    return [validator.check(item, name, make) for item in items]
