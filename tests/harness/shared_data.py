"""The real data beside the clone (read-only, never copied into the project): `shared/data`.

The clone lives beside `shared/` (``/work/main`` and ``/work/shared``); a git worktree one folder
deeper (``/work/wt/<name>``) finds it one level further up. None when it is absent: tests skip."""

from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def shared_data() -> Path | None:
    for up in (REPO.parent, REPO.parent.parent):
        d = up / "shared" / "data"
        if d.is_dir():
            return d
    return None


def shared_file(name: str) -> Path | None:
    d = shared_data()
    return d / name if d is not None and (d / name).exists() else None
