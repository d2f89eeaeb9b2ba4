"""The stage runner: one place for cache keys, skip-if-done, timing and progress of every stage.

A stage is a function that computes a result from its inputs. The runner times it (``timings_s``),
reports its start and end to the progress callback, and — for a stage given a `Cached` record — stores
its result with the key of the inputs it was made from, next to its outputs under ``work/``. The next
run with the same key loads the result instead of computing it (``skipped_stages``); a changed key, a
record that cannot be read or outputs that have gone run the stage again. The record is written last,
so a stage killed half-way has no record and runs again.

Each record also carries a *stamp*, new every time the stage really runs. A stage built on another's
outputs puts that stage's stamp in its own key (`StageRunner.stamp`), so redoing a stage redoes
everything made from it, even when the upstream key itself did not change.

Two stores sit under the runner: these per-stage records, and the per-photo feature cache
(`features.FeatureCache`, content-addressed by the photo's bytes and the extraction settings, so it
needs no key of its own); the features stage reads and fills it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generic, Iterator, TypeVar

log = logging.getLogger(__name__)

__all__ = ["Cached", "Progress", "StageRunner", "digest"]

T = TypeVar("T")

Progress = Callable[[str, float, str], None]
"""progress(stage, fraction 0..1, message)."""


def digest(obj: Any) -> str:
    """A short, stable hash of a JSON-able value (dict keys sorted; anything else by its str)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Cached(Generic[T]):
    """Where a stage keeps its record, and how its result becomes JSON and back.

    `decode` returns None when the outputs the result names are gone (a deleted model folder): the
    stage then runs again.
    """

    path: Path
    encode: Callable[[T], dict]
    decode: Callable[[dict], T | None]


@dataclass
class StageRunner:
    """Runs the stages of one pipeline run; collects their timings and which were skipped."""

    progress: Progress | None = None
    timings_s: dict[str, float] = field(default_factory=dict)
    skipped_stages: list[str] = field(default_factory=list)
    _stamps: dict[str, str] = field(default_factory=dict)

    def say(self, stage: str, frac: float, msg: str = "") -> None:
        """Pass a progress update on; a broken progress sink never fails the run."""
        if self.progress is None:
            return
        try:
            self.progress(stage, frac, msg)
        except Exception:  # noqa: BLE001 - a broken progress sink must not fail the job
            log.exception("progress callback failed")

    def stamp(self, name: str) -> str:
        """The stamp of stage `name` in this run (for the keys of the stages made from it)."""
        return self._stamps[name]

    @contextlib.contextmanager
    def timed(self, name: str, msg: str = "") -> Iterator[None]:
        """Time (and announce) a stage or a group of stages; nothing is recorded when it raises."""
        label = name.rsplit(".", 1)[-1]
        self.say(label, 0.0, msg)
        t0 = time.perf_counter()
        yield
        seconds = round(time.perf_counter() - t0, 3)
        self.timings_s[name] = seconds
        self.say(label, 1.0, f"{seconds:.1f} s")

    def run(self, name: str, compute: Callable[[], T], *, key: Any = None, cache: Cached[T] | None = None) -> T:
        """The result of stage `name`: loaded from `cache` when its record has this `key`, else computed."""
        with self.timed(name):
            want = digest(key)
            if cache is not None:
                hit = _load(cache, name, want)
                if hit is not None:
                    result, self._stamps[name] = hit
                    self.skipped_stages.append(name)
                    return result
            result = compute()
            self._stamps[name] = digest([want, time.time_ns(), os.getpid()])
            if cache is not None:
                _save(cache, name, want, self._stamps[name], result)
            return result


def _load(cache: Cached, name: str, key: str):
    try:
        rec = json.loads(cache.path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("stage") != name or rec.get("key") != key:
        return None
    try:
        result = cache.decode(rec["result"])
    except (KeyError, TypeError, ValueError) as e:
        log.warning("stage %s: cached record unreadable (%s): running it again", name, e)
        return None
    return None if result is None else (result, str(rec.get("stamp", key)))


def _save(cache: Cached, name: str, key: str, stamp: str, result) -> None:
    cache.path.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.path.with_name(cache.path.name + ".tmp")
    tmp.write_text(json.dumps({"stage": name, "key": key, "stamp": stamp, "result": cache.encode(result)}))
    tmp.replace(cache.path)
