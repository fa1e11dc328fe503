"""The lsl intent plugin: a decoded velocity from a Lab Streaming Layer stream steers the robot."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any

import pylsl

from tokensteer_intent.errors import PluginError
from tokensteer_intent.plugin import IntentInput, PluginContext

from .channels import StreamFormatError
from .convert import ChunkConverter
from .settings import LslSettings
from .stream import OpenStream, open_stream, resolve
from .timing import StampMapper


class LslPlugin:
    """Reads a velocity stream (a cursor decoder's output) from LSL and yields continuous samples.

    Options (`TOKENSTEER_PLUGIN_OPTIONS__LSL__<OPTION>`), see `docs/intent.md` for the full table:
        name, type, source_id   which stream (at least one; all that are given must match)
        x, y, z                 channel index or label of each axis, `-` flips (default x=0, y=1, no z)
        gate, confidence, counter  optional channels: steer only while gate >= gate_threshold;
                                the sample's confidence in [0, 1]; a sample counter (gaps = lost)
        channel_count           the stream must have exactly this many channels
        frame, units, scale     base|screen, normalized|m/s, a factor on every axis
        resolve_timeout_s       how long start() waits for the stream (5)
        max_future_s, max_age_s timestamps beyond now + 0.1 s or older than 0.5 s do not steer
        stall_s                 silence that counts as a stall (default: 5 sample periods)
        max_rate_hz             at most this many samples a second go on, each the mean of those
                                since the last (50; 0: every sample)

    At start the stream must be there and readable as a velocity, else `PluginError` and nothing
    is published. Afterwards nothing that goes wrong moves the robot: a stall or a lost stream
    yields a release (and the plugin resolves the stream again, logging it); a sample with a
    non-finite value, a confidence outside [0, 1] or a timestamp too far off is dropped, counted
    and, at the first of a run, answered with a release. Counters are logged every `stats_s`.
    """

    SELFTEST_OPTIONS = None  # needs an LSL outlet: plugins/lsl/tests run it against real ones

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.settings = LslSettings.from_options(options)  # no I/O here
        self._closed = threading.Event()
        self._stream: OpenStream | None = None
        self._converter: ChunkConverter | None = None
        self.context: PluginContext | None = None
        rate = self.settings.max_rate_hz
        self._pull = {"timeout": 1.0 / rate} if rate else {"timeout": 0.05, "min_samples": 1}
        """One pull per send period (a 1 kHz stream costs 50 pulls a second, not 1,000), or at
        once for every sample when every sample is sent on."""

    # ----- lifecycle --------------------------------------------------------------------------
    def start(self, context: PluginContext) -> None:
        """Resolve the stream and check it; raise PluginError if it is missing or unreadable."""
        self.context = context
        s = self.settings
        if s.query.empty:
            raise PluginError(context.name, "say which LSL stream to read: set name, type or source_id")
        try:
            found = resolve(s.query, s.resolve_timeout_s)
            if found is None:
                raise PluginError(context.name, f"no LSL stream {s.query} within {s.resolve_timeout_s} s "
                                                f"(LSLAPICFG={_config()})")
            self._open(found)
        except StreamFormatError as exc:
            raise PluginError(context.name, f"LSL stream {s.query}: {exc}") from exc
        except (pylsl.util.TimeoutError, pylsl.util.LostError) as exc:
            raise PluginError(context.name, f"LSL stream {s.query} did not answer: {exc}") from exc

    def close(self) -> None:
        """Stop reading (idempotent; the inlet is closed by the reading thread)."""
        self._closed.set()

    # ----- the reading thread -----------------------------------------------------------------
    def samples(self) -> Iterator[IntentInput]:
        """Pull chunks as they arrive; release on a stall or a loss; resolve again after a loss."""
        try:
            yield from self._read()
        finally:
            self._close_inlet()
            if self._converter is not None:
                self._log_stats("final")

    def _read(self) -> Iterator[IntentInput]:
        next_stats = time.monotonic() + self.settings.stats_s
        last_data = time.monotonic()
        stalled = False
        while not self._closed.is_set() and not self._stopping():
            if self._stream is None:
                if not self._reopen():
                    continue
                last_data, stalled = time.monotonic(), False
            stream, conv = self._stream, self._converter
            assert stream is not None and conv is not None
            try:
                rows, timestamps = stream.inlet.pull_chunk(**self._pull, max_samples=4096, as_numpy=True)
                conv.stamps.correction = stream.inlet.time_correction(timeout=0.0)
            except pylsl.util.LostError:
                self._warn("stream lost; resolving it again", **stream.describe())
                yield from self._drain(conv.release("stream lost"))
                self._close_inlet()
                continue
            except pylsl.util.TimeoutError:
                rows, timestamps = None, ()
            now = time.monotonic()
            if len(timestamps):
                if stalled:
                    self._info("stream resumed", silent_s=round(now - last_data, 3))
                last_data, stalled = now, False
                conv.stamps.refresh()
                yield from self._drain(conv.convert(rows, timestamps))
            elif not stalled and now - last_data > self.settings.stall_for(stream.info.nominal_srate()):
                stalled = True
                self._warn("stream stalled: no sample for %.3f s" % (now - last_data), **stream.describe())
                yield from self._drain(conv.release("stream stalled"))
            if now >= next_stats:
                next_stats = now + self.settings.stats_s
                self._log_stats("stats")

    def _drain(self, items: Iterator[IntentInput | tuple[str, str]]) -> Iterator[IntentInput]:
        for item in items:
            if isinstance(item, tuple):
                self._warn(f"samples refused: {item[1]}")
            else:
                yield item

    def _open(self, found: pylsl.StreamInfo) -> None:
        s = self.settings
        stream = open_stream(found, s.channels, s.resolve_timeout_s, s.buffer_s)
        correction = stream.inlet.time_correction(timeout=s.resolve_timeout_s)
        stamps = StampMapper(s.max_future_s, s.max_age_s, pylsl.local_clock, correction=correction)
        if self._converter is not None:  # keep counting, and never go back before the last stamp
            stamps.last = self._converter.stamps.last
            self._converter = ChunkConverter(s, stream.channels, stamps, self._converter.counts)
        else:
            self._converter = ChunkConverter(s, stream.channels, stamps)
        self._stream = stream
        self._info("stream open", time_correction_s=round(correction, 6), **stream.describe())

    def _reopen(self) -> bool:
        """After a loss: look for the stream again (`retry_s` a try). A replacement that cannot
        be read as the velocity is a PluginError: the plugin ends rather than guess."""
        try:
            found = resolve(self.settings.query, self.settings.retry_s)
            if found is None:
                return False
            self._open(found)
        except StreamFormatError as exc:
            raise PluginError(self._name(), f"LSL stream {self.settings.query} came back unreadable: {exc}") from exc
        except (pylsl.util.TimeoutError, pylsl.util.LostError) as exc:
            self._warn(f"stream did not answer: {exc}")
            return False
        return True

    def _close_inlet(self) -> None:
        if self._stream is not None:
            stream, self._stream = self._stream, None
            try:
                stream.inlet.close_stream()
            except Exception:  # closing a lost inlet: nothing more to release
                pass

    # ----- reporting --------------------------------------------------------------------------
    def _stopping(self) -> bool:
        return self.context is not None and self.context.stop.is_set()

    def _name(self) -> str:
        return self.context.name if self.context is not None else "lsl"

    def _info(self, msg: str, **extra: Any) -> None:
        if self.context is not None:
            self.context.log.info(msg, extra={"plugin": self._name(), **extra})

    def _warn(self, msg: str, **extra: Any) -> None:
        if self.context is not None:
            self.context.log.warning(msg, extra={"plugin": self._name(), **extra})

    def _log_stats(self, what: str) -> None:
        conv = self._converter
        assert conv is not None
        self._info(f"lsl {what}", **dict(conv.counts), **{f"stamp_{k}": v for k, v in conv.stamps.counts.items()})


def _config() -> str:
    import os

    from .loopback import ENV

    return os.environ.get(ENV, "unset")
