"""Change between two flights of a simulated site against its truth: the issue's targets, in one run.

    python bench/change.py [--pair dig|move|both] [--site demo|tiny] [--keep DIR [--reuse]] [--json FILE]

For each pair (`<site>-after-dig`: the machine left in place, a pit dug, the mound moved, debris;
`<site>-after-move`: the machine driven 3 m and turned 20°, debris), both flights are rendered (or
taken from the render cache), written as the daemon writes a flight record, processed with the `fast`
preset by `process_record`, then compared by `pipeline.change_run.run_change` and evaluated against the
after scenario's truth (its ``change`` block: true volumes, changed cells, machine motion, all in the
before flight's {W}). Printed per pair: the change table (`evaluate_change`) and the targets:

  * volumes within 3 % of truth for changes of 5 m³ or more;
  * changes of 10 cm or more detected, with under 1 % of unchanged area flagged;
  * alignment without markers (the machine moved) within 5 cm RMS on stable ground;
  * the change's own seconds after the second map (the daemon's 30 s budget covers this).

A pair the change refuses to compare (alignment not trustworthy) is reported with the reason
and stops before the comparison, with status 3.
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


_BUILT: dict[str, Path] = {}
REUSE = False
"""--reuse: take maps already built in the --keep dir (iterating on the change, not on the maps)."""


def build_map(site, work: Path, tag: str) -> Path:
    """Render, write the site's files and flight record, process them with `fast`: the map's dir
    (a before shared by both pairs is built once)."""
    from harness.simrecord import write_sim_flight_record
    from slopemap.pipeline.process import process_record

    if tag in _BUILT:
        return _BUILT[tag]
    site_dir = work / f"{tag}-site"
    site.render()
    site.write(site_dir)
    record = write_sim_flight_record(site, site_dir, work / f"{tag}.mcap")
    out = work / f"{tag}-map"
    report_file = out / "report.json"
    if REUSE and report_file.is_file() and json.loads(report_file.read_text()).get("status") == "ok":
        print(f"change bench: {tag}: map reused from {out}", flush=True)
        _BUILT[tag] = out
        return out
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    report = process_record(record, out, "fast")
    print(f"change bench: {tag}: map {'built' if report.ok else 'FAILED'} in {time.perf_counter() - t0:.1f} s "
          f"({site.scenario.name})", flush=True)
    if not report.ok:
        raise SystemExit(f"change bench: {tag}: {(report.data.get('failure') or {}).get('reason')}")
    _BUILT[tag] = out
    return out


def targets(ev: dict, moved: bool) -> list[tuple[str, bool | None, str]]:
    """(target, met or None when not measured, the figure) for one pair."""
    from slopemap.pipeline.evaluate import (ALIGN_TARGET_M, FALSE_ALARM_TARGET_PCT, VOLUME_TARGET_MIN_M3,
                                            VOLUME_TARGET_PCT)

    out = []
    for r in ev["volumes"]["regions"]:
        if r["true_m3"] >= VOLUME_TARGET_MIN_M3:
            e = r["error_pct"]
            out.append((f"volume of {r['feature']} ({r['true_m3']:.2f} m³) within {VOLUME_TARGET_PCT:g} %",
                        None if e is None else abs(e) <= VOLUME_TARGET_PCT,
                        "not found" if e is None else f"{e:+.2f} %"))
    c = ev.get("cells")
    if c:
        out.append(("changes >= 10 cm detected (recall by area)", None, f"{c['recall_pct']:.1f} %"))
        out.append((f"unchanged area flagged < {FALSE_ALARM_TARGET_PCT:g} %",
                    c["flagged_unchanged_pct"] < FALSE_ALARM_TARGET_PCT, f"{c['flagged_unchanged_pct']:.2f} %"))
        if moved and c["stable_dod_rms_m"] is not None:
            out.append((f"alignment without markers within {ALIGN_TARGET_M * 100:g} cm RMS on stable ground",
                        c["stable_dod_rms_m"] <= ALIGN_TARGET_M, f"{c['stable_dod_rms_m'] * 100:.2f} cm"))
    return out


def run_pair(name: str, work: Path, conf_name: str) -> dict | None:
    from slopemap.drivers.sim.site.site import Site
    from slopemap.pipeline.confs import get_conf
    from slopemap.pipeline.evaluate import evaluate_change, format_change_table

    after = Site.load(name)
    before = after.before_site()
    old = build_map(before, work, f"{before.scenario.name}")
    new = build_map(after, work, name)
    from slopemap.pipeline.change_run import run_change
    from slopemap.pipeline.errors import ChangeError

    out = work / f"{name}-change"
    t0 = time.perf_counter()
    try:
        result = run_change(old, new, out, get_conf(conf_name))
    except ChangeError as e:
        print(f"change bench: {name}: not compared: {e}", flush=True)
        return {"pair": name, "refused": str(e), "seconds": time.perf_counter() - t0}
    seconds = time.perf_counter() - t0
    ev = evaluate_change(out if (out / "change.json").is_file() else result, work / f"{name}-site" / "truth.json",
                         old_dir=old)
    ev["seconds"] = seconds
    print(format_change_table(ev))
    moved = bool(ev["machine"]["true_moved"])
    ev["targets"] = [{"target": t, "met": ok, "figure": f} for t, ok, f in targets(ev, moved)]
    for t in ev["targets"]:
        flag = {True: "ok  ", False: "MISS", None: "    "}[t["met"]]
        print(f"  [{flag}] {t['target']}: {t['figure']}")
    print(f"  change computed {seconds:.1f} s after the second map", flush=True)
    return ev


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", choices=("dig", "move", "both"), default="both")
    ap.add_argument("--site", default="demo", help="the before scenario of the pairs (demo or tiny)")
    ap.add_argument("--conf", default="fast")
    ap.add_argument("--keep", type=Path, default=None, help="keep the maps and change products in DIR")
    ap.add_argument("--reuse", action="store_true", help="with --keep: reuse the maps already built there")
    ap.add_argument("--json", type=Path, default=None, help="write the evaluations here")
    args = ap.parse_args(argv)
    global REUSE
    REUSE = bool(args.reuse and args.keep)
    pairs = ["dig", "move"] if args.pair == "both" else [args.pair]
    work = args.keep or Path(tempfile.mkdtemp(prefix="slopemap-change-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    results = {}
    try:
        for p in pairs:
            ev = run_pair(f"{args.site}-after-{p}", work, args.conf)
            if ev is None:
                return 3
            results[p] = ev
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
