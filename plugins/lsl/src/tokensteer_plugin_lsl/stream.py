"""Finding one LSL stream by its settings and opening an inlet on it, checked."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import pylsl

from .channels import ChannelMap, ResolvedMap, StreamFormatError

FORMATS = {pylsl.cf_float32: "float32", pylsl.cf_double64: "double64", pylsl.cf_string: "string",
           pylsl.cf_int32: "int32", pylsl.cf_int16: "int16", pylsl.cf_int8: "int8", pylsl.cf_int64: "int64"}


@dataclass(frozen=True)
class StreamQuery:
    """Which stream to read: any of name, type and source id (all that are given must match)."""

    name: str | None = None
    type: str | None = None
    source_id: str | None = None

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> StreamQuery:
        values = {k: (str(options[k]) if options.get(k) not in (None, "") else None) for k in ("name", "type", "source_id")}
        for key, value in values.items():
            if value is not None and ("'" in value or '"' in value):
                raise ValueError(f"stream {key} {value!r} may not contain quotes")
        return cls(**values)

    @property
    def empty(self) -> bool:
        return self.name is None and self.type is None and self.source_id is None

    def predicate(self) -> str:
        """The XPath predicate liblsl resolves by."""
        parts = [f"{k}='{v}'" for k, v in (("name", self.name), ("type", self.type), ("source_id", self.source_id)) if v]
        return " and ".join(parts)

    def __str__(self) -> str:
        return self.predicate() or "<any stream>"


def resolve(query: StreamQuery, timeout_s: float) -> pylsl.StreamInfo | None:
    """The one stream matching `query`, None if none answers within `timeout_s`.

    Raises StreamFormatError when several streams match: steering must come from a stream the
    settings name unambiguously."""
    found = pylsl.resolve_bypred(query.predicate(), 1, timeout_s)
    uids = {info.uid() for info in found}
    if len(uids) > 1:
        names = "; ".join(f"{i.name()} ({i.type()}, source_id {i.source_id() or '-'}, host {i.hostname()})" for i in found)
        raise StreamFormatError(f"{len(uids)} streams match {query}: {names}; say which by source_id")
    return found[0] if found else None


def labels(info: pylsl.StreamInfo) -> list[str | None]:
    """Channel labels from the stream's description (`desc/channels/channel/label`), None where absent."""
    out: list[str | None] = []
    ch = info.desc().child("channels").child("channel")
    while not ch.empty() and len(out) < info.channel_count():
        out.append(ch.child_value("label") or None)
        ch = ch.next_sibling()
    return out + [None] * (info.channel_count() - len(out))


@dataclass
class OpenStream:
    """An inlet on a checked stream and how its channels map."""

    inlet: pylsl.StreamInlet
    info: pylsl.StreamInfo
    channels: ResolvedMap

    def describe(self) -> dict[str, Any]:
        return {"stream": self.info.name(), "type": self.info.type(), "source_id": self.info.source_id(),
                "uid": self.info.uid(), "host": self.info.hostname(), "channels": self.info.channel_count(),
                "rate_hz": self.info.nominal_srate()}


def open_stream(found: pylsl.StreamInfo, mapping: ChannelMap, timeout_s: float, buffer_s: int) -> OpenStream:
    """Open an inlet on `found`, read its full description and check the channels against `mapping`.

    Raises StreamFormatError (wrong channel count, format or labels) or TimeoutError (the stream
    did not answer within `timeout_s`). The inlet does not recover by itself: a lost stream raises
    pylsl's LostError, so the plugin can say so and resolve again."""
    fmt = FORMATS.get(found.channel_format(), f"format {found.channel_format()}")
    if fmt == "string":
        mapping.resolve(found.channel_count(), fmt, [])  # raises: not numeric
    inlet = pylsl.StreamInlet(found, max_buflen=buffer_s, recover=False)
    try:
        info = inlet.info(timeout_s)
        channels = mapping.resolve(info.channel_count(), fmt, labels(info))
        inlet.open_stream(timeout_s)
    except BaseException:
        inlet.close_stream()
        raise
    return OpenStream(inlet, info, channels)
