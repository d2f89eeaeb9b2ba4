"""The pipeline's commands: ``slopemap process``, ``slopemap measure``, ``slopemap evaluate`` and ``slopemap change``.

Argument parsing and printing only; the work is `process.process` / `process.process_record`,
`terrain` (measurements on the DEM) and `evaluate`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
from pathlib import Path

import numpy as np

from ..core.progress import StageProgress
from . import terrain
from .confs import get_conf
from .errors import PipelineError
from .evaluate import evaluate, evaluate_change, format_change_table, format_table
from .process import process, process_record
from .products import load_dem
from .report import PipelineReport, write_report
from .source import from_image_folder

__all__ = ["change_summary", "main_change", "main_evaluate", "main_measure", "main_process", "summary_text"]


NUMERIC_OPTIONS = ("--attitude", "--from", "--to", "--slope-region")
"""Options whose value is a list of numbers, which may start with a minus sign."""
_NEGATIVE_VALUE = re.compile(r"-(\d|\.\d|inf|nan)", re.IGNORECASE)


def join_negative_values(argv: list[str] | None, options=NUMERIC_OPTIONS) -> list[str]:
    """``--attitude -5.9,-6.8,160.7`` → ``--attitude=-5.9,-6.8,160.7``, as argparse needs it.

    argparse takes a word starting with "-" for an option unless it is one plain negative number, so a
    machine on a slope (negative roll or pitch) was refused with "expected one argument". A value that
    follows one of `options` and starts with a minus and a digit (or inf/nan, refused later with a
    reason) is joined to its option; nothing after a "--" is touched.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            out += argv[i:]
            break
        if a in options and i + 1 < len(argv) and _NEGATIVE_VALUE.match(argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _numbers(s: str, what: str, sep: str = ",") -> tuple[float, ...]:
    """Finite numbers separated by `sep`; ValueError naming `what` otherwise (nan and inf included)."""
    try:
        v = tuple(float(x) for x in s.split(sep))
    except ValueError:
        raise ValueError(f"{what}: expected numbers separated by {sep!r}, got {s!r}") from None
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"{what}: expected finite numbers, got {s!r}")
    return v


def _triple(s: str, what: str) -> tuple[float, ...]:
    v = _numbers(s, what)
    if len(v) not in (2, 3):
        raise ValueError(f"{what}: expected X,Y or X,Y,Z, got {s!r}")
    return v


def _process_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="slopemap process", description="Build the corrected map of a flight.")
    ap.add_argument("flight", nargs="?", help="flight record (flight.mcap)")
    ap.add_argument("--images", help="folder of photos (instead of a flight record)")
    ap.add_argument("--markers", help="marker layout TOML (overrides the record's); without one the map is "
                    "scaled and levelled from the photos' GPS and marked degraded")
    ap.add_argument("--attitude", help="machine ROLL,PITCH,YAW in degrees: roll about its forward x, pitch about its "
                    "left y, yaw counter-clockwise from the map's y axis; machine → map is Rz(90° + yaw) Ry(pitch) "
                    "Rx(roll) in the east-north-up map. The yaw is not taken as a heading from north: the photos' "
                    "GPS gives the map its north, else the map is drawn without one")
    ap.add_argument("--camera", help="camera file (TOML/JSON: width, height and one of opencv = {fx, fy, cx, cy, "
                    "k1, k2, p1, p2}, model + params, focal_px, or focal_length_mm + sensor_width_mm); else the "
                    "photos' EXIF/XMP focal length")
    ap.add_argument("--climb-limit", type=float, help="machine climb limit [deg]")
    ap.add_argument("--conf", default="fast", help="preset: fast or accurate")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one conf value, e.g. terrain.cell_m=0.5")
    ap.add_argument("--site", help="with --images: the site's name, shown at the top of the report (a flight "
                    "record carries the daemon's [site] name)")
    ap.add_argument("--site-description", default="", help="a line about the site (bench, area), with --site")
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


ATTITUDE_LIMITS_DEG = (180.0, 90.0, 360.0)
"""|roll|, |pitch|, |yaw| at most: beyond ±90° pitch the same attitude has two names."""


def _attitude(text: str | None) -> tuple[float, ...] | None:
    if not text:
        return None
    try:
        v = _numbers(text, "--attitude")
    except ValueError as e:
        raise PipelineError(f"{e} (ROLL,PITCH,YAW in degrees)", code="bad_input") from None
    if len(v) != 3:
        raise PipelineError(f"--attitude: expected ROLL,PITCH,YAW, got {text!r}", code="bad_input")
    for name, x, lim in zip(("roll", "pitch", "yaw"), v, ATTITUDE_LIMITS_DEG):
        if abs(x) > lim:
            raise PipelineError(f"--attitude: {name} {x:g}° is outside ±{lim:g}°", code="bad_input")
    return v


def _out_problem(out: Path) -> str | None:
    """Why `out` cannot be the output folder (None when it is one, or could be made, and is writable)."""
    if out.exists() and not out.is_dir():
        return f"--out {str(out)!r} is a file, not a folder"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return f"--out {str(out)!r}: cannot make the folder: {e.strerror or e}"
    if not os.access(out, os.W_OK | os.X_OK):
        return f"--out {str(out)!r}: the folder is not writable"
    return None


class _NotTheFailure(logging.Filter):
    """Drops process.py's "pipeline failed" log line: the CLI prints the failure itself (`summary_text`)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.name.endswith("pipeline.process") and str(record.msg).startswith("pipeline failed"))


def _setup_logging() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    for h in logging.getLogger().handlers:
        h.addFilter(_NotTheFailure())


def main_process(argv: list[str] | None = None) -> int:
    ap = _process_parser()
    args = ap.parse_args(join_negative_values(argv))
    _setup_logging()
    out = Path(args.out)
    if (why := _out_problem(out)) is not None:
        print(f"failed: bad_out: {why}", file=sys.stderr)
        return 1
    if args.flight and args.images:
        print(f"failed: bad_input: give a flight record or --images DIR, not both (got {args.flight!r} and "
              f"--images {args.images!r})", file=sys.stderr)
        return 1
    if not (args.flight or args.images):
        ap.error("give a flight record or --images DIR")
    if args.flight and (args.site or args.site_description):
        print("failed: bad_input: --site is for --images: a flight record carries the daemon's [site] name",
              file=sys.stderr)
        return 1
    try:
        conf = get_conf(args.conf, _overrides(args.set))
        att = _attitude(args.attitude)
        if args.flight:
            with StageProgress() as progress:
                report = process_record(args.flight, out, conf, progress=progress, markers_file=args.markers,
                                        attitude_rpy_deg=att, camera_file=args.camera,
                                        climb_limit_deg=args.climb_limit)
            print(summary_text(report.data))
            return 0 if report.status in ("ok", "degraded") else 1
        flight = _folder_input(args, att, conf)
    except (PipelineError, ValueError) as e:
        fail = e.to_json_dict() if isinstance(e, PipelineError) else {"code": "bad_input", "reason": str(e)}
        write_report(out, PipelineReport.failed_input(fail), {})
        print(f"failed: {fail['code']}: {fail['reason']}", file=sys.stderr)
        return 1
    with StageProgress() as progress:
        report = process(flight, out, conf, progress=progress)
    print(summary_text(report.data))
    return 0 if report.status in ("ok", "degraded") else 1


def _folder_input(args, att, conf):
    """`from_image_folder` with the CLI's checks of what only makes sense together."""
    if args.markers and att is None:
        raise PipelineError("--images with --markers needs --attitude ROLL,PITCH,YAW (the machine's); "
                            "without --markers the map is scaled from the photos' GPS", code="bad_input")
    flight = from_image_folder(args.images, args.markers, att, args.camera, climb_limit_deg=args.climb_limit,
                               camera_model=conf["camera"]["model"], max_pixels=conf["input"]["max_pixels"])
    if (site := _site(args)) is not None:
        flight.metadata["site"] = site
    return flight


def _site(args) -> dict | None:
    """``--site NAME [--site-description TEXT]`` as the flight's "site" metadata (None when not given)."""
    if args.site_description and not args.site:
        raise PipelineError("--site-description needs --site NAME", code="bad_input")
    name = (args.site or "").strip()
    return {"name": name, "description": args.site_description.strip()} if name else None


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
    for k, part in enumerate(s.split(";")):
        v = _numbers(part, f"--slope-region vertex {k + 1}")
        if len(v) != 2:
            raise ValueError(f"--slope-region vertex {k + 1}: expected x,y, got {part!r}")
        pts.append(v)
    if len(pts) < 3:
        raise ValueError("--slope-region: a polygon needs at least three x,y vertices separated by ';'")
    if (crossing := _self_crossing(pts)) is not None:
        i, j = crossing
        raise ValueError(f"--slope-region: the polygon crosses itself (its edges from vertex {i + 1} and from "
                         f"vertex {j + 1}): give its vertices in order around it")
    return pts


def _self_crossing(pts) -> tuple[int, int] | None:
    """The first two non-adjacent edges of the closed polygon `pts` that touch or cross (None: simple)."""
    n = len(pts)
    edges = [(pts[i], pts[(i + 1) % n]) for i in range(n)]
    for i in range(n):
        for j in range(i + 2, n):
            if i == 0 and j == n - 1:
                continue  # adjacent through the closing vertex
            if _segments_touch(*edges[i], *edges[j]):
                return i, j
    return None


def _segments_touch(p1, p2, q1, q2) -> bool:
    def orient(a, b, c) -> float:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def on(a, b, c) -> bool:  # c on segment ab, given collinear
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])

    d1, d2, d3, d4 = orient(q1, q2, p1), orient(q1, q2, p2), orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and 0 not in (d1, d2, d3, d4):
        return True
    return any(d == 0 and on(a, b, c) for d, a, b, c in ((d1, q1, q2, p1), (d2, q1, q2, p2), (d3, p1, p2, q1),
                                                         (d4, p1, p2, q2)))


def _measure(args, dem: terrain.Dem) -> dict:
    result: dict = {}
    if args.a or args.b:
        if not (args.a and args.b):
            raise ValueError("--from and --to go together")
        pa, pb = [_with_height(_triple(v, opt), dem) for v, opt in ((args.a, "--from"), (args.b, "--to"))]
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
    ap = argparse.ArgumentParser(prog="slopemap measure",
                                 description="Distances and slopes on a processed map ({W}: x east, y north, z up, m).")
    ap.add_argument("dir", help="output folder of `slopemap process`")
    ap.add_argument("--from", dest="a", help="X,Y[,Z] in {W} metres, x east, y north (Z from the DEM when left out)")
    ap.add_argument("--to", dest="b", help="X,Y[,Z]")
    ap.add_argument("--slope-region", help='polygon "x1,y1;x2,y2;x3,y3;..." in {W} metres (x east, y north)')
    ap.add_argument("--json", action="store_true", help="print JSON")
    args = ap.parse_args(join_negative_values(argv))
    try:
        run = _run_report(Path(args.dir))
        dem, _ = load_dem(args.dir)
        result = _measure(args, dem)
    except (PipelineError, ValueError) as e:
        print(f"measure: {e}", file=sys.stderr)
        return 1
    degraded = [str(d.get("code")) for d in run.get("degraded") or [] if isinstance(d, dict)]
    if run.get("status") == "degraded":
        result["degraded"] = degraded
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        _print_measurement(result)
        if run.get("status") == "degraded":
            print(f"degraded map (not marker-corrected or incomplete; see report.json): {', '.join(degraded)}")
    return 0


def _run_report(out: Path) -> dict:
    """The run's report.json beside the DEM ({} when there is none or it is unreadable); ValueError when
    the run failed, with its reason (a failed run leaves no DEM, and "run process first" misleads)."""
    try:
        r = json.loads((out / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(r, dict):
        return {}
    if r.get("status") == "failed":
        f = r.get("failure") if isinstance(r.get("failure"), dict) else {}
        raise ValueError(f"{out}: the run in this folder failed ({f.get('code')}: {f.get('reason')}); "
                         "no map to measure")
    return r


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
    ap = argparse.ArgumentParser(prog="slopemap evaluate", description="Compare a processed map (or a change "
                                 "dir holding change.json) with the simulated truth.")
    ap.add_argument("dir")
    ap.add_argument("--truth", required=True, help="truth.json of the simulated site")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        _check_truth(Path(args.truth))
        if (Path(args.dir) / "change.json").is_file():  # a change between two flights, not a map
            ev = evaluate_change(args.dir, args.truth)
            print(json.dumps(ev, indent=1) if args.json else format_change_table(ev))
            return 0
        ev = evaluate(args.dir, args.truth)
    except (OSError, ValueError, PipelineError) as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 1
    except (KeyError, TypeError, IndexError) as e:
        print(f"evaluate: {args.truth} or {args.dir}: unexpected content ({type(e).__name__}: {e})", file=sys.stderr)
        return 1
    print(json.dumps(ev, indent=1) if args.json else format_table(ev))
    return 0


def _check_truth(path: Path) -> None:
    """A simulated site's truth file, or ValueError naming what it is instead."""
    try:
        truth = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    if not isinstance(truth, dict) or truth.get("schema") != "slopemap.sim.truth":
        raise ValueError(f"{path}: not a slopemap simulated-site truth file (no \"schema\": \"slopemap.sim.truth\")")


# -- slopemap change ----------------------------------------------------------------------------------

def main_change(argv: list[str] | None = None) -> int:
    """``slopemap change OLD_DIR NEW_DIR --out DIR``: what changed between two processed flights of a site.
    Exit 0: compared; 1: bad input (not a map, one flight twice, different sites, bad --out, an --out in
    either map folder); 2: refused (not aligned, too little common ground); every refusal one line on stderr."""
    ap = argparse.ArgumentParser(prog="slopemap change", description="What changed between two processed "
                                 "flights of one site: DEM of difference, cut and fill volumes, changed regions, "
                                 "the machine's move, slopes now over the climb limit.")
    ap.add_argument("old", help="the previous flight's output folder (of `slopemap process`)")
    ap.add_argument("new", help="the new flight's output folder")
    ap.add_argument("--out", required=True, help="folder for change.json, dod.tif, dod.png, change.html, site_dem.*")
    ap.add_argument("--conf", default="fast", help="preset: fast or accurate")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one conf value, e.g. change.k_sigma=4")
    ap.add_argument("--json", action="store_true", help="print change.json's summary as JSON")
    args = ap.parse_args(argv)
    _setup_logging()
    from .change_run import out_in_a_map, run_change
    from .errors import ChangeError

    out = Path(args.out)
    if (why := out_in_a_map(out, Path(args.old), Path(args.new)) or _out_problem(out)) is not None:
        print(f"change: bad_out: {why}", file=sys.stderr)
        return 1
    try:
        conf = get_conf(args.conf, _overrides(args.set))
        with StageProgress() as progress:
            run_change(Path(args.old), Path(args.new), Path(args.out), conf, progress=progress)
    except ChangeError as e:
        print(f"change: {e.code}: {e.reason}", file=sys.stderr)
        return 1 if e.code in CHANGE_INPUT_CODES else 2
    except (PipelineError, ValueError) as e:
        print(f"change: bad_input: {getattr(e, 'reason', e)}", file=sys.stderr)
        return 1
    doc = json.loads((Path(args.out) / "change.json").read_text(encoding="utf-8"))
    print(json.dumps({k: doc.get(k) for k in CHANGE_SUMMARY_KEYS}, indent=1) if args.json else change_summary(doc))
    return 0


CHANGE_INPUT_CODES = ("not_a_map", "same_flight", "different_sites")
"""Refusals that are the user's input (exit 1), against the maps not being comparable (exit 2)."""
CHANGE_SUMMARY_KEYS = ("cut_m3", "fill_m3", "net_m3", "volume_sigma_m3", "changed_area_m2", "regions", "machine",
                       "alignment", "site_map", "slope_now_over_limit")


def change_summary(ch: dict) -> str:
    """The terminal's summary of change.json: volumes, regions, the machine's move, the alignment."""
    a, m = ch.get("alignment") or {}, ch.get("machine") or {}
    sig = ch.get("volume_sigma_m3") or 0.0
    lines = [f"cut {ch['cut_m3']:.2f} m³, fill {ch['fill_m3']:.2f} m³, net {ch['net_m3']:+.2f} m³ (± {sig:.2f}); "
             f"{len(ch.get('regions') or [])} changed regions over {ch.get('changed_area_m2', 0):.1f} m² of "
             f"{ch.get('compared_area_m2', 0):.1f} m² compared"]
    for r in ch.get("regions") or []:
        x, y = (r.get("centroid_w") or [0, 0])[:2]
        lines.append(f"  region {r.get('id')}: {r.get('kind')} {r.get('volume_m3', 0):.2f} m³, "
                     f"{r.get('area_m2', 0):.1f} m², at {x:.1f} m E {y:.1f} m N")
    lines.append(f"machine moved {m.get('horizontal_shift_m', 0):.2f} m, turned {m.get('turn_deg', 0):.1f}°"
                 if m.get("moved") else "machine not moved")
    lines.append(f"aligned by {a.get('method')}: RMS {1000 * (a.get('rms_m') or 0):.1f} mm on "
                 f"{a.get('stable_cells')} stable cells")
    seam = (ch.get("site_map") or {}).get("seam") or {}
    if seam.get("edges"):
        lines.append(f"site map seam {seam['length_m']:.1f} m, median step {1000 * seam['median_step_m']:.0f} mm")
    over = ch.get("slope_now_over_limit") or {}
    if over.get("cells"):
        lines.append(f"now over the climb limit: {over['area_m2']:.1f} m²")
    return "\n".join(lines)
