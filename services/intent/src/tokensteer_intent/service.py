"""The intent service: plugins in, filtered DirectionIntent out.

Each plugin runs `samples()` in a thread of its own that only puts what it yields on a queue
(with back-pressure: a fast replay waits instead of losing samples). The service thread drains
the queue as soon as a plugin queues a sample, validates each sample (`IntentError` -> counted, logged, skipped), publishes
it on `keys.intent_raw(source)`, feeds the filter and publishes `DirectionIntent` on
`keys.intent_direction` at a steady rate while active and once (then at `idle_rate_hz`) on release.
"""

from __future__ import annotations

import functools
import queue
import threading
import time
from dataclasses import dataclass
from importlib.metadata import EntryPoint
from typing import Any

import numpy as np
from pydantic import Field

from tokensteer_proto.clock import SimClock
from tokensteer_proto.errors import IntentError
from tokensteer_proto.messages import DirectionIntent, Message, RawIntentSample, SimTime
from tokensteer_proto.runtime import Inbox, Service
from tokensteer_proto.settings import ServiceSettings

from .errors import PluginError
from .filtering import FilterSettings
from .loader import Loaded, load
from .pipeline import Decision, IntentPipeline, OutputSettings
from .plugin import PluginContext
from .samples import SampleValidator


class IntentSettings(ServiceSettings):
    """Settings of the intent service (env `TOKENSTEER_<FIELD>`, nested with `__`)."""

    intent_plugins: str = "keyboard"
    """Which plugins run: entry-point names, comma-separated, or `all` / `none`
    (env `TOKENSTEER_INTENT_PLUGINS`)."""
    plugin_options: dict[str, dict[str, Any]] = Field(default_factory=dict)
    """Per-plugin options: `TOKENSTEER_PLUGIN_OPTIONS__NEURAL_REPLAY__PATH=rec.npz`, or JSON
    `TOKENSTEER_PLUGIN_OPTIONS='{"neural_replay": {"path": "rec.npz"}}'`."""
    filter: FilterSettings = Field(default_factory=FilterSettings)
    """Kalman filter and gate (`TOKENSTEER_FILTER__DWELL_S=0.2`, ...)."""
    output: OutputSettings = Field(default_factory=OutputSettings)
    """Publishing rates (`TOKENSTEER_OUTPUT__RATE_HZ=20`, ...)."""
    poll_hz: float = Field(default=200.0, gt=0.0, le=2000.0)
    """Rate of the filter's clock (release timeouts, the steady re-send rate); samples themselves are
    handled as soon as a plugin queues them."""
    queue_size: int = Field(default=1024, ge=1, le=1_000_000)
    """Samples waiting for the service thread; a full queue makes plugins wait."""
    publish_raw: bool = True
    """Publish every accepted raw sample on `intent_raw(source)` (for recording and debugging)."""


@dataclass(frozen=True)
class _Crashed:
    error: BaseException


_ENDED = object()


class _InboxView:
    """A plugin's read-only view of one subscription (decoded on the plugin's thread)."""

    def __init__(self, inbox: Inbox[Any], wakes: bool) -> None:
        self._inbox = inbox
        self.wakes = wakes
        self._seen: Any = None

    def get(self) -> Any:
        self._seen = self._inbox.latest()
        return self._seen

    def unseen(self) -> bool:
        """Has a message arrived that the plugin has not read?"""
        return self._inbox.latest() is not self._seen

    def age(self) -> float:
        return self._inbox.age()


class IntentService(Service):
    """Runs the chosen intent plugins and publishes their filtered intent."""

    name = "intent"
    settings: IntentSettings

    def __init__(self, settings: IntentSettings, entry_points: list[EntryPoint] | None = None) -> None:
        super().__init__(settings)
        # the base class reads this per instance. On sim time each lockstep clock sync polls the
        # filter at its instant, so the wall-clock tick only catches what falls between syncs: a
        # tenth of the rate (eight robots' intent services idled at 0.3 cores at 200 Hz)
        self.tick_hz = settings.poll_hz if not settings.use_sim_time else settings.poll_hz / 10
        self._eps = entry_points
        self._queue: queue.Queue[tuple[str, object, float]] = queue.Queue(settings.queue_size)
        self._validator = SampleValidator()
        self.pipeline = IntentPipeline(settings.filter, settings.output)
        self.plugins: dict[str, Loaded] = {}
        self.failed: dict[str, str] = {}
        self._contexts: dict[str, PluginContext] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._views: dict[str, list[_InboxView]] = {}
        self._health_pending = True
        self._stale_run = False

    # ----- lifecycle ------------------------------------------------------------------------
    def setup(self) -> None:
        loaded, failures = load(self.settings.intent_plugins, self.settings.plugin_options, self._eps)
        for failure in failures:
            self._plugin_failed(failure)
        for item in loaded:
            ctx = PluginContext(item.name, self.settings.plugin_options.get(item.name, {}), self.keys, self.log,
                                subscriber=functools.partial(self._plugin_subscribe, item.name), clock=self.clock)
            try:
                item.plugin.start(ctx)
            except Exception as exc:
                err = exc if isinstance(exc, PluginError) else PluginError(item.name, f"start failed: {type(exc).__name__}: {exc}")
                self._plugin_failed(err)
                self._safe_close(item)
                continue
            self.plugins[item.name], self._contexts[item.name] = item, ctx
            thread = threading.Thread(target=self._pump, args=(item, ctx), name=f"plugin-{item.name}", daemon=True)
            self._threads[item.name] = thread
            thread.start()
            self.log.info("plugin started", extra={"plugin": item.name, "origin": item.origin})
        if isinstance(self.clock, SimClock):
            self.serve(self.keys.clock_sync(self.name), SimTime, self.on_clock_sync)
        self._update_health()

    def teardown(self) -> None:
        for name, item in self.plugins.items():
            self._contexts[name].stop.set()
            self._safe_close(item)
        for thread in self._threads.values():
            thread.join(timeout=1.0)
        if self.pipeline.owner is not None:
            self.publish(self.keys.intent_direction, self.message(
                DirectionIntent, active=False, source=self.pipeline.owner))
            self.count("directions_out")

    # ----- plugin threads -------------------------------------------------------------------
    def _plugin_subscribe(self, plugin: str, key: str, model: type[Message], wakes: bool) -> _InboxView:
        view = _InboxView(self.subscribe(key, model), wakes)
        self._views.setdefault(plugin, []).append(view)
        return view

    def _woken_plugins(self) -> bool:
        """Lockstep: wake each plugin sleeping on the clock with news on a `wakes` subscription;
        True while any plugin has such news unread (it has yet to act on it at this instant)."""
        pending = False
        for name, views in self._views.items():
            thread = self._threads.get(name)
            if thread is not None and thread.is_alive() and any(v.wakes and v.unseen() for v in views):
                pending = True
                assert isinstance(self.clock, SimClock)
                self.clock.wake(thread)
        return pending

    def _pump(self, item: Loaded, ctx: PluginContext) -> None:
        """Plugin thread: iterate the plugin, enqueue only."""
        try:
            for sample in item.plugin.samples():
                if not self._enqueue(item.name, sample, ctx):
                    return
        except Exception as exc:
            self._enqueue(item.name, _Crashed(exc), ctx)
        finally:
            self._enqueue(item.name, _ENDED, ctx)

    def _enqueue(self, name: str, obj: object, ctx: PluginContext) -> bool:
        while not ctx.stop.is_set():
            try:
                self._queue.put((name, obj, self.clock.now()), timeout=0.1)
                self.wake()  # handled at once, not at the next tick
                return True
            except queue.Full:
                continue
        return False

    # ----- service thread -------------------------------------------------------------------
    def poll(self) -> None:
        """Handle the samples queued now, not those plugins add meanwhile: a fast source that keeps
        the queue full must not keep the loop from its heartbeat, timeouts and queries."""
        for _ in range(self._queue.qsize()):
            try:
                name, obj, received = self._queue.get_nowait()
            except queue.Empty:
                break
            self._handle(name, obj, received)

    def tick(self, now: float) -> None:
        if self._health_pending:  # the base class marks itself ok after setup(); say what failed
            self._health_pending = False
            self._update_health()
        self.poll()
        self._send(self.pipeline.poll(self.clock.now()))

    def plugins_settled(self, t: float) -> bool:
        """On sim time: every plugin thread is asleep past sim time `t` (or gone)."""
        assert isinstance(self.clock, SimClock)
        return self.clock.settled(list(self._threads.values()), t)

    def on_clock_sync(self, request: SimTime) -> SimTime:
        """Lockstep: move to the sim's time, let every clock-driven plugin act at it (until each one
        sleeps past it), handle what they produced, then answer: the intent for this time is out."""
        assert isinstance(self.clock, SimClock)
        self.process_pending()  # what the sim published before this time (state, events) is in
        self.clock.advance(request.time)
        deadline = time.monotonic() + self.settings.sync_timeout_s
        while True:
            woken = self._woken_plugins()  # e.g. an episode's started event: its user acts now
            settled = self.clock.wait_settled(list(self._threads.values()), request.time, 0.01)
            self.poll()  # after the check: a settled plugin has queued all it will at this time
            if settled and not woken:
                break
            if time.monotonic() > deadline:
                self.count("clock_sync_timeouts")
                self.log.warning("plugins did not settle at a clock sync", extra={"time": request.time})
                break
        self._send(self.pipeline.poll(request.time))
        return self.message(SimTime, time=request.time, step=request.step, episode_id=request.episode_id)

    def _handle(self, name: str, obj: object, received: float) -> None:
        if obj is _ENDED:
            self.log.info("plugin finished", extra={"plugin": name})
            self._threads.pop(name, None)
            self._update_health()
            return
        if isinstance(obj, _Crashed):
            exc = obj.error
            self._plugin_failed(PluginError(name, f"samples() raised {type(exc).__name__}: {exc}"), exc)
            return
        if getattr(obj, "kind", None) != "release" and self.clock.now() - received > self.settings.filter.timeout_s:
            # waited in the queue past the release timeout (a source faster than this service can
            # filter): what the user wanted then must not steer now; a release always counts
            self.count("stale_samples")
            if not self._stale_run:
                self.log.warning("samples waited too long to steer", extra={
                    "plugin": name, "waited_s": round(self.clock.now() - received, 3)})
            self._stale_run = True
            return
        self._stale_run = False
        try:
            raw = self._validator.check(obj, name, self._make_raw)
        except IntentError as exc:
            self.count("rejected")
            self.count("rejected_intent")
            self.log.warning("rejected", extra={"plugin": name, "error": "IntentError", "reason": str(exc)[:300]})
            return
        self.count("samples_in")
        if self.settings.publish_raw:
            self.publish(self.keys.intent_raw(name), raw)
        self._send(self.pipeline.feed(raw, received))

    def _make_raw(self, **fields: Any) -> RawIntentSample:
        return self.message(RawIntentSample, **fields)

    def _send(self, decision: Decision | None) -> None:
        if decision is None:
            return
        s = decision.state
        msg = self.message(
            DirectionIntent, active=s.active, source=decision.source, direction=s.direction,
            vector=None if s.vector is None else np.asarray(s.vector), magnitude=s.magnitude, confidence=s.confidence,
        )
        self.publish(self.keys.intent_direction, msg)
        self.count("directions_out")
        if decision.changed:
            self.log.info("direction", extra={"active": s.active, "direction": s.direction, "source": decision.source,
                                              "reason": s.reason, "confidence": round(s.confidence, 3)})

    # ----- failures -------------------------------------------------------------------------
    def _plugin_failed(self, err: PluginError, exc: BaseException | None = None) -> None:
        self.failed[err.plugin] = str(err)
        self.count("rejected")
        self.count("plugin_errors")
        self.log.error("plugin skipped", extra={"plugin": err.plugin, "error": type(exc or err).__name__, "reason": str(err)[:300]})
        self._update_health()

    def _safe_close(self, item: Loaded) -> None:
        try:
            item.plugin.close()
        except Exception as exc:
            self.log.warning("plugin close failed", extra={"plugin": item.name, "reason": f"{type(exc).__name__}: {exc}"})

    def _update_health(self) -> None:
        running = sorted(self._threads)
        detail = f"running: {', '.join(running) or 'none'}"
        if self.failed:
            detail += f"; failed: {', '.join(sorted(self.failed))}"
        self.set_health("degraded" if self.failed else "ok", detail)


def main() -> int:
    return IntentService(IntentSettings()).run()
