"""In-flight SfM against today's after-disarm path, side by side, in one run.

    python bench/inflight.py [--scenario paper|tiny|FILE] [--calibrated] [--keep DIR] [--json FILE]

The simulated site's flight record is written as the daemon writes it. Then:
  * the in-flight worker (`python -m slopemap.pipeline.inflight`, nice 10, as the daemon runs it) is
    fed every photo with its capture, as fast as it takes them (a real flight spaces them by
    seconds): its wall time per photo and its CPU seconds in total;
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
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def run_worker(record: Path, flight_dir: Path, camera: Path | None, truth: Path) -> dict:
    """Feed the whole flight to the worker; its wall time, per-photo times and CPU seconds."""
    from slopemap.core import flight_record as fr
    from slopemap.pipeline.inflight import context_from_record

    photos = flight_dir / "photos"
    photos.mkdir(parents=True)
    m = json.loads(truth.read_text())["machine"]  # the daemon sends the machine's still attitude
    lines = [json.dumps({"context": context_from_record(record, camera_file=str(camera) if camera else None,
                                                        preview_every=8, preview_min_period_s=10.0)}),
             json.dumps({"attitude": {k: m[k] for k in ("roll_deg", "pitch_deg", "yaw_deg")}})]
    for p in fr.photo_order(fr.read_flight_record(record).photos):
        (photos / p.capture["file"]).write_bytes(p.data)
        lines.append(json.dumps({"photo": str(photos / p.capture["file"]), "capture": p.capture}))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(["nice", "-n", "10", sys.executable, "-m", "slopemap.pipeline.inflight", str(flight_dir),
                           "fast"], input="\n".join(lines) + "\n", capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"in-flight worker failed: {proc.stderr[-2000:]}")
    msgs = [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
    previews = [m["preview"] for m in msgs if "preview" in m]
    state = json.loads((flight_dir / "inflight" / "state.json").read_text())
    n = len(lines) - 2
    return {"photos": n, "wall_s": round(wall, 1), "per_photo_s": round(wall / n, 2),
            "cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime, 1),
            "registered": len(state["registered"]), "previews": len(previews),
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--calibrated", action="store_true", help="give the pipeline (and the worker) the camera file")
    ap.add_argument("--keep", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import pycolmap

    from harness.simrecord import write_sim_flight_record
    from slopemap.drivers.sim.site.site import Site

    pycolmap.logging.minloglevel = 2
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench-inflight-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        site = Site.load(args.scenario)
        files = site.write(work / "site")
        record = write_sim_flight_record(site, files.out_dir, work / "flight.mcap")
        camera = files.camera if args.calibrated else None
        print(f"scenario {args.scenario}, load average {os.getloadavg()}", flush=True)
        fl = work / "flight"
        worker = run_worker(record, fl, camera, files.truth)
        print(f"in-flight worker: {json.dumps(worker)}", flush=True)
        batch_dir = work / "batch"
        batch_dir.mkdir()
        shutil.copytree(fl / "features", batch_dir / "features")
        batch = run_pipeline(record, batch_dir, camera, files.truth)
        print(f"after disarm, batch (features cached): {json.dumps(batch)}", flush=True)
        resumed = run_pipeline(record, fl, camera, files.truth)
        print(f"after disarm, resuming the in-flight model: {json.dumps(resumed)}", flush=True)
        print(f"\npipeline after disarm: batch {batch['wall_s']} s, in-flight {resumed['wall_s']} s "
              f"({batch['wall_s'] / max(resumed['wall_s'], 1e-6):.2f}x); worker {worker['per_photo_s']} s/photo, "
              f"{worker['cpu_s']} CPU s in flight; load average {os.getloadavg()}")
        if args.json:
            args.json.write_text(json.dumps({"worker": worker, "batch": batch, "inflight": resumed}, indent=1))
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
