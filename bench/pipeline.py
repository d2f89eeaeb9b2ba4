"""Our pipeline against pycolmap's defaults on the same photos, side by side, in one run.

    python bench/pipeline.py [--scenario paper|demo|tiny|FILE] [--calibrated] [--skip-baseline]
    python bench/pipeline.py --images DIR [--camera FILE] [--skip-baseline]

Simulated site (default, `paper`): the flight record written as the daemon writes it, processed by
`process_record` with the `fast` preset twice:
  * cold: nothing cached, every stage timed (what offline processing of a record costs);
  * after disarm: the photos' features already in the flight's feature cache, as the daemon leaves
    them when it describes each photo during the flight (daemon/feature_warmer.py): what runs after
    the landing. The daemon adds its own few seconds before this (the 5 s post-flight window, the
    flight record); `slopemap demo --scenario paper` measures landing to published map end to end.
Both print per-stage times, registered photos and the accuracy table against the site's truth.

Baseline: pycolmap with default options on the same photos — default SIFT extraction, exhaustive
matching, incremental mapping — timed per stage, with its registered photos, points and reprojection
error. It has no scale or slope (those need our marker and IMU stages), so its accuracy is the model's
own: camera centres against the truth after the best similarity transform.

Real photos (`--images DIR`): any folder of drone photos with GPS in EXIF, no markers: our whole
pipeline (camera from EXIF, GPS footprint pairs, scaled and levelled from GPS) against the same
baseline, side by side: registered photos, points, SfM time, and camera centres against the photos'
GPS/baro positions after the same robust similarity.

Targets: for `paper`, the corrected map within 120 s of disarm on two cores, and ≥ 10× faster than
the baseline.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the flight-record writer the pipeline's own tests use


def run_ours(record: Path, out: Path, camera: Path | None, truth: Path | None, seed_features: Path | None = None
             ) -> dict:
    from slopemap.pipeline.evaluate import evaluate
    from slopemap.pipeline.process import process_record

    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    if seed_features is not None:
        shutil.copytree(seed_features, out / "features")
    t0 = time.perf_counter()
    report = process_record(record, out, "fast", camera_file=camera)
    result = {"wall_s": time.perf_counter() - t0, "report": report.data}
    if report.ok and truth is not None:
        result["evaluation"] = evaluate(out, truth, write=False)
    return result


def run_ours_folder(images: Path, camera: Path | None, out: Path) -> dict:
    """Our whole pipeline on a folder of photos without markers: scaled and levelled from their GPS."""
    from slopemap.pipeline.process import process
    from slopemap.pipeline.source import from_image_folder

    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    flight = from_image_folder(images, None, None, camera)
    report = process(flight, out, "fast")
    rep = report.data
    return {"wall_s": time.perf_counter() - t0, "status": rep.get("status"), "sfm": rep.get("sfm") or {},
            "camera": rep["input"]["camera"], "timings_s": rep.get("timings_s"), "gps_fit": rep.get("scale"),
            "degraded": rep.get("degraded"), "failure": rep.get("failure"),
            "gps_photos": sum(r.has_gps for r in flight.images), "skipped": flight.skipped_images}


def centres_vs_gps(model_dir: Path, images: Path) -> dict | None:
    """Camera centres of a model against the photos' GPS/baro positions after the robust GPS similarity."""
    import pycolmap

    from slopemap.pipeline.correct import estimate_gps_sim3
    from slopemap.pipeline.source import from_image_folder

    flight = from_image_folder(images)
    ok, pos = flight.local_positions()
    prior = {im.name: p for im, p in zip([im for im, g in zip(flight.images, ok) if g], pos)}
    rec = pycolmap.Reconstruction(str(model_dir))
    ims = [rec.image(i) for i in rec.reg_image_ids() if rec.image(i).name in prior]
    try:
        fit = estimate_gps_sim3([im.name for im in ims], [im.projection_center() for im in ims],
                                [prior[im.name] for im in ims])
    except ValueError as e:
        return {"note": str(e)}
    return {"images": len(ims), "rms_horizontal_m": fit.rms_horizontal_m, "rms_vertical_m": fit.rms_vertical_m,
            "outliers": list(fit.outliers)}


def run_baseline(photos: Path, work: Path) -> dict:
    import pycolmap

    db = work / "baseline.db"
    out = work / "baseline"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    db.unlink(missing_ok=True)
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
    res = {"timings_s": times, "registered": best.num_reg_images() if best else 0,
           "points": best.num_points3D() if best else 0,
           "mean_reproj_px": float(best.compute_mean_reprojection_error()) if best else None,
           "focal_px": [float(c.mean_focal_length()) for c in best.cameras.values()] if best else None}
    if best is not None:
        best.write(out)
    return res


def camera_centre_rmse(model_dir: Path, truth_path: Path) -> dict | None:
    """Baseline accuracy: its camera centres against the true ones after the best similarity."""
    import pycolmap

    from slopemap.pipeline.correct import umeyama_sim3

    truth = json.loads(truth_path.read_text())
    true_c = {c["name"]: np.array(c["centre"], float) for c in truth["cameras"]}
    rec = pycolmap.Reconstruction(str(model_dir))
    pairs = [(rec.image(i).projection_center(), true_c[rec.image(i).name]) for i in rec.reg_image_ids()
             if rec.image(i).name in true_c]
    if len(pairs) < 3:
        return None
    a = np.array([p[0] for p in pairs])
    b = np.array([p[1] for p in pairs])
    resid = b - umeyama_sim3(a, b).apply(a)
    return {"images": len(pairs), "rmse_after_sim3_m": float(np.sqrt((resid ** 2).sum(axis=1).mean()))}


def _print_ours(title: str, res: dict) -> None:
    rep = res["report"]
    print(f"\n{title}: status {rep.get('status')}, wall {res['wall_s']:.1f} s")
    for stage, secs in rep.get("timings_s", {}).items():
        print(f"  {stage:<14} {secs:8.1f} s")
    if "total" in rep.get("timings_s", {}):
        print(f"  {'outside':<14} {_outside_stages_s(res):8.1f} s  (reading the record into images/, writing "
              "the report and pictures)")
    sfm = rep.get("sfm") or {}
    if sfm:
        f = sfm.get("features") or {}
        print(f"  registered {sfm['registered']}/{sfm['images']}, points {sfm['points']}, pairs {sfm['pairs']} "
              f"({sfm['pairing']}), reprojection {sfm['mean_reproj_px']:.3f} px; features: "
              f"{f.get('from_cache', 0)} from the cache, {f.get('extracted', 0)} extracted, "
              f"{f.get('keypoints_mean', 0):.0f} per photo")
    if "evaluation" in res:
        from slopemap.pipeline.evaluate import format_table

        print(format_table(res["evaluation"]))
    if rep.get("failure"):
        print(f"  failure: {rep['failure']}")


def _print_baseline(base: dict, n: int) -> None:
    print("\npycolmap defaults (default SIFT, exhaustive matching, incremental mapping):")
    for stage, secs in base["timings_s"].items():
        print(f"  {stage:<14} {secs:8.1f} s")
    reproj = base.get("mean_reproj_px")
    print(f"  registered {base['registered']}/{n}, points {base['points']}"
          + (f", reprojection {reproj:.3f} px" if reproj is not None else "")
          + (f", focal {', '.join(f'{f:.0f}' for f in base['focal_px'])} px" if base.get("focal_px") else ""))
    if base.get("cameras"):
        c = base["cameras"]
        print(f"  camera centres vs truth after a similarity: RMSE {c['rmse_after_sim3_m']:.4f} m "
              f"over {c['images']} photos (no scale or slope: it has no markers or IMU)")


def bench_site(args, work: Path) -> dict:
    from harness.simrecord import write_sim_flight_record

    from slopemap.drivers.sim.site.site import Site

    site = Site.load(args.scenario)
    files = site.write(work / "site")
    n = len(list(files.photos_dir.glob("*")))
    print(f"scenario {args.scenario}: {n} photos in {files.photos_dir}", flush=True)
    record = write_sim_flight_record(site, files.out_dir, work / "flight.mcap")
    camera = files.camera if args.calibrated else None
    label = "fast preset" + (", calibrated" if args.calibrated else "")
    cold = run_ours(record, work / "ours-cold", camera, files.truth)
    _print_ours(f"ours, cold ({label}; nothing cached)", cold)
    warm = None
    if (work / "ours-cold" / "features").is_dir():
        warm = run_ours(record, work / "ours", camera, files.truth, seed_features=work / "ours-cold" / "features")
        _print_ours(f"ours, after disarm ({label}; features described during the flight)", warm)
    out = {"scenario": args.scenario, "photos": n, "cold": _strip(cold), "after_disarm": _strip(warm)}
    if not args.skip_baseline:
        base = run_baseline(files.photos_dir, work)
        base["cameras"] = camera_centre_rmse(work / "baseline", files.truth) if base["registered"] else None
        _print_baseline(base, n)
        out["baseline"] = base
        _print_ratios(base["timings_s"]["total"], cold["report"]["timings_s"].get("sfm"),
                      warm["report"]["timings_s"].get("total") if warm else None)
    return out


def bench_images(args, work: Path) -> dict:
    images = args.images.resolve()
    ours = run_ours_folder(images, args.camera, work / "ours")
    s = ours["sfm"]
    n = s.get("images", 0)
    cam = ours["camera"]
    print(f"\nours (fast preset, no markers: scaled from GPS): {n} photos ({ours['gps_photos']} with GPS EXIF), "
          f"camera f = {cam['params'][0]:.0f} px from {cam['source']}, status {ours['status']}, "
          f"wall {ours['wall_s']:.1f} s")
    for stage, secs in (ours["timings_s"] or {}).items():
        print(f"  {stage:<14} {secs:8.1f} s")
    if ours["failure"]:
        print(f"  failure: {ours['failure']}")
    out = {"images": str(images), "ours": ours}
    if not args.skip_baseline:
        base = run_baseline(images, work)
        base["centres_vs_gps"] = centres_vs_gps(work / "baseline", images) if base["registered"] >= 3 else None
        _print_baseline(base, n)
        out["baseline"] = base
        _print_side_by_side(ours, base, n)
        _print_ratios(base["timings_s"]["total"], (ours["timings_s"] or {}).get("sfm"), None)
    return out


def _print_side_by_side(ours: dict, base: dict, n: int) -> None:
    """The table bench/README.md records: registered photos, points, time, camera centres against GPS."""
    def gps(d):
        return "–" if not d or "rms_horizontal_m" not in d else \
            f"{d['rms_horizontal_m']:.2f} / {d['rms_vertical_m']:.2f}"
    s = ours["sfm"]
    rows = [("", "ours (fast)", "pycolmap defaults"),
            ("registered", f"{s.get('registered', 0)}/{n}", f"{base['registered']}/{n}"),
            ("3D points", f"{s.get('points', 0)}", f"{base['points']}"),
            ("focal after BA [px]", f"{(s.get('camera') or {}).get('params', [float('nan')])[0]:.0f}",
             ", ".join(f"{f:.0f}" for f in base.get("focal_px") or [])),
            ("SfM time [s]", f"{(ours['timings_s'] or {}).get('sfm', float('nan')):.1f}",
             f"{base['timings_s']['total']:.1f}"),
            ("centres vs GPS RMS h / v [m]", gps(ours["gps_fit"]), gps(base.get("centres_vs_gps")))]
    print()
    for a, b, c in rows:
        print(f"  {a:<30} {b:>14} {c:>18}")


def _print_ratios(base_total: float, ours_sfm: float | None, ours_after_disarm: float | None) -> None:
    if ours_sfm:
        print(f"\nSfM speed-up, ours (cold) vs defaults: {base_total / ours_sfm:.1f}x "
              f"({base_total:.1f} s vs {ours_sfm:.1f} s)")
    if ours_after_disarm:
        print(f"defaults' SfM alone vs our whole pipeline after disarm: {base_total / ours_after_disarm:.1f}x "
              f"({base_total:.1f} s vs {ours_after_disarm:.1f} s)")


def _outside_stages_s(res: dict) -> float | None:
    """What the stages' clock does not see: the photos out of the record, report.json/.html and pictures."""
    total = (res["report"].get("timings_s") or {}).get("total")
    return None if total is None else res["wall_s"] - total


def _strip(res: dict | None) -> dict | None:
    if res is None:
        return None
    rep = res["report"]
    return {"wall_s": res["wall_s"], "timings_s": rep.get("timings_s"), "status": rep.get("status"),
            "outside_stages_s": _outside_stages_s(res),
            "sfm": {k: (rep.get("sfm") or {}).get(k) for k in ("registered", "images", "points", "pairs",
                                                                "mean_reproj_px", "features")},
            "evaluation": res.get("evaluation")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--calibrated", action="store_true", help="give the pipeline the camera file")
    ap.add_argument("--images", type=Path, default=None, help="a folder of real drone photos with GPS EXIF")
    ap.add_argument("--camera", type=Path, default=None, help="camera file for --images (else guessed)")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (default: a temp folder)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args(argv)

    import pycolmap

    pycolmap.logging.minloglevel = 1
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        figures = bench_images(args, work) if args.images else bench_site(args, work)
        if args.json:
            args.json.write_text(json.dumps(figures, default=str, indent=1))
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
