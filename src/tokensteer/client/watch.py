"""What a client hears of its episodes: a stream of decoded messages, and one episode watched to its end."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from tokensteer_proto import codec
from tokensteer_proto.errors import DecodeError
from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import DecodeTrace, DirectionIntent, EpisodeEvent, Message, RobotState
from tokensteer_proto.runtime import on_receive_thread

from .settings import END_KINDS, TRACE_SETTLE_S

TOPICS = ("state", "trace", "events", "intent")
"""What a stream can carry: the sim's robot states, the policy's decode traces, the sim's episode
events, the intent service's direction."""


def _topic_keys(keys: Keys) -> dict[str, tuple[str, type[Message]]]:
    return {"state": (keys.robot_state, RobotState), "trace": (keys.policy_trace, DecodeTrace),
            "events": (keys.sim_events, EpisodeEvent), "intent": (keys.intent_direction, DirectionIntent)}


class EpisodeStream:
    """Subscriptions whose samples are decoded on the caller's thread (the Zenoh callbacks only
    enqueue). Malformed payloads are skipped and counted (`rejected`). Declared before a command
    is sent, a stream hears everything that command causes: the router handles this session's
    declarations and queries in order."""

    def __init__(self, session: zenoh.Session, keys: Keys, topics: Iterable[str] = ("state", "trace", "events")) -> None:
        known = _topic_keys(keys)
        wanted = list(topics)
        unknown = sorted(set(wanted) - set(known))
        if unknown:
            raise ValueError(f"unknown topics {unknown}; known: {list(TOPICS)}")
        self._models = {known[t][0]: known[t][1] for t in wanted}
        self._inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
        # on the receive thread: the stream keeps the order the messages arrived in (a sim's
        # states before its end event), which one Python thread per subscription would not
        self._subs = [session.declare_subscriber(key, on_receive_thread(lambda s: self._inbox.put((str(s.key_expr), s.payload.to_bytes()))))
                      for key in self._models]
        self.rejected = 0
        """Payloads that did not decode as their key's message."""

    def _decode(self, key: str, payload: bytes) -> Message | None:
        try:
            return codec.decode(payload, self._models[key])
        except (DecodeError, KeyError):
            self.rejected += 1
            return None

    def get(self, timeout_s: float) -> Message | None:
        """The next message, waiting at most `timeout_s`; None when none came."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                key, payload = self._inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                return None
            msg = self._decode(key, payload)
            if msg is not None:
                return msg

    def drain(self) -> list[Message]:
        """Every message that has arrived, without waiting."""
        out = []
        while True:
            try:
                key, payload = self._inbox.get_nowait()
            except queue.Empty:
                return out
            msg = self._decode(key, payload)
            if msg is not None:
                out.append(msg)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs = []

    def __enter__(self) -> "EpisodeStream":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class EpisodeWatch:
    """What one episode did, as heard over Zenoh."""

    started: EpisodeEvent
    states: list[RobotState] = field(default_factory=list)
    traces: list[DecodeTrace] = field(default_factory=list)
    end: EpisodeEvent | None = None
    """The event that ended it (None: no end before the deadline)."""
    recorded: Path | None = None
    """Where the sim recorded it (when it records)."""

    @property
    def episode_id(self) -> str:
        return self.started.episode_id

    @property
    def decodes(self) -> int:
        """Decodes the episode had, by the sim's count (valid chunks and the invalid ones it held for)."""
        return int((self.end.detail.get("chunks", 0) or 0) if self.end is not None else 0)

    @property
    def forced_tokens(self) -> int:
        return int(sum(int(t.forced.sum()) for t in self.traces))

    @property
    def total_tokens(self) -> int:
        return int(sum(len(t.ids) for t in self.traces))


def watch(stream: EpisodeStream, started: EpisodeEvent, deadline_s: float, *, until_recorded: bool = False,
          on_event: Callable[[EpisodeEvent], None] | None = None) -> EpisodeWatch:
    """Collect `started`'s states, traces and events until it ends (and, with `until_recorded`,
    until the sim says where it recorded it), or `deadline_s` passes. After the end, its last
    traces are awaited: until the sim's decode count is reached, at most `TRACE_SETTLE_S`."""
    out = EpisodeWatch(started)
    deadline = time.monotonic() + deadline_s
    settle_until: float | None = None
    while True:
        now = time.monotonic()
        if now >= deadline or (settle_until is not None and now >= settle_until):
            return out
        msg = stream.get(min(0.1, deadline - now))
        if msg is None or getattr(msg, "episode_id", None) != started.episode_id:
            continue
        if isinstance(msg, RobotState):
            out.states.append(msg)
        elif isinstance(msg, DecodeTrace):
            out.traces.append(msg)
            if out.end is not None and not until_recorded and len(out.traces) >= out.decodes:
                settle_until = time.monotonic() + 0.05
        elif isinstance(msg, EpisodeEvent):
            if on_event is not None:
                on_event(msg)
            if msg.kind in END_KINDS and out.end is None:
                out.end = msg
                if not until_recorded:
                    settle_until = time.monotonic() + (0.05 if len(out.traces) >= out.decodes else TRACE_SETTLE_S)
            elif msg.kind == "recorded" and until_recorded:
                out.recorded = Path(str(msg.detail["path"]))
                return out
