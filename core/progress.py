"""Progress on the command line: tqdm bars on a terminal, plain lines anywhere else.

A bar redraws one line with carriage returns, which is right for a person at a terminal and wrong
for a log file, a pipe or the journal (a screenful of ``\\r`` fragments). So each display asks
whether its stream is a terminal: if so it draws tqdm bars, if not it writes whole lines, at most
one every `interval_s` per task, plus the start and end of each. Both go to stderr by default, so
stdout keeps only the command's result.

`StageProgress` is the pipeline's progress callback (``progress(stage, fraction, message)``, see
`pipeline.stages`); `CountProgress` counts things of a known total (photos rendered, bytes fetched).
A stage that reports nothing while it runs (COLMAP's matching is one call) still shows its time: the
bar's clock ticks every second on a terminal, and a plain line says it is still running every
`heartbeat_s`.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import TextIO

__all__ = ["CountProgress", "StageProgress", "is_terminal"]


def is_terminal(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or not a file
        return False


def _tqdm():
    from tqdm import tqdm

    return tqdm


DEFAULT_SHAPE = (80, 24)
"""The (columns, rows) drawn in on a terminal that reports none: a pty without a window size reports 0 × 0,
and tqdm then draws nothing (no width for the bar, and every bar counted as below a 0-row screen)."""


def bar_shape(stream: TextIO) -> dict:
    """tqdm's ``ncols``/``nrows`` for `stream`: the terminal's own size, `DEFAULT_SHAPE` where it says 0;
    {} (tqdm's own choice) for a stream that is not a terminal's file."""
    try:
        size = os.get_terminal_size(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return {}
    return {"ncols": size.columns or DEFAULT_SHAPE[0], "nrows": size.lines or DEFAULT_SHAPE[1]}


@dataclass
class _Open:
    name: str
    t0: float
    last_line: float
    bar: object | None = None
    finished: str | None = None
    """The message of the stage's last report at 1 (its time, from the runner): written when the next
    report comes, as a stage may itself report 1 ("16/16 photos") before the runner's own end."""


@dataclass
class StageProgress:
    """``progress(stage, fraction, message)`` for `slopemap process`: a bar per stage, or lines.

    Plain lines: ``[stage] start``, ``[stage] 40% 5/16 photos`` (at most one per `interval_s`),
    ``[stage] still running, 20 s`` (every `heartbeat_s` without news), ``[stage] done 3.2 s``.
    A stage that opens inside another (``sfm`` holds ``features``, ``matching``…) turns its parent's
    bar into a line, so a terminal shows one bar at a time."""

    stream: TextIO = field(default_factory=lambda: sys.stderr)
    bars: bool | None = None
    """None: bars when `stream` is a terminal."""
    interval_s: float = 5.0
    heartbeat_s: float = 15.0
    _open: list[_Open] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _stop: threading.Event = field(default_factory=threading.Event)
    _ticker: threading.Thread | None = None

    def __post_init__(self) -> None:
        if self.bars is None:
            self.bars = is_terminal(self.stream)
        self._ticker = threading.Thread(target=self._tick, name="progress", daemon=True)
        self._ticker.start()

    def __call__(self, stage: str, frac: float, msg: str = "") -> None:
        with self._lock:
            self._flush_finished(keep=stage if frac >= 1.0 else None)
            if stage == "done":
                self._close_all()
                self._line(f"[done] {msg}".rstrip())
            elif frac <= 0.0 and self._find(stage) is None:
                self._start(stage, msg)
            elif frac >= 1.0:
                self._finish(stage, msg)
            else:
                self._update(stage, frac, msg)

    def close(self) -> None:
        self._stop.set()
        if self._ticker is not None and self._ticker is not threading.current_thread():
            self._ticker.join(timeout=2)
        with self._lock:
            self._close_all()

    def __enter__(self) -> "StageProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- inside the lock --------------------------------------------------------------------------------

    def _line(self, text: str) -> None:
        if self.bars:
            _tqdm().write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def _start(self, stage: str, msg: str) -> None:
        now = time.monotonic()
        parent = self._running()
        if self.bars and parent is not None and parent.bar is not None:
            parent.bar.leave = False
            parent.bar.close()
            parent.bar = None
            self._line(f"[{parent.name}] …")
        entry = _Open(stage, now, now)
        if self.bars:
            # tqdm gives {postfix} its own leading ", ".
            entry.bar = _tqdm()(total=100, desc=f"{stage:>10}", file=self.stream, leave=True,
                                **bar_shape(self.stream),
                                bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed}{postfix}")
            if msg:
                entry.bar.set_postfix_str(msg)
        else:
            self._line(f"[{stage}] start {msg}".rstrip())
        self._open.append(entry)

    def _find(self, stage: str) -> _Open | None:
        return next((o for o in reversed(self._open) if o.name == stage), None)

    def _running(self) -> _Open | None:
        return next((o for o in reversed(self._open) if o.finished is None), None)

    def _update(self, stage: str, frac: float, msg: str) -> None:
        entry = self._find(stage)
        if entry is None:
            self._start(stage, "")
            entry = self._open[-1]
        now = time.monotonic()
        if entry.bar is not None:
            entry.bar.n = round(100 * min(max(frac, 0.0), 1.0))
            entry.bar.set_postfix_str(msg, refresh=True)
        elif not self.bars and now - entry.last_line >= self.interval_s:
            entry.last_line = now
            self._line(f"[{stage}] {100 * frac:.0f}% {msg}".rstrip())

    def _finish(self, stage: str, msg: str) -> None:
        entry = self._find(stage)
        if entry is None:
            self._line(f"[{stage}] done {msg}".rstrip())
            return
        entry.finished = msg
        if entry.bar is not None:
            entry.bar.n = 100
            entry.bar.set_postfix_str(msg, refresh=True)

    def _flush_finished(self, keep: str | None = None) -> None:
        """Close the stages that reported 1 (all but `keep`, which may be reporting 1 again)."""
        for entry in [o for o in self._open if o.finished is not None and o.name != keep]:
            self._open.remove(entry)
            if entry.bar is not None:
                entry.bar.close()
            else:
                self._line(f"[{entry.name}] done {entry.finished}".rstrip())

    def _close_all(self) -> None:
        self._flush_finished()
        for entry in self._open:
            if entry.bar is not None:
                entry.bar.leave = False
                entry.bar.close()
        self._open.clear()

    def _tick(self) -> None:
        """The clock of a stage that says nothing: the bar redrawn each second, or a line now and then."""
        while not self._stop.wait(1.0):
            with self._lock:
                entry, now = self._running(), time.monotonic()
                if entry is None:
                    continue
                if entry.bar is not None:
                    entry.bar.refresh()
                elif not self.bars and now - entry.last_line >= self.heartbeat_s:
                    entry.last_line = now
                    self._line(f"[{entry.name}] still running, {now - entry.t0:.0f} s")


class CountProgress:
    """A count towards a known total (`update(done, total)`): a tqdm bar on a terminal, else plain lines
    ``LABEL 10/16 UNIT (12 s)`` at most one per `interval_s`, and always the last."""

    def __init__(self, label: str, unit: str = "", *, stream: TextIO | None = None, bars: bool | None = None,
                 interval_s: float = 5.0, scale_bytes: bool = False):
        self.label, self.unit, self.scale_bytes = label, unit, scale_bytes
        self.stream = stream if stream is not None else sys.stderr
        self.bars = is_terminal(self.stream) if bars is None else bars
        self.interval_s = interval_s
        self.t0 = self._last = time.monotonic()
        self._bar = None
        self._done = -1

    def update(self, done: int, total: int) -> None:
        if self.bars:
            if self._bar is None:
                self._bar = _tqdm()(total=total, desc=self.label, unit=self.unit or "it", file=self.stream,
                                    **bar_shape(self.stream), unit_scale=self.scale_bytes,
                                    unit_divisor=1024 if self.scale_bytes else 1000)
            self._bar.total = total
            self._bar.update(done - self._bar.n)
            return
        now = time.monotonic()
        if done == self._done or (done < total and now - self._last < self.interval_s):
            return
        self._last, self._done = now, done
        print(f"{self.label} {self._amount(done)}/{self._amount(total)} {self.unit} ({now - self.t0:.0f} s)"
              .replace("  ", " "), file=self.stream, flush=True)

    def _amount(self, n: int) -> str:
        return f"{n / 2**20:.1f} MiB" if self.scale_bytes else str(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
