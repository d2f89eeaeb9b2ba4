"""Structured log lines: ``time level event key=value ...``, one event per line.

journald keeps them as they are and ``grep event=imu.disconnected`` finds every unplug, so each
event has a stable dotted name and its details as fields rather than prose.

Under systemd each line starts with its syslog priority, ``<3>`` error, ``<4>`` warning, ``<6>`` info,
``<7>`` debug (sd-daemon(3)): journald takes the prefix off and files the line at that priority, so
``journalctl -u slopemap -p warning`` shows the warnings and errors only. The daemon knows it writes
to the journal from ``JOURNAL_STREAM`` (``DEVICE:INODE`` of the journal's stream, systemd.exec(5)),
checked against its own stderr so a child that inherits the variable but writes into a pipe or a file
prints no prefixes; ``slopemap run --syslog-prefix yes|no`` decides it by hand.
"""

from __future__ import annotations

import logging
import os
import sys
import time

SYSLOG_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}
"""Python's levels as syslog priorities (sd-daemon(3)'s SD_CRIT … SD_DEBUG)."""


def syslog_priority(levelno: int) -> int:
    """The syslog priority of a Python level (a level between two takes the less severe one's)."""
    return next((p for lvl, p in sorted(SYSLOG_PRIORITY.items(), reverse=True) if levelno >= lvl), 7)


def writes_to_journal(stream=None, environ=None) -> bool:
    """Whether `stream` (stderr) is the journal's stream that systemd named in ``JOURNAL_STREAM``."""
    value = (os.environ if environ is None else environ).get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(x) for x in value.split(":"))
        st = os.fstat((stream or sys.stderr).fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


def print_problem(text, priority: int = 3, stream=None) -> None:
    """A command's error (``<3>``) or warning (``<4>``) for a person, on stderr; under the journal each line
    carries its priority, so ``journalctl -p err`` shows why ``check-config`` (the unit's ExecStartPre)
    refused to start the service."""
    stream = stream or sys.stderr
    lines = str(text).split("\n")
    if writes_to_journal(stream):
        lines = [f"<{priority}>{line}" for line in lines]
    print("\n".join(lines), file=stream, flush=True)


_GLOG = {"I": logging.INFO, "W": logging.WARNING, "E": logging.ERROR, "F": logging.CRITICAL}


def child_line_level(line: str) -> int:
    """The level of a line a pipeline child wrote on stderr: COLMAP's glog letter (``W20261216 …``), a
    Python traceback or error, a Python warning; info for anything else."""
    s = line.lstrip()
    if len(s) > 5 and s[0] in _GLOG and s[1:5].isdigit():
        return _GLOG[s[0]]
    head = s.split(":", 1)[0].split(" ", 1)[0]
    if s.startswith("Traceback") or head.endswith(("Error", "Exception")) or head in ("ERROR", "CRITICAL", "FATAL"):
        return logging.ERROR
    if head.endswith("Warning") or head == "WARNING":
        return logging.WARNING
    return logging.INFO


def _quote(v) -> str:
    s = f"{v:.4g}" if isinstance(v, float) else str(v)
    if not s or any(c in s for c in ' ="\n\t'):
        s = '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    return s


class KeyValueFormatter(logging.Formatter):
    """``time level=… event=… key=value …``; with `syslog_prefix`, every line of it starts ``<priority>``."""

    def __init__(self, syslog_prefix: bool = False):
        super().__init__()
        self.syslog_prefix = syslog_prefix

    def format(self, record: logging.LogRecord) -> str:
        line = self._format(record)
        if not self.syslog_prefix:
            return line
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + part for part in line.split("\n"))

    def _format(self, record: logging.LogRecord) -> str:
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


def setup_logging(level: str = "info", syslog_prefix: str = "auto") -> None:
    """Key=value lines on stderr; `syslog_prefix` "auto" (under the journal, `writes_to_journal`), "yes" or "no"."""
    handler = logging.StreamHandler(sys.stderr)
    prefix = writes_to_journal(sys.stderr) if syslog_prefix == "auto" else syslog_prefix == "yes"
    handler.setFormatter(KeyValueFormatter(syslog_prefix=prefix))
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
