"""The service runtime: a Zenoh session, a liveliness token, a heartbeat and one service thread.

Zenoh callbacks only enqueue raw payloads (latest-wins ring for streams, FIFO for events and
queries); everything else — decoding, validation, handlers, replies — runs in the service thread,
so service code needs no locks and a slow handler can never block Zenoh.
"""

from __future__ import annotations

import collections
import faulthandler
import signal
import threading
import time
from collections.abc import Callable
from typing import Any, ClassVar, Generic, TypeVar

import zenoh

from . import codec
from .clock import Clock, SimClock, WallClock, make_clock
from .errors import DecodeError, StaleError, TokensteerError
from .keys import Keys
from .logs import get_logger
from .messages import Message, ServiceHealth, SimTime
from .settings import ServiceSettings

M = TypeVar("M", bound=Message)

FIFO_DEPTH = 256
"""Most queued events or queries per key; beyond that the oldest events are dropped and counted,
and new queries are answered at once with a `BusyError` error."""
FIFO_BYTES = 32 * 2**20
"""Most payload bytes queued per key, and for all queries together (with FIFO_DEPTH, what bounds a
service's memory under a flood of maximum-size messages)."""
REFUSAL_DEPTH = 16
"""Most refused queries waiting for their error reply; beyond that they go unanswered (`unanswered`)."""
MAX_ERROR_TEXT = 1000
"""Longest error reply text (characters)."""


def on_stop_signals(stop: Callable[[], None]) -> None:
    """Call `stop` on SIGTERM or SIGINT (main thread only).

    `stop` runs on a new thread, never inside the handler: a handler interrupts the main thread
    wherever it is, possibly while it holds the lock of the very Event that `stop` sets
    (`Event.clear()`, `Event.wait()`), and setting it there would deadlock the process for good.
    """
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: threading.Thread(target=stop, name="stop-signal", daemon=True).start())


class QueryError(TokensteerError):
    """A query got no usable answer: an error reply, a timeout, or nobody serving the key."""


class BusyError(TokensteerError):
    """A service already holds as many queries as it queues; the new one is answered with this at once."""


class Pending:
    """A query a deferred handler (`Service.serve(..., deferred=True)`) answers later, on the
    service thread: `reply(message)` or `fail(error)`, once; later calls do nothing."""

    def __init__(self, service: "Service", query: zenoh.Query, arrived: float) -> None:
        self._service, self._query = service, query
        self.arrived = arrived
        """When the query arrived (`time.monotonic()`)."""
        self.answered = False

    def reply(self, message: Message) -> None:
        """Send the reply and end the query."""
        if not self.answered:
            self.answered = True
            self._service._finish(self._query, message)

    def fail(self, error: Exception) -> None:
        """Send an error reply (`<ErrorType>: <text>`, counted as the runtime counts refusals) and end the query."""
        if not self.answered:
            self.answered = True
            self._service._finish(self._query, error)


class Counters:
    """Thread-safe monotonic counters, reported in every heartbeat."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: collections.Counter[str] = collections.Counter()

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._values[name] += n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


def on_receive_thread(callback: Callable[[Any], None]) -> zenoh.handlers.Callback:
    """Run `callback` on Zenoh's receive thread. zenoh-python's default runs each callback on a
    Python thread of its own, so a message and the query its sender made after it could be taken
    in out of order (a decode missing the steering put just before its query). Ours only enqueue."""
    return zenoh.handlers.Callback(callback, indirect=False)


class Inbox(Generic[M]):
    """Payloads received on one key. Zenoh's callback only enqueues; the service thread decodes
    everything as it arrives (so every malformed payload is counted), keeping the valid messages
    for `drain()` and the newest for `latest()`."""

    def __init__(self, key: str, model: type[M], fifo: bool, counters: Counters,
                 on_reject: Callable[[str, DecodeError], None], wake: threading.Event,
                 clock: Clock | None = None) -> None:
        self.key = key
        self._clock: Clock = clock or WallClock()
        """What `age()` measures with: arrival on the wall's monotonic clock, or the stamp on sim time."""
        self.model = model
        self._depth = FIFO_DEPTH if fifo else 1
        self._raw: collections.deque[tuple[float, bytes, str]] = collections.deque()
        self._raw_bytes = 0
        self._raw_lock = threading.Lock()
        self._ready: collections.deque[tuple[str, M]] = collections.deque(maxlen=self._depth)
        """Decoded messages with the key each came on (a wildcard inbox hears several)."""
        self._counters = counters
        self._on_reject = on_reject
        self._wake = wake
        self._lock = threading.Lock()
        self._latest: M | None = None
        self._latest_at: float | None = None
        self._handed: M | None = None
        """The message `latest()` last returned (read, so not superseded unread)."""

    def push(self, payload: bytes, key: str | None = None) -> None:
        """Zenoh callback side: enqueue only, within FIFO_DEPTH payloads and FIFO_BYTES bytes. An
        oversized payload is rejected here, unqueued; a full FIFO drops its oldest (`dropped`); a
        latest-wins inbox replaces an unread payload (`superseded`)."""
        if len(payload) > codec.MAX_MESSAGE_BYTES:
            self._on_reject(self.key, DecodeError(f"payload of {len(payload)} bytes is over the {codec.MAX_MESSAGE_BYTES}-byte limit"))
            return
        with self._raw_lock:
            while self._raw and (len(self._raw) >= self._depth or self._raw_bytes + len(payload) > FIFO_BYTES):
                self._raw_bytes -= len(self._raw.popleft()[1])
                self._counters.add("dropped" if self._depth > 1 else "superseded")
            self._raw.append((self._clock.monotonic(), payload, self.key if key is None else key))
            self._raw_bytes += len(payload)
        self._wake.set()

    def _pop(self) -> tuple[float, bytes, str] | None:
        with self._raw_lock:
            if not self._raw:
                return None
            item = self._raw.popleft()
            self._raw_bytes -= len(item[1])
            return item

    def decode_pending(self) -> None:
        """Decode what has arrived; malformed payloads are rejected (counted, logged) and skipped."""
        with self._lock:
            while (item := self._pop()) is not None:
                received, payload, key = item
                try:
                    msg = codec.decode(payload, self.model)
                except DecodeError as exc:
                    self._on_reject(key, exc)
                    continue
                except Exception as exc:  # a decoder bug must not end the service loop: still a rejection
                    self._on_reject(key, DecodeError(f"decoder failed: {type(exc).__name__}: {exc}"))
                    continue
                self._counters.add("in")
                self._latest, self._latest_at = msg, received
                if self._depth == 1 and self._ready and self._ready[0][1] is not self._handed:
                    self._counters.add("superseded")  # decoded, then replaced before anyone read it
                self._ready.append((key, msg))

    def drain(self) -> list[M]:
        """The valid messages received since the last drain, oldest first."""
        return [msg for _, msg in self.drain_keyed()]

    def drain_keyed(self) -> list[tuple[str, M]]:
        """`drain()` with the key each message came on."""
        self.decode_pending()
        with self._lock:
            out = list(self._ready)
            self._ready.clear()
        return out

    def latest(self) -> M | None:
        """The newest valid message received so far (or None)."""
        self.decode_pending()
        with self._lock:
            self._handed = self._latest
        return self._handed

    def age(self) -> float:
        """Seconds since the newest valid message arrived (on sim time: since it was stamped; infinity if none)."""
        self.decode_pending()
        if self._latest is None or self._latest_at is None:
            return float("inf")
        return self._clock.age(self._latest.stamp, self._latest_at)


class Service:
    """Base class of every tokensteer service. See docs/runtime-api.md."""

    name: ClassVar[str] = "service"
    tick_hz: ClassVar[float] = 0.0
    """If > 0, `tick(now)` runs at this rate (wall clock) on the service thread."""
    clock_source: ClassVar[bool] = False
    """True for the service that publishes sim time (the sim); the others follow `keys.clock`."""
    clock_upstream: ClassVar[tuple[str, ...]] = ()
    """Services whose output this one acts on, in lockstep: `sync_upstream` makes sure what they
    published for a sim time has arrived (e.g. kinematics: the intent service)."""

    def __init__(self, settings: ServiceSettings) -> None:
        self.settings = settings
        self.keys: Keys = settings.keys
        self.instance = settings.instance
        self.log = get_logger(self.name, self.instance, settings.log_level)
        self.counters = Counters()
        self.clock: Clock = make_clock(settings.use_sim_time)
        """The time this service acts on (`clock.py`): sim time with `use_sim_time`, else the wall clock."""
        self._clock_in: Inbox[SimTime] | None = None
        self.session: zenoh.Session | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._inboxes: list[tuple[Inbox[Any], Callable[[Any], None] | None]] = []
        self._queries: collections.deque[tuple[float, zenoh.Query, int]] = collections.deque()  # bounded in _enqueue_query
        self._query_bytes = 0
        self._query_lock = threading.Lock()
        self._refusals: collections.deque[tuple[zenoh.Query, TokensteerError]] = collections.deque()
        self._reject_logged: dict[str, float] = {}
        self._servers: dict[str, tuple[type[Message] | None, Callable[..., Message]]] = {}
        self._max_wait: dict[str, float] = {}
        self._deferred: set[str] = set()
        self._keyed: set[str] = set()
        self._wake_at = float("inf")
        self._declared: list[Any] = []
        self._watchers: dict[str, zenoh.Publisher] = {}
        self._seq = 0
        self._started = time.monotonic()
        self._health_state = "starting"
        self._health_detail = ""
        self._thread: threading.Thread | None = None
        self._listen: list[str] = []

    # ----- for subclasses -------------------------------------------------------------------
    def setup(self) -> None:
        """Declare subscriptions, queryables and publishers. The session is open."""

    def tick(self, now: float) -> None:
        """Periodic work at `tick_hz`; `now` is `self.clock.now()` (sim time with `use_sim_time`)."""

    def teardown(self) -> None:
        """Release the service's own resources; called once before the session closes."""

    def poll(self) -> None:
        """Work to do whenever the loop wakes: after any arrival, `wake()`, tick or heartbeat."""

    def wake(self) -> None:
        """Wake the service loop now (safe from any thread): e.g. a worker thread queued work."""
        self._wake.set()

    def wake_in(self, seconds: float) -> None:
        """Wake the service loop within `seconds` (service thread): e.g. when a collection window closes."""
        self._wake_at = min(self._wake_at, time.monotonic() + max(0.0, seconds))

    def subscribe(self, key: str, model: type[M], handler: Callable[[M], None] | None = None, *, fifo: bool = False) -> Inbox[M]:
        """Receive `model` messages on `key`; `handler` (if any) runs on the service thread."""
        inbox: Inbox[M] = Inbox(key, model, fifo, self.counters, self._reject, self._wake, self.clock)
        self._inboxes.append((inbox, handler))
        self._declared.append(self._session().declare_subscriber(
            key, on_receive_thread(lambda s: inbox.push(s.payload.to_bytes(), str(s.key_expr)))))
        return inbox

    def serve(self, key: str, request_model: type[Message] | None, handler: Callable[..., Message | None], *,
              max_wait_s: float | None = None, deferred: bool = False, keyed: bool = False) -> None:
        """Answer queries on `key`: `handler(request)` (or `handler()` when request_model is None).

        `max_wait_s`: a query that waited longer than this for its turn (the service was busy) is
        answered `StaleError` at once instead of being handled — its asker has moved on, and
        handling it would only delay the queries behind it. `deferred`: `handler(request, pending)`
        returns nothing and the service answers later through `pending` (a `Pending`), e.g. once
        the batch the request joined has been decoded; a handler that raises is answered at once.
        `keyed`: the handler also gets `key=` the query's own key (a wildcard `key` serves several,
        e.g. every robot's)."""
        self._servers[key] = (request_model, handler)
        if keyed:
            self._keyed.add(key)
        if max_wait_s is not None:
            self._max_wait[key] = max_wait_s
        if deferred:
            if request_model is None:
                raise ValueError("a deferred queryable takes a request")
            self._deferred.add(key)
        self._declared.append(self._session().declare_queryable(key, on_receive_thread(self._enqueue_query)))

    def publish(self, key: str, message: Message) -> None:
        """Encode and put a message."""
        self._session().put(key, codec.encode(message))
        self.counters.add("out")

    def watched(self, key: str) -> bool:
        """Whether a subscriber anywhere matches `key` now (Zenoh's matching status, through the
        router too): what is costly to make and only ever read by a subscriber (the sim's camera
        images for viewers) need not be made for nobody."""
        publisher = self._watchers.get(key)
        if publisher is None:
            publisher = self._watchers[key] = self._session().declare_publisher(key)
            self._declared.append(publisher)
        return bool(publisher.matching_status.matching)

    @property
    def sender(self) -> str:
        """This service's name in the messages it sends (`name.instance`)."""
        return f"{self.name}.{self.instance}"[:64]

    def next_seq(self) -> int:
        """The next sequence number of this service's messages (one counter for all of them)."""
        self._seq += 1
        return self._seq

    def message(self, model: type[M], **fields: Any) -> M:
        """Build a message stamped now (this service's clock), with this service as sender and the next seq number."""
        return model(stamp=self.clock.now(), seq=self.next_seq(), sender=self.sender, **fields)

    def query(self, key: str, request: Message | None, reply_model: type[M], timeout_s: float = 1.0) -> M:
        """Ask the queryable on `key`; return its first valid reply or raise QueryError/DecodeError."""
        payload = None if request is None else codec.encode(request)
        replies = self._session().get(key, payload=payload, timeout=timeout_s)
        errors: list[str] = []
        for reply in replies:
            if reply.ok is not None:
                return codec.decode(reply.ok.payload.to_bytes(), reply_model)
            errors.append(reply.err.payload.to_bytes().decode("utf-8", "replace"))
        raise QueryError(f"no answer on {key} within {timeout_s}s" + (f": {'; '.join(errors)}" if errors else ""))

    def count(self, name: str, n: int = 1) -> None:
        self.counters.add(name, n)

    def sync_upstream(self, request: SimTime, keys: Keys | None = None) -> None:
        """Lockstep: ask each `clock_upstream` service (of `keys`' robot, default this service's) to
        catch up with `request.time`, then run the handlers of what has arrived. Its answer comes
        the way its messages do (same sender, same router, same receiver: in order), so everything
        it published for that time is in when this returns. An upstream that is not running is
        skipped at once (nobody serves its key)."""
        for name in self.clock_upstream:
            try:
                self.query((keys or self.keys).clock_sync(name), request, SimTime, timeout_s=self.settings.sync_timeout_s + 1.0)
            except (QueryError, DecodeError):
                self.counters.add("clock_sync_upstream_missed")
        self.process_pending()

    def process_pending(self) -> None:
        """Run the handlers of everything received so far, now (for a query handler that must
        act on what arrived before its query, such as a lockstep clock sync)."""
        self._apply_clock()
        for inbox, handler in self._inboxes:
            if handler is None:
                inbox.decode_pending()
                continue
            for msg in inbox.drain():
                self._guard(inbox.key, handler, msg)

    def set_health(self, state: str, detail: str = "") -> None:
        self._health_state, self._health_detail = state, detail

    # ----- lifecycle ------------------------------------------------------------------------
    def open(self) -> None:
        """Open the Zenoh session, call `setup()`, then declare the liveliness token."""
        self.session = zenoh.open(self.settings.zenoh.to_config())
        if isinstance(self.clock, SimClock) and not self.clock_source:
            self._clock_in = self.subscribe(self.keys.clock, SimTime)
        self.setup()
        # Declared last, so that "alive" means every subscriber and queryable is in place.
        self._declared.append(self.session.liveliness().declare_token(self.keys.alive(self.name, self.instance)))
        self._health_state = "ok"
        self._listen = self.listen_locators() if self.settings.zenoh.listen else []
        self.log.info("started", extra={"listen": self._listen, "namespace": self.keys.namespace})

    def run(self) -> int:
        """Run in the foreground until SIGTERM/SIGINT or `close()`. Returns the exit code.
        `kill -USR1 <pid>` writes every thread's stack to stderr (the service's log): how to see
        where a service that stopped beating is stuck."""
        if threading.current_thread() is threading.main_thread():
            on_stop_signals(self.stop)
            faulthandler.register(signal.SIGUSR1, all_threads=True)
        try:
            self.open()
            self._loop()
        finally:
            self.close()
        return 0

    def stop(self) -> None:
        """Ask the service loop to end (safe from any thread or a signal handler)."""
        self._stop.set()
        self._wake.set()

    def close(self) -> None:
        """Stop the loop, undeclare everything and close the session. Idempotent."""
        self.stop()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=10)
        if self.session is None:
            return
        self._health_state = "stopping"
        try:
            self.teardown()
        finally:
            for entity in reversed(self._declared):
                try:
                    entity.undeclare()
                except Exception:  # already gone with a closing session
                    pass
            self._declared.clear()
            self._watchers.clear()
            session, self.session = self.session, None
            session.close()
            self.log.info("stopped", extra={"counters": self.counters.snapshot()})

    def __enter__(self) -> "Service":
        try:
            self.open()
        except BaseException:  # e.g. setup() refused to start: release the session it opened
            self.close()
            raise
        self._thread = threading.Thread(target=self._loop, name=f"{self.name}-loop", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def loop_alive(self) -> bool:
        """The service loop runs (started with `with`, not yet ended)."""
        return self._thread is not None and self._thread.is_alive()

    def listen_locators(self) -> list[str]:
        """Where this session listens (read back from the admin space; port 0 resolved)."""
        session = self._session()
        for reply in session.get(f"@/{session.zid()}/{self.settings.zenoh.mode}", timeout=1.0):
            if reply.ok is not None:
                import json

                return list(json.loads(reply.ok.payload.to_string()).get("locators", []))
        return []

    # ----- internals ------------------------------------------------------------------------
    def _session(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError(f"{self.name}: the session is not open")
        return self.session

    def _reject(self, key: str, exc: DecodeError) -> None:
        """Count a malformed payload; log it, at most once a second per key (a flood must not flood the log)."""
        self.counters.add("rejected")
        now = time.monotonic()
        if now - self._reject_logged.get(key, -1.0) >= 1.0:
            self._reject_logged[key] = now
            self.log.warning("rejected", extra={"key": key, "reason": str(exc)[:300]})

    def _enqueue_query(self, query: zenoh.Query) -> None:
        """Zenoh callback side: queue the query, or queue its refusal (oversized, or too much
        waiting) for the service thread to answer. Never a reply from here: a reply can block on a
        congested link, and a blocked receive thread can deadlock the link it is reading."""
        size = len(query.payload) if query.payload is not None else 0
        refusal: TokensteerError | None = None
        with self._query_lock:
            if size > codec.MAX_MESSAGE_BYTES:
                refusal = DecodeError(f"payload of {size} bytes is over the {codec.MAX_MESSAGE_BYTES}-byte limit")
            elif len(self._queries) >= FIFO_DEPTH or self._query_bytes + size > FIFO_BYTES:
                refusal = BusyError(f"{self.name} has {len(self._queries)} queries ({self._query_bytes} bytes) waiting")
            if refusal is None:
                self._queries.append((time.monotonic(), query, size))
                self._query_bytes += size
            elif len(self._refusals) < REFUSAL_DEPTH:
                self._refusals.append((query, refusal))
            else:  # beyond even that: unanswered, counted (the caller's own deadline ends its wait)
                self.counters.add("unanswered")
        self._wake.set()

    def _next_query(self) -> tuple[float, zenoh.Query] | None:
        """The oldest queued query and when it arrived (None when none is waiting)."""
        with self._query_lock:
            if not self._queries:
                return None
            arrived, query, size = self._queries.popleft()
            self._query_bytes -= size
            return arrived, query

    def _loop(self) -> None:
        period = 1.0 / self.tick_hz if self.tick_hz > 0 else None
        next_tick = time.monotonic()
        next_beat = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if next_beat <= now:
                self._heartbeat()
                next_beat = now + self.settings.heartbeat_s
            if period is not None and next_tick <= now:
                self._apply_clock()
                self._guard("tick", self.tick, self.clock.now())
                next_tick = max(next_tick + period, time.monotonic())
            self._dispatch()
            self._guard("poll", self.poll)
            deadline = min(next_beat, next_tick) if period is not None else next_beat
            deadline, self._wake_at = min(deadline, self._wake_at), float("inf")
            timeout = max(0.0, deadline - time.monotonic())
            if self._wake.wait(timeout):
                self._wake.clear()

    def _apply_clock(self) -> None:
        """Follow the sim's clock to its newest time (before anything that may read it)."""
        if self._clock_in is not None and isinstance(self.clock, SimClock):
            latest = self._clock_in.latest()
            if latest is not None:
                self.clock.advance(latest.time)

    def _dispatch(self) -> None:
        self._apply_clock()  # first: a query or message that arrived after a tick sees its time
        while self._refusals:
            query, refusal = self._refusals.popleft()
            if isinstance(refusal, DecodeError):
                self._reject(str(query.key_expr), refusal)
            else:
                self.counters.add("busy")
            self._reply_error(query, refusal)
            query.drop()
        while (queued := self._next_query()) is not None:
            self._answer(*queued)
        for inbox, handler in self._inboxes:
            if handler is None:
                inbox.decode_pending()  # polled by the service: validate and count now, keep for later
                continue
            for msg in inbox.drain():
                self._guard(inbox.key, handler, msg)

    def _answer(self, arrived: float, query: zenoh.Query) -> None:
        """Answer one query: the handler's reply, or an error reply `<ErrorType>: <text>` — never silence."""
        key = str(query.key_expr)
        served = next((k for k in self._servers if zenoh.KeyExpr(k).intersects(query.key_expr)), None)
        try:
            if served is None:
                raise QueryError(f"nothing serves {key}")
            request_model, handler = self._servers[served]
            kw = {"key": key} if served in self._keyed else {}
            waited = time.monotonic() - arrived
            if waited > self._max_wait.get(served, float("inf")):
                self.counters.add("stale_queries")
                raise StaleError(f"waited {waited:.3f} s for its turn (limit {self._max_wait[served]} s): not handled")
            if request_model is None:
                if query.payload is not None and len(query.payload.to_bytes()) > 0:
                    raise DecodeError(f"query on {key} takes no payload")
                reply = handler(**kw)
            else:
                if query.payload is None:
                    raise DecodeError(f"query on {key} needs a {request_model.TYPE} payload")
                request = codec.decode(query.payload.to_bytes(), request_model)
                self.counters.add("in")
                if served in self._deferred:
                    pending = Pending(self, query, arrived)
                    try:
                        handler(request, pending, **kw)
                    except Exception as exc:
                        pending.fail(exc)
                    return  # `pending` ends the query
                reply = handler(request, **kw)
        except Exception as exc:
            self._finish(query, exc)
            return
        self._finish(query, reply)

    def _finish(self, query: zenoh.Query, answer: Message | Exception) -> None:
        """Reply to a query (a message, or an error `<ErrorType>: <text>`: never silence) and end it."""
        key = str(query.key_expr)
        try:
            if isinstance(answer, Exception):
                if isinstance(answer, DecodeError):
                    self._reject(key, answer)
                elif isinstance(answer, TokensteerError):
                    self.counters.add("refused")
                    self.log.warning("refused", extra={"key": key, "reason": str(answer)[:300]})
                else:
                    self.counters.add("errors")
                    self.log.error("handler failed", exc_info=answer, extra={"key": key})
                self._reply_error(query, answer)
                return
            try:
                query.reply(query.key_expr, codec.encode(answer))
                self.counters.add("replies")
            except Exception as exc:  # e.g. a reply that is not a valid message: an error reply instead
                self.counters.add("errors")
                self.log.exception("reply failed", extra={"key": key})
                self._reply_error(query, exc)
        finally:
            query.drop()

    def _reply_error(self, query: zenoh.Query, exc: Exception) -> None:
        try:
            query.reply_err(f"{type(exc).__name__}: {exc}"[:MAX_ERROR_TEXT])
        except Exception:  # the caller gave up (timeout) or the session is closing
            self.counters.add("reply_failed")

    def _guard(self, what: str, fn: Callable[..., Any], *args: Any) -> None:
        """Run a handler; a typed rejection is counted, a bug is logged, neither stops the service."""
        try:
            fn(*args)
        except TokensteerError as exc:
            self.counters.add("refused")
            self.log.warning("refused", extra={"where": what, "error": type(exc).__name__, "reason": str(exc)[:300]})
        except Exception:
            self.counters.add("errors")
            self.log.exception("handler failed", extra={"where": what})

    def _heartbeat(self) -> None:
        counters = self.counters.snapshot()
        health = self.message(
            ServiceHealth,
            service=self.name,
            instance=self.instance,
            state=self._health_state,
            uptime_s=time.monotonic() - self._started,
            counters=counters,
            listen=self._listen,
            keys=[inbox.key for inbox, _ in self._inboxes],
            served=list(self._servers),
            detail=self._health_detail[:512],
        )
        try:
            self._session().put(self.keys.health(self.name, self.instance), codec.encode(health))
        except Exception:
            self.log.exception("heartbeat failed")
