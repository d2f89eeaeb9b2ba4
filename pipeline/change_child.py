"""The change step's child process: ``python -m slopemap.pipeline.change_child OLD_DIR NEW_DIR OUT_DIR [PRESET]``.

Runs `change_run.run_change` (align the new flight's map to the old one, compute the difference,
write ``change.json``, ``dod.tif`` and ``dod.png`` into OUT_DIR, and the change into NEW_DIR's own
report.json and report.html: `report.add_change_to_report`) for the daemon, which runs it at low
priority after the new flight's map is published (daemon/change_jobs.py). One JSON line per step on
stdout, as the pipeline's child writes them (``{"stage", "frac", "msg"}``); a refusal's line also
carries ``refused`` {code, reason}. Exit status 0: the change is written; 1: the two maps cannot be
compared (the reason on the last line); 2: a bad command line or an unexpected error (one line on
stderr); anything else (a signal): it crashed.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
from pathlib import Path


def _line(frac: float, msg: str, **extra) -> None:
    print(json.dumps({"stage": "change", "frac": frac, "msg": msg, **extra}), flush=True)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (3, 4):
        print("usage: python -m slopemap.pipeline.change_child OLD_DIR NEW_DIR OUT_DIR [PRESET]", file=sys.stderr)
        return 2
    old_dir, new_dir, out_dir = (Path(a) for a in argv[:3])
    preset = argv[3] if len(argv) == 4 else "fast"
    # SIGTERM from the daemon stopping: exit at once; the daemon runs the change again at its next start.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from slopemap.pipeline.change_run import run_change
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.errors import PipelineError

    _line(0.0, f"comparing {new_dir.name} with {old_dir.name}")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        result = run_change(old_dir, new_dir, out_dir, get_conf(preset))
    except PipelineError as e:  # ChangeError among them: not comparable, with the reason
        _into_report(new_dir, out_dir)
        _line(1.0, "refused", refused={"code": e.code, "reason": e.reason})
        return 1
    except Exception as e:  # noqa: BLE001 - one line for the daemon's log, not a traceback
        print(f"ERROR slopemap.pipeline.change_child: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    _into_report(new_dir, out_dir)
    _line(1.0, "done", regions=len(getattr(result, "regions", []) or []))
    return 0


def _into_report(new_dir: Path, out_dir: Path) -> None:
    """The change (or its refusal) into the new flight's own report.json and report.html; a report that
    cannot be updated is said on stderr and costs the change nothing (change.json is written)."""
    from slopemap.pipeline.report import add_change_to_report

    try:
        add_change_to_report(new_dir, json.loads((out_dir / "change.json").read_text()))
    except Exception as e:  # noqa: BLE001 - an odd report must not fail a change that is written
        print(f"WARNING slopemap.pipeline.change_child: the flight's report does not show the change: {e}",
              file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
