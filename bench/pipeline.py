"""Our pipeline against pycolmap's defaults on the same simulated flight, side by side.

    python bench/pipeline.py [--scenario paper|demo|tiny|FILE] [--calibrated] [--skip-baseline]

Ours: the flight record of the simulated site (written as the daemon writes it), processed by
`process_record` with the `fast` preset: per-stage times, registered photos and the accuracy table
against the site's truth. Baseline: pycolmap with default options on the same photos — default SIFT
extraction, exhaustive matching, incremental mapping — timed per stage, with its registered photos
and points (it has no scale or slope: those need our marker and IMU stages). Prints the ratio.

Issue 8's targets: the corrected map within 120 s of disarm on two cores for `paper`, and ≥ 10×
faster than the baseline. The real-photo case (`--images DIR` with GPS EXIF) is not written yet.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the flight-record writer the pipeline's own tests use


def run_ours(site, files, work: Path, calibrated: bool) -> dict:
    from pipeline_simrecord import write_sim_flight_record

    from slopemap.pipeline.evaluate import evaluate
    from slopemap.pipeline.process import process_record

    record = write_sim_flight_record(site, files.out_dir, work / "flight.mcap")
    out = work / "ours"
    t0 = time.perf_counter()
    report = process_record(record, out, "fast", camera_file=files.camera if calibrated else None)
    wall = time.perf_counter() - t0
    result = {"wall_s": wall, "report": report.data}
    if report.ok:
        result["evaluation"] = evaluate(out, files.truth, write=False)
    return result


def run_baseline(photos: Path, work: Path) -> dict:
    import pycolmap

    db = work / "baseline.db"
    out = work / "baseline"
    out.mkdir(parents=True, exist_ok=True)
    times = {}
    t = time.perf_counter()
    pycolmap.extract_features(db, photos)
    times["features"] = time.perf_counter() - t
    t = time.perf_counter()
    pycolmap.match_exhaustive(db)
    times["matching"] = time.perf_counter() - t
    t = time.perf_counter()
    maps = pycolmap.incremental_mapping(db, photos, out)
    times["mapping"] = time.perf_counter() - t
    times["total"] = sum(times.values())
    best = max(maps.values(), key=lambda r: r.num_reg_images()) if maps else None
    return {"timings_s": times, "registered": best.num_reg_images() if best else 0,
            "points": best.num_points3D() if best else 0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--calibrated", action="store_true", help="give the pipeline the camera file")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (default: a temp folder)")
    args = ap.parse_args(argv)

    from slopemap.drivers.sim.site.site import Site

    work = args.keep or Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    work.mkdir(parents=True, exist_ok=True)
    site = Site.load(args.scenario)
    files = site.write(work / "site")
    n = len(list(files.photos_dir.glob("*")))
    print(f"scenario {args.scenario}: {n} photos in {files.photos_dir}", flush=True)

    ours = run_ours(site, files, work, args.calibrated)
    rep = ours["report"]
    print(f"\nours (fast preset{', calibrated' if args.calibrated else ''}): status {rep.get('status')}, "
          f"wall {ours['wall_s']:.1f} s")
    for stage, secs in rep.get("timings_s", {}).items():
        print(f"  {stage:<14} {secs:8.1f} s")
    if rep.get("sfm"):
        print(f"  registered {rep['sfm']['registered']}/{rep['sfm']['images']}, points {rep['sfm']['points']}")
    if "evaluation" in ours:
        from slopemap.pipeline.evaluate import format_table

        print(format_table(ours["evaluation"]))
    if not args.skip_baseline:
        base = run_baseline(files.photos_dir, work)
        print("\npycolmap defaults (default SIFT, exhaustive matching, incremental mapping):")
        for stage, secs in base["timings_s"].items():
            print(f"  {stage:<14} {secs:8.1f} s")
        print(f"  registered {base['registered']}/{n}, points {base['points']}")
        ours_sfm = rep.get("timings_s", {}).get("sfm")
        if ours_sfm:
            print(f"\nSfM speed-up, ours vs defaults: {base['timings_s']['total'] / ours_sfm:.1f}x "
                  f"({base['timings_s']['total']:.1f} s vs {ours_sfm:.1f} s)")
    (work / "bench.json").write_text(json.dumps({"ours": {k: v for k, v in ours.items() if k != "report"},
                                                 "timings_s": rep.get("timings_s")}, default=str, indent=1))
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
