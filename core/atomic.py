"""Durable writes: a file or folder appears under its name complete, or not at all.

A power cut or a full disk in the middle of a write must never leave a half-written product under
its real name, where a reader (the publisher, `slopemap measure`, a re-run) would take it for whole.
Every product is therefore written under a temporary name beside it, fsynced, renamed onto its name,
and then the folder is fsynced so that the rename itself survives a crash. The temporary names are
hidden (a leading dot) and carry ``.tmp``, so `is_temporary` (and the publisher) never mistakes one
for a product; the real suffix stays last, because some writers choose the format by it (OpenCV) or
append their own (`numpy.savez`).
"""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

TEMPORARY_SUFFIXES = (".tmp", ".part", ".part.json", ".active")
"""Names of writes in progress: ours (`atomic_path`, ``*.tmp``), a download's (``*.part`` and its
``*.part.json`` resume state) and the recorder's open file (``*.active``)."""


def is_temporary(name: str) -> bool:
    """Whether `name` is a write in progress rather than a finished file."""
    return name.startswith(".") or name.endswith(TEMPORARY_SUFFIXES) or ".tmp." in name


def temporary_name(path: Path, kind: str = "tmp") -> Path:
    """The hidden name beside `path` that a write to it goes through (unique to this process)."""
    return path.with_name(f".{path.stem}.{os.getpid()}.{kind}{path.suffix}")


def fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """Make the names in a folder durable (a rename, a new or deleted entry)."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path for any writer to write `path` through; renamed onto `path` once the block
    ends without an exception (the file and the folder fsynced), removed when it raises."""
    path = Path(path)
    tmp = temporary_name(path)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def write_text(path: Path, text: str, encoding: str = "utf-8") -> None:
    write_bytes(path, text.encode(encoding))


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            fsync_file(Path(dirpath) / name)
        fsync_dir(Path(dirpath))


@contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """A temporary folder for a writer that makes its own files (pycolmap's model); once the block
    ends every file in it is fsynced and it replaces `path`. The old folder is moved aside first and
    deleted after, so a crash in between leaves the old one under its hidden ``.old`` name, never a
    mix of the two."""
    path = Path(path)
    tmp, old = temporary_name(path), temporary_name(path, "old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        _fsync_tree(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    fsync_dir(path.parent)
    shutil.rmtree(old, ignore_errors=True)
