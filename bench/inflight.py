"""In-flight SfM against today's after-disarm path, side by side, in one run.

    python bench/inflight.py [--scenario paper|tiny|FILE] [--cadence-s 1.5] [--variants old,new,new@10]
                             [--stop-at-landing S] [--calibrated] [--no-batch] [--no-pipeline]
                             [--keep DIR] [--json FILE]

The simulated site's flight record is written as the daemon writes it. Then:
  * the in-flight worker (`python -m slopemap.pipeline.inflight`, nice 10, as the daemon runs it) is
    fed every photo with its capture, back to back or one per `--cadence-s` (the paper flight: 1.5 s):
    how many photos it was behind when the last one came (the landing), how long it ran after that,
    its CPU seconds (children included) and its wall/CPU seconds per step. Variants (`VARIANTS`): the
    old serial worker, today's, today's matching every pair at once; "@N" grows every N photos.
    `--stop-at-landing S` stops it S seconds after the last photo, as the daemon does;
  * ``process_record`` on a flight folder holding that worker's state (``inflight/``, features,
    markers): what runs after the landing with in-flight work;
  * ``process_record`` with only the features cache (today's after-disarm path, features described
    during the flight by the features-only worker): the reference.
Both maps are evaluated against the site's truth. Run alone: figures from a loaded machine are
only comparable within one run (ratios); the load average is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _feed(proc, head: list[str], photos: list[str], cadence_s: float, t: dict) -> None:
    """Write the lines as a flight would: one photo per `cadence_s` (0: back to back); then end of stdin."""
    proc.stdin.write("".join(line + "\n" for line in head))
    proc.stdin.flush()
    t0 = time.perf_counter()
    for k, line in enumerate(photos):
        if cadence_s > 0:
            time.sleep(max(0.0, t0 + k * cadence_s - time.perf_counter()))
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
    t["landing"] = time.perf_counter()
    t["done_at_landing"] = t["done"]
    if t.get("stop_after_s") is not None:  # as the daemon does when the flight's processing starts
        time.sleep(t["stop_after_s"])
        os.killpg(proc.pid, signal.SIGTERM)
    proc.stdin.close()


def _read(proc, msgs: list, t: dict) -> None:
    for line in proc.stdout:
        if line.strip():
            m = json.loads(line)
            msgs.append(m)
            if "done" in m or ("photo" in m and "error" in m):
                t["done"] += 1


def run_worker(record: Path, flight_dir: Path, camera: Path | None, truth: Path, cadence_s: float = 0.0,
               extra: dict | None = None, stop_after_s: float | None = None) -> dict:
    """Feed the whole flight to the worker; photos behind at the landing, its tail after it, CPU seconds, steps."""
    import threading

    from slopemap.core import flight_record as fr
    from slopemap.pipeline.inflight import context_from_record

    photos = flight_dir / "photos"
    photos.mkdir(parents=True)
    m = json.loads(truth.read_text())["machine"]  # the daemon sends the machine's still attitude
    head = [json.dumps({"context": context_from_record(record, camera_file=str(camera) if camera else None,
                                                       preview_every=8, preview_min_period_s=10.0, **(extra or {}))}),
            json.dumps({"attitude": {k: m[k] for k in ("roll_deg", "pitch_deg", "yaw_deg")}})]
    lines = []
    for p in fr.photo_order(fr.read_flight_record(record).photos):
        (photos / p.capture["file"]).write_bytes(p.data)
        lines.append(json.dumps({"photo": str(photos / p.capture["file"]), "capture": p.capture}))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    msgs: list = []
    t = {"done": 0, "stop_after_s": stop_after_s}
    t0 = time.perf_counter()
    proc = subprocess.Popen(["nice", "-n", "10", sys.executable, "-m", "slopemap.pipeline.inflight", str(flight_dir),
                             "fast"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    reader = threading.Thread(target=_read, args=(proc, msgs, t), daemon=True)
    reader.start()
    _feed(proc, head, lines, cadence_s, t)
    err = proc.stderr.read()
    proc.wait()
    reader.join()
    end = time.perf_counter()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0 and not (stop_after_s is not None and proc.returncode == -signal.SIGTERM):
        raise SystemExit(f"in-flight worker failed: {err[-2000:]}")
    previews = [m["preview"] for m in msgs if "preview" in m]
    prof = next((m["profile"] for m in msgs if "profile" in m), {})
    sp = flight_dir / "inflight" / "state.json"
    state = json.loads(sp.read_text()) if sp.exists() else {"registered": [], "photos_in_db": []}
    n = len(lines)
    return {"photos": n, "cadence_s": cadence_s, "wall_s": round(end - t0, 1), "per_photo_s": round((end - t0) / n, 2),
            "behind_at_landing": n - t["done_at_landing"], "tail_after_landing_s": round(end - t["landing"], 1),
            "cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime, 1),
            "registered": len(state["registered"]), "in_db": len(state["photos_in_db"]),
            "pairs_matched": state.get("pairs_matched"), "previews": len(previews), "steps": prof.get("steps"),
            "last_preview": {k: v for k, v in (previews[-1] if previews else {}).items() if k != "cloud"}}


def run_pipeline(record: Path, out: Path, camera: Path | None, truth: Path) -> dict:
    from slopemap.pipeline.evaluate import evaluate
    from slopemap.pipeline.process import process_record

    t0 = time.perf_counter()
    report = process_record(record, out, "fast", camera_file=camera)
    wall = time.perf_counter() - t0
    rep = report.data
    res = {"wall_s": round(wall, 1), "status": rep.get("status"), "timings_s": rep.get("timings_s"),
           "sfm_timings_s": (rep.get("sfm") or {}).get("timings_s"), "inflight": (rep.get("sfm") or {}).get("inflight"),
           "registered": (rep.get("sfm") or {}).get("registered")}
    if report.ok:
        ev = evaluate(out, truth, write=False)
        res["gauges_error_pct"] = [round(g["error_pct"], 3) if g["error_pct"] is not None else None
                                   for g in ev["gauges"]]
        res["region_slope_error_deg"] = (ev.get("region_slope") or {}).get("error_deg")
    return res


VARIANTS = {
    # The worker as it was: one serial loop, every footprint pair of the photos seen so far, growth every 6.
    "old": {"features_child": False, "inflight": {"map_every": 6, "map_every_busy": 6, "match_rank": 0}},
    # Today's: the features child beside it, and the conf's pair and growth policy.
    "new": {},
    # Today's, matching every footprint pair at once (no pairs left waiting for the final list).
    "allpairs": {"inflight": {"match_rank": 0}},
}


def _variant(spec: str) -> dict:
    """A `VARIANTS` name, optionally with "@N": growth every N photos."""
    name, _, every = spec.partition("@")
    v = json.loads(json.dumps(VARIANTS[name]))
    if every:
        v.setdefault("inflight", {}).update(map_every=int(every), map_every_busy=max(int(every), 18))
    return v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--calibrated", action="store_true", help="give the pipeline (and the worker) the camera file")
    ap.add_argument("--cadence-s", type=float, default=0.0,
                    help="one photo per this many seconds, as the UAV takes them (0: back to back)")
    ap.add_argument("--variants", default="new", help="comma-separated workers: old, new, allpairs, new@10 (growth every 10)")
    ap.add_argument("--stop-at-landing", type=float, default=None, metavar="S",
                    help="SIGTERM the worker S seconds after the last photo, as the daemon does when processing "
                         "starts (default: let it finish its backlog)")
    ap.add_argument("--no-batch", action="store_true", help="skip the batch reference run")
    ap.add_argument("--no-pipeline", action="store_true", help="only the workers, no process_record after them")
    ap.add_argument("--keep", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import pycolmap

    from harness.simrecord import write_sim_flight_record
    from slopemap.drivers.sim.site.site import Site

    pycolmap.logging.minloglevel = 2
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench-inflight-"))
    work.mkdir(parents=True, exist_ok=True)
    out: dict = {}
    try:
        site = Site.load(args.scenario)
        files = site.write(work / "site")
        record = write_sim_flight_record(site, files.out_dir, work / "flight.mcap")
        camera = files.camera if args.calibrated else None
        print(f"scenario {args.scenario}, cadence {args.cadence_s} s, load average {os.getloadavg()}", flush=True)
        for spec in args.variants.split(","):
            fl = work / f"flight-{spec}"
            w = run_worker(record, fl, camera, files.truth, args.cadence_s, _variant(spec), args.stop_at_landing)
            print(f"worker {spec}: {json.dumps(w)}  load {os.getloadavg()}", flush=True)
            out[spec] = {"worker": w}
            if not args.no_pipeline:
                r = run_pipeline(record, fl, camera, files.truth)
                print(f"after disarm, resuming {spec}: {json.dumps(r)}", flush=True)
                out[spec]["pipeline"] = r
        if not args.no_batch:
            batch_dir = work / "batch"
            batch_dir.mkdir()
            shutil.copytree(work / f"flight-{args.variants.split(',')[0]}" / "features", batch_dir / "features")
            out["batch"] = run_pipeline(record, batch_dir, camera, files.truth)
            print(f"after disarm, batch (features cached): {json.dumps(out['batch'])}", flush=True)
        _summary(out)
        if args.json:
            args.json.write_text(json.dumps(out, indent=1))
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


def _summary(out: dict) -> None:
    print(f"\n{'worker':10} {'behind':>6} {'tail_s':>6} {'cpu_s':>6} {'pairs':>5} {'reg':>4} {'after_s':>7}")
    for spec, v in out.items():
        if spec == "batch":
            continue
        w, p = v["worker"], v.get("pipeline") or {}
        print(f"{spec:10} {w['behind_at_landing']:6} {w['tail_after_landing_s']:6} {w['cpu_s']:6} "
              f"{str(w['pairs_matched']):>5} {w['registered']:4} {str(p.get('wall_s', '-')):>7}")
    if "batch" in out:
        print(f"batch after disarm: {out['batch']['wall_s']} s")
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    sys.exit(main())
