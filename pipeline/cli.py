"""The pipeline's commands: ``slopemap process``, ``slopemap measure`` and ``slopemap evaluate``.

Argument parsing and printing only; the work is `process.process` / `process.process_record`,
`terrain` (measurements on the DEM) and `evaluate`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from . import terrain
from .confs import get_conf
from .errors import PipelineError
from .evaluate import evaluate, format_table
from .process import process, process_record
from .products import load_dem
from .report import PipelineReport, write_report
from .source import from_image_folder

__all__ = ["main_evaluate", "main_measure", "main_process", "summary_text"]


def _triple(s: str, what: str) -> tuple[float, ...]:
    try:
        v = tuple(float(x) for x in s.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected numbers separated by commas, got {s!r}") from None
    if len(v) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{what}: expected X,Y or X,Y,Z, got {s!r}")
    return v


def _print_progress(stage: str, frac: float, msg: str) -> None:
    if frac in (0.0, 1.0) or stage == "done":
        print(f"[{stage}] {'start' if frac == 0.0 else 'done'} {msg}".rstrip(), file=sys.stderr, flush=True)


def _process_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="slopemap process", description="Build the corrected map of a flight.")
    ap.add_argument("flight", nargs="?", help="flight record (flight.mcap)")
    ap.add_argument("--images", help="folder of photos (instead of a flight record)")
    ap.add_argument("--markers", help="marker layout TOML (overrides the record's); without one the map is "
                    "scaled and levelled from the photos' GPS and marked degraded")
    ap.add_argument("--attitude", help="machine ROLL,PITCH,YAW in degrees, R = Rz(yaw) Ry(pitch) Rx(roll)")
    ap.add_argument("--camera", help="camera file (TOML/JSON: model, width, height, params); else the photos' "
                    "EXIF/XMP focal length")
    ap.add_argument("--climb-limit", type=float, help="machine climb limit [deg]")
    ap.add_argument("--conf", default="fast", help="preset: fast or accurate")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one conf value, e.g. terrain.cell_m=0.5")
    ap.add_argument("--out", required=True, help="output folder")
    return ap


def _overrides(sets: list[str]) -> dict:
    """``--set SECTION.KEY=VALUE`` options as a conf override table (values parsed as JSON when they are)."""
    overrides: dict = {}
    for s in sets:
        key, _, val = s.partition("=")
        sec, _, k = key.partition(".")
        try:
            v = json.loads(val)
        except json.JSONDecodeError:
            v = val
        overrides.setdefault(sec, {})[k] = v
    return overrides


def _attitude(text: str | None) -> tuple[float, ...] | None:
    if not text:
        return None
    v = tuple(float(x) for x in text.split(","))
    if len(v) != 3:
        raise PipelineError(f"--attitude: expected ROLL,PITCH,YAW, got {text!r}", code="bad_input")
    return v


def main_process(argv: list[str] | None = None) -> int:
    ap = _process_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    try:
        conf = get_conf(args.conf, _overrides(args.set))
        att = _attitude(args.attitude)
        if args.images:
            if args.markers and att is None:
                raise PipelineError("--images with --markers needs --attitude ROLL,PITCH,YAW (the machine's); "
                                    "without --markers the map is scaled from the photos' GPS", code="bad_input")
            flight = from_image_folder(args.images, args.markers, att, args.camera, climb_limit_deg=args.climb_limit,
                                       camera_model=conf["camera"]["model"])
        elif args.flight:
            report = process_record(args.flight, out, conf, progress=_print_progress, markers_file=args.markers,
                                    attitude_rpy_deg=att, camera_file=args.camera, climb_limit_deg=args.climb_limit)
            print(summary_text(report.data))
            return 0 if report.status in ("ok", "degraded") else 1
        else:
            ap.error("give a flight record or --images DIR")
            return 2
    except (PipelineError, ValueError) as e:
        fail = e.to_json_dict() if isinstance(e, PipelineError) else {"code": "bad_input", "reason": str(e)}
        out.mkdir(parents=True, exist_ok=True)
        write_report(out, PipelineReport.failed_input(fail), {})
        print(f"failed: {fail['code']}: {fail['reason']}", file=sys.stderr)
        return 1
    report = process(flight, out, conf, progress=_print_progress)
    print(summary_text(report.data))
    return 0 if report.status in ("ok", "degraded") else 1


def summary_text(r: dict) -> str:
    if r.get("status") not in ("ok", "degraded"):
        f = r.get("failure") or {}
        return f"failed: {f.get('code')}: {f.get('reason')}"
    s = r["scale"]
    st = r["terrain"]["slope_statistics"]
    rms = "GPS RMS" if s.get("method") == "gps" else "marker RMS"
    lines = [f"{r['status']}: {r['sfm']['registered']}/{r['sfm']['images']} photos, {r['sfm']['points']} points, "
             f"scale {s['scale']:.6g}, {rms} {1000 * s['rms_m']:.1f} mm, "
             f"slope mean {st.get('mean_deg', float('nan')):.2f}°, total {r['timings_s']['total']:.1f} s"]
    lines += [f"degraded: {d.get('code')}: {d.get('reason')}" for d in r.get("degraded") or []]
    lines += [f"warning: {w}" for w in r.get("warnings", [])]
    return "\n".join(lines)


def _polygon(s: str) -> list[tuple[float, float]]:
    pts = []
    for part in s.split(";"):
        x, y = (float(v) for v in part.split(","))
        pts.append((x, y))
    if len(pts) < 3:
        raise ValueError("a polygon needs at least three x,y vertices separated by ';'")
    return pts


def _measure(args, dem: terrain.Dem) -> dict:
    result: dict = {}
    if args.a or args.b:
        if not (args.a and args.b):
            raise ValueError("--from and --to go together")
        pa, pb = [_with_height(_triple(v, "point"), dem) for v in (args.a, args.b)]
        d = np.asarray(pb) - np.asarray(pa)
        result["distance"] = {"from": pa, "to": pb, "distance_m": terrain.distance(pa, pb),
                              "horizontal_m": float(math.hypot(d[0], d[1])), "vertical_m": float(d[2])}
    if args.slope_region:
        rs = terrain.region_slope(dem, _polygon(args.slope_region))
        result["region_slope"] = rs.to_json_dict()
    if not result:
        raise ValueError("nothing to measure: give --from/--to or --slope-region")
    return result


def _print_measurement(result: dict) -> None:
    if "distance" in result:
        d = result["distance"]
        print(f"distance {d['distance_m']:.3f} m (horizontal {d['horizontal_m']:.3f} m, vertical "
              f"{d['vertical_m']:+.3f} m) from {_fmt(d['from'])} to {_fmt(d['to'])}")
    if "region_slope" in result:
        r = result["region_slope"]
        print(f"region slope {r['slope_deg']:.3f}° towards bearing {r['aspect_deg']:.1f}° "
              f"({r['points']} cells, plane RMS {r['rms_m']:.3f} m)")


def main_measure(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="slopemap measure", description="Distances and slopes on a processed map ({W}).")
    ap.add_argument("dir", help="output folder of `slopemap process`")
    ap.add_argument("--from", dest="a", help="X,Y[,Z] in {W} metres (Z from the DEM when left out)")
    ap.add_argument("--to", dest="b", help="X,Y[,Z]")
    ap.add_argument("--slope-region", help='polygon "x1,y1;x2,y2;x3,y3;..." in {W} metres')
    ap.add_argument("--json", action="store_true", help="print JSON")
    args = ap.parse_args(argv)
    try:
        dem, _ = load_dem(args.dir)
    except (OSError, KeyError) as e:
        print(f"{args.dir}: no DEM (dem.npz): {e}", file=sys.stderr)
        return 1
    try:
        result = _measure(args, dem)
    except (ValueError, argparse.ArgumentTypeError) as e:
        print(f"measure: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        _print_measurement(result)
    return 0


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:.3f}" for v in p) + ")"


def _with_height(p, dem: terrain.Dem) -> tuple[float, float, float]:
    if len(p) == 3:
        return tuple(float(v) for v in p)
    z = float(dem.sample([p[0]], [p[1]])[0])
    if not math.isfinite(z):
        raise ValueError(f"no DEM height at x={p[0]}, y={p[1]}: give Z")
    return (float(p[0]), float(p[1]), z)


def main_evaluate(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="slopemap evaluate", description="Compare a processed map with the simulated truth.")
    ap.add_argument("dir")
    ap.add_argument("--truth", required=True, help="truth.json of the simulated site")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        ev = evaluate(args.dir, args.truth)
    except (OSError, ValueError, KeyError, PipelineError) as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 1
    print(json.dumps(ev, indent=1) if args.json else format_table(ev))
    return 0
