"""What the dense stage costs and gives: DEM coverage of the photos' common footprint, before and after.

    python bench/dense.py --images DIR --camera FILE [--keep WORK] [--max-image-size N] [--no-dense]
    python bench/dense.py --scenario paper [--keep WORK]

Real photos (`--images`): our SfM stages on the folder (cached under WORK), the model placed in a
local metric frame by a similarity to the photos' GPS positions (x north, y west, z up: no markers
here), then the dense stage and the terrain's DEM with its confidence band. A simulated site
(`--scenario`): the whole pipeline on the flight record, the dense figures read from its report.
Prints points, coverage (measured / dense / interpolated fractions of the footprint), seconds and
the peak resident memory of the process.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def gps_aligned_model(images: Path, camera: Path | None, work: Path, conf: dict):
    """(flight, model in a local metric frame): SfM on the folder, then a Sim3 onto the GPS positions."""
    import pycolmap

    from slopemap.pipeline import reconstruct
    from slopemap.pipeline.correct import apply_sim3_to_reconstruction, umeyama_sim3
    from slopemap.pipeline.source import AttitudeInput, FlightInput, photos_in_folder
    from slopemap.pipeline.stages import StageRunner

    records, cam, skipped = photos_in_folder(images, camera, conf["camera"]["model"])
    flight = FlightInput(images.name, images, records, cam, AttitudeInput(0, 0, 0, 0, 0, None, "given", "manual"),
                         None, skipped_images=skipped)
    sfm = reconstruct.run(conf, flight, work, StageRunner(), feature_cache=work / "features")
    rec = pycolmap.Reconstruction(str(sfm.model_dir))
    ok, pos = flight.local_positions()
    gps = {im.name: p for im, p in zip([im for im, g in zip(flight.images, ok) if g], pos)}
    pairs = [(rec.image(i).projection_center(), gps[rec.image(i).name]) for i in rec.reg_image_ids()
             if rec.image(i).name in gps]
    apply_sim3_to_reconstruction(rec, umeyama_sim3(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])))
    return flight, rec, sfm


def terrain_of(conf: dict, rec, dense_pts):
    from slopemap.pipeline import terrain_stage
    from slopemap.pipeline.stages import StageRunner

    return terrain_stage.run(conf, rec, np.eye(4), None, conf["terrain"]["climb_limit_deg"], StageRunner(), dense_pts)


def bench_images(args) -> dict:
    from slopemap.pipeline import dense
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.stages import StageRunner

    over = {"dense": {"max_image_size": args.max_image_size}} if args.max_image_size else {}
    if args.features:
        over["features"] = {"max_image_size": args.features[0], "max_num_features": args.features[1]}
    conf = get_conf("fast", over)
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench-dense-"))
    t0 = time.perf_counter()
    flight, rec, sfm = gps_aligned_model(args.images.resolve(), args.camera, work, conf)
    sfm_s = time.perf_counter() - t0
    before = terrain_of(conf, rec, None)
    stages = StageRunner()
    t0 = time.perf_counter()
    d = dense.run(conf, rec, flight.images_dir, stages) if not args.no_dense else None
    dense_s = time.perf_counter() - t0
    after = terrain_of(conf, rec, d)
    out = {"photos": len(flight.images), "registered": sfm.registered, "sfm_points": sfm.points,
           "sfm_s": round(sfm_s, 1), "sfm_timings_s": sfm.timings_s,
           "coverage_sparse": before.coverage, "coverage_dense": after.coverage,
           "dense_points": 0 if d is None else len(d.xyz), "dense_s": round(dense_s, 2),
           "dense": None if d is None else {k: v for k, v in d.summary.items() if k != "per_pair"}}
    return out


def bench_site(args) -> dict:
    from harness.simrecord import write_sim_flight_record

    from slopemap.drivers.sim.site.site import Site
    from slopemap.pipeline.evaluate import evaluate
    from slopemap.pipeline.process import process_record

    work = args.keep or Path(tempfile.mkdtemp(prefix="bench-dense-"))
    site = Site.load(args.scenario)
    record, truth = work / "flight.mcap", work / "site" / "truth.json"
    if not (record.exists() and truth.exists()):  # a kept work folder: the same site and record
        files = site.write(work / "site")
        record = write_sim_flight_record(site, files.out_dir, record)
        truth = files.truth
    out = {}
    for label, enabled in (("with", True), ("without", False)):
        dst = work / f"out-{label}"
        t0 = time.perf_counter()
        if label == "without" and (work / "out-with" / "work" / "sfm").is_dir() and not dst.exists():
            # The same SfM (every stage's record hits): only the dense stage differs.
            shutil.copytree(work / "out-with" / "work" / "sfm", dst / "work" / "sfm")
        rep = process_record(record, dst, _conf({"dense": {"enabled": enabled}}))
        ev = evaluate(dst, truth, write=False) if rep.ok else None
        t = rep.data.get("terrain") or {}
        out[label] = {"status": rep.status, "failure": rep.data.get("failure"), "timings_s": rep.data.get("timings_s"),
                      "coverage": t.get("coverage"), "points": t.get("points"), "points_dense": t.get("points_dense"),
                      "dense": {k: v for k, v in (t.get("dense") or {}).items() if k != "per_pair"},
                      "wall_s": round(time.perf_counter() - t0, 1), "evaluation": ev}
    return out


def _conf(over: dict) -> dict:
    from slopemap.pipeline.confs import get_conf

    return get_conf("fast", over)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=Path)
    ap.add_argument("--camera", type=Path)
    ap.add_argument("--scenario")
    ap.add_argument("--keep", type=Path)
    ap.add_argument("--max-image-size", type=int, default=0, help="dense.max_image_size (default: the conf's)")
    ap.add_argument("--features", type=int, nargs=2, metavar=("SIZE", "N"),
                    help="features.max_image_size and max_num_features")
    ap.add_argument("--no-dense", action="store_true")
    args = ap.parse_args(argv)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    figures = bench_images(args) if args.images else bench_site(args)
    figures["peak_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(figures, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
