"""The intent plugin API: what a plugin implements and what the service hands it.

A plugin is any object with the three methods of `IntentPlugin`. It is registered under the
entry-point group `tokensteer.intent_plugins` as `name = "module:factory"`, where `factory(options)`
returns the plugin (a class is a factory). The built-in plugins register exactly this way.

Threads: `samples()` runs in a thread of its own; the service validates, filters and publishes on
its service thread, so a plugin never touches Zenoh publishing and needs no locks of its own.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar, runtime_checkable

from tokensteer_proto.clock import Clock, WallClock
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import Message, RawIntentSample

ENTRY_POINT_GROUP = "tokensteer.intent_plugins"

M = TypeVar("M", bound=Message)


@dataclass(frozen=True)
class IntentInput:
    """One sample as a plugin produces it; the service validates it into a `RawIntentSample`.

    Nothing is checked here on purpose: a bad value (NaN, unknown direction, a stamp that goes
    back in time) is rejected by the service with an `IntentError`, counted and logged.
    """

    kind: str
    """`discrete` (a direction with a confidence), `continuous` (a velocity) or `release`."""
    source_stamp: float
    """When the source produced the sample, in seconds (`PluginContext.clock`: the wall clock, or
    sim time when the service runs on it)."""
    direction: str | None = None
    """For `discrete`: one of left, right, forward, back, up, down."""
    confidence: float = 1.0
    magnitude: float | None = None
    """For `discrete`: the speed (m/s) this press asks for (None: the filter's `magnitude`)."""
    velocity: Sequence[float] | None = None
    """For `continuous`: 2-D or 3-D velocity in `frame` and `units`."""
    frame: str = "base"
    """`base` (x forward, y left, z up) or `screen` (x right, y up)."""
    units: str = "normalized"
    """`m/s` or `normalized`."""

    @classmethod
    def discrete(cls, direction: str, confidence: float = 1.0, stamp: float | None = None,
                 magnitude: float | None = None) -> IntentInput:
        return cls("discrete", time.time() if stamp is None else stamp, direction=direction, confidence=confidence,
                   magnitude=magnitude)

    @classmethod
    def continuous(
        cls, velocity: Sequence[float], stamp: float | None = None, *, frame: str = "base",
        units: str = "normalized", confidence: float = 1.0,
    ) -> IntentInput:
        return cls("continuous", time.time() if stamp is None else stamp, velocity=tuple(velocity),
                   frame=frame, units=units, confidence=confidence)

    @classmethod
    def release(cls, stamp: float | None = None) -> IntentInput:
        return cls("release", time.time() if stamp is None else stamp)


class Latest(Protocol[M]):
    """The newest message on a key, decoded when read (see `PluginContext.subscribe`)."""

    def get(self) -> M | None:
        """The newest valid message, or None if none arrived yet."""
        ...

    def age(self) -> float:
        """Seconds since it arrived (infinity if none)."""
        ...


@dataclass
class PluginContext:
    """What the service gives a plugin in `start()`."""

    name: str
    """The plugin's entry-point name; it becomes the `source` of every sample."""
    options: Mapping[str, Any]
    """The plugin's own options (`TOKENSTEER_PLUGIN_OPTIONS__<NAME>__<OPTION>` or JSON)."""
    keys: Keys
    """Key expressions of the deployment, for plugins that listen to other services."""
    log: logging.Logger | logging.LoggerAdapter
    stop: threading.Event = field(default_factory=threading.Event)
    """Set when the service shuts down: `samples()` should return soon after."""
    subscriber: Callable[[str, type[Message], bool], Latest[Any]] | None = None
    """(key, model, wakes) -> a view of the subscription; the service's (see `subscribe`)."""
    clock: Clock = field(default_factory=WallClock)
    """The service's clock: stamp samples with `clock.now()` and wait with `clock.sleep(s, stop)`,
    so the plugin follows sim time when the service does (a plugin that uses `time` directly keeps
    the wall clock and is not waited for at a lockstep clock sync)."""

    def subscribe(self, key: str, model: type[M], wakes: bool = False) -> Latest[M]:
        """Follow the newest `model` message on `key` (e.g. `keys.robot_state` for an oracle).

        `wakes`: on sim time, a new message here ends the plugin's `clock.sleep` at the next
        lockstep clock sync, so the plugin acts on it at that instant instead of after its sleep
        (e.g. the episode events an episode's user starts on). Read it (`get()`) each time you
        wake: the sync waits until the plugin has seen what arrived."""
        if self.subscriber is None:
            raise RuntimeError(f"plugin {self.name}: this context has no Zenoh session to subscribe with")
        return self.subscriber(key, model, wakes)


@runtime_checkable
class IntentPlugin(Protocol):
    """An intent source. Implement these three methods; inherit nothing."""

    def start(self, context: PluginContext) -> None:
        """Acquire resources (open a file or terminal, subscribe). Raise to refuse to run:
        the service reports the plugin by name and carries on without it."""
        ...

    def samples(self) -> Iterator[IntentInput | RawIntentSample]:
        """Yield samples as they happen (block between them); return when done or closed.
        Runs in the plugin's own thread. An exception ends this plugin only."""
        ...

    def close(self) -> None:
        """Stop producing and release resources. Called from another thread, maybe before
        `start()`, maybe twice: it must be idempotent and must not block for long."""
        ...


PluginFactory = Callable[[Mapping[str, Any]], IntentPlugin]
"""What an entry point names: `factory(options) -> plugin`. Must not do I/O; `start()` does."""
