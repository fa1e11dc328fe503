"""Structured logging: one JSON object per line on stderr, with the service and instance."""

from __future__ import annotations

import json
import logging
import sys

_RESERVED = set(vars(logging.LogRecord("", 0, "", 0, "", (), None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """Formats a record as JSON; `extra={...}` fields become top-level keys."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "t": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        out.update({k: v for k, v in vars(record).items() if k not in _RESERVED})
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class _MergingAdapter(logging.LoggerAdapter):
    """Keeps the call's own `extra` fields as well as the adapter's."""

    def process(self, msg, kwargs):  # type: ignore[override]
        kwargs["extra"] = {**(self.extra or {}), **kwargs.get("extra", {})}
        return msg, kwargs


def get_logger(service: str, instance: str, level: str = "INFO") -> logging.LoggerAdapter:
    """A logger that tags every line with `service` and `instance`."""
    logger = logging.getLogger(f"tokensteer.{service}")
    if not any(isinstance(h.formatter, JsonFormatter) for h in logger.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(JsonFormatter())
        logger.addHandler(handler)
        logger.propagate = False
    logger.setLevel(level)
    return _MergingAdapter(logger, {"service": service, "instance": instance})

