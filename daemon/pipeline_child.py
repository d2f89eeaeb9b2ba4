"""The pipeline's child process: `python -m slopemap.daemon.pipeline_child RECORD OUT_DIR CONF [batch]`.

Runs `process_record` and writes one JSON progress line per update on stdout for the parent
(daemon/jobs.py). Exit status 0 when the report says "ok", 1 when it failed (the reason is in the
report), anything else (a signal) when it crashed. With ``batch`` (a reprocess) the in-flight model is
not resumed: the batch path is the reference, so a reprocess never inherits what the flight left.
"""

from __future__ import annotations

import json
import logging
import signal
import sys


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (3, 4) or (len(argv) == 4 and argv[3] != "batch"):
        print("usage: python -m slopemap.daemon.pipeline_child RECORD OUT_DIR CONF [batch]", file=sys.stderr)
        return 2
    record, out_dir, conf = argv[:3]
    # SIGTERM from the daemon stopping: exit at once; finished stages stay on disk and are skipped later.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    # "WARNING name: …" on stderr: the parent files each line at its level (`logs.child_line_level`).
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.process import process_record

    if len(argv) == 4:
        conf = get_conf(conf, {"inflight": {"resume": False}})

    def progress(stage: str, frac: float, msg: str = "") -> None:
        print(json.dumps({"stage": stage, "frac": frac, "msg": msg}), flush=True)

    report = process_record(record, out_dir, conf, progress)
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
