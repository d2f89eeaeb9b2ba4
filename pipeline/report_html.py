"""``report.html``: the page a site engineer reads, built from ``report.json`` and the pictures.

Self-contained (pictures as data URIs, nothing loaded from elsewhere), so it opens from a USB stick.
"""

from __future__ import annotations

import base64
import html
from pathlib import Path

from ..core import atomic

__all__ = ["write_report_html"]


def _table(rows: list[list], head: list[str]) -> str:
    def cell(v):
        if isinstance(v, float):
            return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.1f}"
        return html.escape(str(v))
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{cell(v)}</td>" for v in r) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def write_report_html(path: Path, report: dict, pictures: dict[str, bytes]) -> None:
    """A self-contained page: the pictures embedded as data URIs, the key tables, every warning."""
    r = report
    parts = _html_status(r)
    summary = _summary_rows(r)
    if summary:
        parts.append("<h2>Summary</h2>" + _table(summary, ["", ""]))
    for key, title in (("map", "Map (top view of the coloured point cloud, north up)"),
                       ("slope", "Slope"), ("traversability", "Traversability against the climb limit")):
        if key in pictures:
            b64 = base64.b64encode(pictures[key]).decode("ascii")
            parts.append(f"<h2>{html.escape(title)}</h2><img alt='{key}' src='data:image/png;base64,{b64}'>")
    if key := r.get("traversability_legend"):
        parts.append(f"<p>{html.escape(key)}</p>")
    parts += _html_evaluation(r.get("evaluation"))
    parts += _html_details(r)
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>slopemap report</title><style>"
            "body{font-family:sans-serif;max-width:1250px;margin:1em auto;color:#222}"
            "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;text-align:left}"
            "img{max-width:100%;border:1px solid #ccc}.fail{background:#fdecea;padding:.5em}</style></head><body>"
            + "\n".join(parts) + "</body></html>")
    atomic.write_text(path, page)


def _html_status(r: dict) -> list[str]:
    parts = [f"<h1>slopemap — flight {html.escape(str(r.get('flight_id', '')))}</h1>"]
    status = r.get("status")
    colour = {"ok": "#2e7d32", "degraded": "#e65100"}.get(str(status), "#c62828")
    parts.append(f"<p class=status style='color:{colour}'>Status: <b>{html.escape(str(status))}</b></p>")
    for d in r.get("degraded") or []:
        missing = d.get("missing")
        extra = f" Not in the map: {html.escape(', '.join(missing))}." if missing else ""
        parts.append(f"<p class=fail><b>degraded: {html.escape(str(d.get('code', '')))}</b>: "
                     f"{html.escape(str(d.get('reason', '')))}{extra}</p>")
    if r.get("failure"):
        f = r["failure"]
        parts.append(f"<p class=fail><b>{html.escape(f.get('code', ''))}</b>: {html.escape(f.get('reason', ''))}</p>")
    if r.get("warnings"):
        parts.append("<h2>Warnings</h2><ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in r["warnings"]) + "</ul>")
    return parts


def _summary_rows(r: dict) -> list[list]:
    summary = []
    sfm = r.get("sfm") or {}
    if sfm:
        summary += [["photos registered", f"{sfm.get('registered')} / {sfm.get('images')}"],
                    ["3D points", sfm.get("points")], ["mean reprojection error [px]", sfm.get("mean_reproj_px")],
                    ["pairs", f"{sfm.get('pairs')} ({sfm.get('pairing')})"]]
    summary += _camera_rows(r)
    sc = r.get("scale") or {}
    if sc.get("method") == "gps":
        out = sc.get("outlier_images") or []
        summary += [["scale s (Sim3 to the GPS positions, not marker-corrected)", f"{sc.get('scale'):.7g}"],
                    ["GPS residual RMS [m] (horizontal / vertical)",
                     f"{sc.get('rms_horizontal_m', 0):.3f} / {sc.get('rms_vertical_m', 0):.3f}"],
                    ["expected scale error / level error from the GPS fit (1σ)",
                     f"{sc.get('expected_scale_error_pct', 0):.2g} % / {sc.get('expected_slope_error_deg', 0):.2g}°"],
                    ["photos in the GPS fit / GPS outliers left out of it",
                     f"{len(sc.get('inlier_images', []))} / " + (f"{len(out)}: {', '.join(out)}" if out else "none")]]
    elif sc:
        summary += [["scale s (Sim3 over all corners)", f"{sc.get('scale'):.7g}"],
                    ["marker corner RMS [m] (horizontal / vertical)",
                     f"{sc.get('rms_m', 0):.4f} ({sc.get('rms_horizontal_m', 0):.4f} / {sc.get('rms_vertical_m', 0):.4f})"],
                    ["markers used / left out", f"{sc.get('inlier_markers')} / {sc.get('outlier_markers')}"]]
        ops = sc.get("one_pair_scale")
        if ops:
            summary.append(["the study's one-pair scale", f"{ops['scale']:.6g} (markers {ops['markers']}, "
                            f"{ops['vs_sim3_pct']:+.3f} % vs Sim3)"])
    summary += _attitude_rows(r)
    cov = (r.get("terrain") or {}).get("coverage") or {}
    if cov.get("footprint_cells"):
        summary.append(["DEM cells measured / interpolated (photos' common footprint)",
                        f"{100 * cov['measured_fraction']:.1f} % / {100 * cov['interpolated_fraction']:.1f} %"
                        f" of {cov['footprint_cells']}"])
    st = (r.get("terrain") or {}).get("slope_statistics") or {}
    if st.get("cells"):
        summary += [["slope mean / p95 / max [°]", f"{st['mean_deg']:.2f} / {st['p95_deg']:.2f} / {st['max_deg']:.2f}"],
                    ["area over the climb limit", f"{100 * st['fraction_over_limit']:.1f} % (limit {st['climb_limit_deg']}°)"]]
    return summary


def _camera_rows(r: dict) -> list[list]:
    """The focal length the photos or camera file gave, and the one bundle adjustment used."""
    cam = (r.get("input") or {}).get("camera") or {}
    if not cam:
        return []
    rows = [["focal length prior [px] (source)", f"{cam.get('params', [0])[0]:.1f} ({cam.get('source')})"]]
    used = (r.get("sfm") or {}).get("camera") or {}
    if isinstance(used.get("focal_px"), (int, float)):
        how = "held fixed" if used.get("focal_fixed") else "refined"
        rows.append(["focal length used after bundle adjustment [px]",
                     f"{used['focal_px']:.1f} ({used.get('focal_change_pct', 0):+.1f} %, {how}: "
                     f"{used.get('focal_fixed_reason', '')})"])
    return rows


def _attitude_rows(r: dict) -> list[list]:
    """The machine's attitude, when the map was put in the machine's frame; else what frame the map is in."""
    att = r.get("attitude") or {}
    if (r.get("correction") or {}).get("method") == "gps":
        used = "" if att.get("source") in (None, "none") else f" (the attitude given, {att.get('source')}, not used)"
        return [["map frame", "north-up and level from the photos' GPS, no machine attitude" + used]]
    if not att or att.get("source") == "none":
        return []

    def sd(v):
        return "" if v is None else f" ± {v:.3f}"
    x_axis = "north (compass)" if att.get("yaw_reference") == "north" else "the machine's heading"
    return [["machine roll [°]", f"{att.get('roll_deg', 0):.3f}{sd(att.get('roll_std_deg'))}"],
            ["machine pitch [°]", f"{att.get('pitch_deg', 0):.3f}{sd(att.get('pitch_std_deg'))}"],
            ["machine yaw [°] / map x axis", f"{att.get('yaw_deg', 0):.2f} / {x_axis}"],
            ["attitude source", att.get("source")]]


def _html_evaluation(ev: dict | None) -> list[str]:
    if not ev:
        return []
    rows = [[g["name"], g["true_m"], g["estimated_m"], g["error_pct"]] for g in ev.get("gauges", [])]
    parts = ["<h2>Accuracy against the simulated truth</h2>"
             + _table(rows, ["gauge", "true [m]", "estimated [m]", "error [%]"])]
    rs = ev.get("region_slope")
    if rs:
        parts.append(_table([[rs["true_deg"], rs["estimated_deg"], rs["error_deg"]]],
                            ["region slope true [°]", "estimated [°]", "error [°]"]))
    if ev.get("point_rms_m") is not None:
        parts.append(f"<p>Point RMS against the true terrain: {ev['point_rms_m']:.4f} m "
                     f"({ev.get('points_compared')} points)</p>")
    return parts


def _html_details(r: dict) -> list[str]:
    parts = []
    sc = r.get("scale") or {}
    if sc.get("pairs"):
        rows = [[f"{p['a']}–{p['b']}", p["true_m"], p["map_m"], p["error_pct"], p["horizontal_error_m"],
                 p["vertical_error_m"], p["one_pair_scale"]] for p in sc["pairs"]]
        parts.append("<h2>Marker distances</h2>" + _table(
            rows, ["pair", "layout [m]", "map [m]", "error [%]", "horizontal error [m]", "vertical error [m]",
                   "one-pair scale"]))
    if r.get("markers", {}).get("corners"):
        rows = [[c["marker"], c["corner"], c["views"], c["inlier_views"], c["rms_px"], c["max_angle_deg"]]
                for c in r["markers"]["corners"]]
        parts.append("<h2>Marker corners</h2>" + _table(
            rows, ["marker", "corner", "views", "used", "reprojection RMS [px]", "ray angle [°]"]))
    if r.get("timings_s"):
        parts.append("<h2>Timings</h2>" + _table([[k, v] for k, v in r["timings_s"].items()], ["stage", "seconds"]))
    return parts


