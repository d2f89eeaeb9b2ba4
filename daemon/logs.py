"""Structured log lines: ``time level event key=value ...``, one event per line.

journald keeps them as they are and ``grep event=imu.disconnected`` finds every unplug, so each
event has a stable dotted name and its details as fields rather than prose.
"""

from __future__ import annotations

import logging
import sys
import time


def _quote(v) -> str:
    s = f"{v:.4g}" if isinstance(v, float) else str(v)
    if not s or any(c in s for c in ' ="\n\t'):
        s = '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return s


class KeyValueFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        t = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z"
        fields = getattr(record, "fields", None)
        event = getattr(record, "event", None)
        parts = [t, f"level={record.levelname.lower()}"]
        if event:
            parts.append(f"event={event}")
            if record.msg and record.msg != event:
                parts.append(f"msg={_quote(record.getMessage())}")
        else:
            parts.append(f"logger={record.name}")
            parts.append(f"msg={_quote(record.getMessage())}")
        if fields:
            parts.extend(f"{k}={_quote(v)}" for k, v in fields.items())
        line = " ".join(parts)
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def setup_logging(level: str = "info") -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(KeyValueFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper(), logging.INFO))


def log_event(logger: logging.Logger, level: str, event: str, message: str = "", **fields) -> None:
    logger.log(getattr(logging, level.upper(), logging.INFO), message or event,
               extra={"event": event, "fields": fields})


class EventLog:
    """The event bus's log listener: each event as one ``event=<name> key=value ...`` line."""

    def __init__(self, logger: logging.Logger):
        self.logger = logger

    def on_event(self, event) -> None:
        log_event(self.logger, event.level, event.name, **event.fields())
