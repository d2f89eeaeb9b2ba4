"""The real data beside the clone (read-only, never copied into the project): `shared/data`.

The clone lives beside `shared/` (``/work/main`` and ``/work/shared``); a git worktree one folder
deeper (``/work/wt/<name>``) finds it one level further up, and ``$SLOPEMAP_SHARED_DATA`` names it
anywhere else. None when it is absent: the tests that need it skip.
"""

import os
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def shared_data() -> Path | None:
    env = os.environ.get("SLOPEMAP_SHARED_DATA")
    for d in ([Path(env)] if env else []) + [up / "shared" / "data" for up in (REPO.parent, REPO.parent.parent)]:
        if d.is_dir():
            return d
    return None


def shared_file(name: str) -> Path | None:
    """`shared/data/<name>` when it exists (a file or a folder), else None."""
    d = shared_data()
    return d / name if d is not None and (d / name).exists() else None
