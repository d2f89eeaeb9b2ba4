"""The change between two processed flights of a site, as products: `run_change` (what `slopemap change` runs).

Load both maps (`site_map.load_map`), align the new flight to the old map (`align.align_maps`), refuse
when the alignment is not trustworthy, compute the change (`change.compute_change`) and write into the
output folder:

- ``change.json``: the result (`ChangeResult.to_json_dict`), both flights (id, time, folder), the
  alignment, the files, the site map's seam; a refusal writes it too, with ``status`` "refused", the
  code and the reason, so nothing is silent;
- ``dod.tif``: the DEM of difference on the OLD map's DEM grid, georeferenced like its dem.tif (band 1
  new − old height [m], band 2 changed (1) / unchanged (0), unit "flag", band 3 the cell's detection
  threshold [m]);
- ``dod.png``: the DoD picture, red lower (cut), blue higher (fill) (`pictures.DOD_STOPS`);
- ``change.html``: the page (`report_html.write_change_html`), the section a flight's report shows too;
- ``site_dem.tif`` / ``site_dem.npz``: the site map, the old map with the new flight's measured cells put
  in (`site_map.merge_site_map`), and its seam.

Everything is in the OLD map's {W}: the new flight's positions come through ``alignment.new_to_old``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..core import atomic, geodesy
from . import terrain as T
from .errors import ChangeError
from .pictures import dod_picture, dod_scale_m, png_bytes
from .products import dem_bands, write_dem, write_raster
from .report_html import write_change_html
from .site_map import MapBundle, load_map, merge_site_map

__all__ = ["CHANGE_PRODUCTS", "CHANGE_SCHEMA", "MAX_SITE_DISTANCE_M", "clear_products", "out_in_a_map",
           "run_change", "same_site"]

CHANGE_SCHEMA = "slopemap.change/1"

MAX_SITE_DISTANCE_M = 1000.0
"""Two georeferenced maps whose origins lie farther apart than this are of different sites: a site a
machine works from one spot is tens of metres across, and GPS places a map within metres."""


CHANGE_PRODUCTS = ("change.json", "change.html", "change.npz", "dod.tif", "dod.json", "dod.png", "site_dem.tif",
                   "site_dem.json", "site_dem.npz", "refused.json")
"""The files a change writes into its folder (``refused.json``: the daemon's record of a refusal); the
only ones `clear_products` removes."""


def clear_products(out: Path) -> None:
    """Remove a previous run's products from `out` (only `CHANGE_PRODUCTS`, nothing else there), so a
    run that is refused never leaves the last run's DoD beside its "refused" change.json."""
    for name in CHANGE_PRODUCTS:
        f = Path(out) / name
        if f.is_file() or f.is_symlink():
            f.unlink()


def out_in_a_map(out: Path, old_dir: Path, new_dir: Path) -> str | None:
    """Why `out` cannot hold a change of these two maps (None: it can): it is one of the map folders
    or inside one, where the change's files would mix with a map's."""
    o = Path(out).resolve()
    for label, d in (("OLD", old_dir), ("NEW", new_dir)):
        m = Path(d).resolve()
        if o == m or m in o.parents:
            where = "is" if o == m else "is inside"
            return f"--out {str(out)!r} {where} the {label} map folder {str(d)!r}: give a folder outside both maps"
    return None


def same_flight(old: MapBundle, new: MapBundle) -> None:
    """ChangeError "same_flight" when both maps are one flight (one folder, or one flight id)."""
    if Path(old.dir).resolve() == Path(new.dir).resolve():
        raise ChangeError(f"{old.dir} and {new.dir} are the same folder: give the previous flight's map and "
                          "a later flight's", code="same_flight")
    if old.flight_id == new.flight_id:
        raise ChangeError(f"{old.dir} and {new.dir} are maps of the same flight {old.flight_id!r}: give the "
                          "previous flight's map and a later flight's", code="same_flight")


def same_site(old: MapBundle, new: MapBundle, max_m: float = MAX_SITE_DISTANCE_M) -> float | None:
    """The distance [m] between the two maps' origins on the Earth (None: either is not georeferenced);
    ChangeError "different_sites" when it is over `max_m`."""
    go, gn = old.georef or {}, new.georef or {}
    keys = ("origin_lat_deg", "origin_lon_deg")
    if not all(isinstance(g.get(k), (int, float)) for g in (go, gn) for k in keys):
        return None
    e, n = np.asarray(geodesy.enu_from_geodetic(gn[keys[0]], gn[keys[1]], go[keys[0]], go[keys[1]]),
                      float).reshape(-1)[:2]
    d = float(math.hypot(e, n))
    if d > max_m:
        raise ChangeError(f"{new.dir} is {d / 1000:.1f} km from {old.dir}: not the same site (maps more than "
                          f"{max_m:.0f} m apart are not compared)", code="different_sites",
                          details={"distance_m": d})
    return d


def _flight(m: MapBundle) -> dict:
    return {"id": m.flight_id, "time_ns": m.time_ns, "dir": str(m.dir)}


def _alignment_json(a) -> dict | None:
    if a is None:
        return None
    if hasattr(a, "to_json_dict"):
        return a.to_json_dict()
    d = {k: v for k, v in vars(a).items()}
    d["new_to_old"] = np.asarray(a.new_to_old, float).tolist()
    return d


def _refuse(out: Path, old, new, e: ChangeError, alignment=None) -> ChangeError:
    """Write change.json and change.html saying why the flights were not compared; the error to raise.
    `old`, `new`: the maps, or their folders where they did not load."""
    flights = [_flight(m) if isinstance(m, MapBundle) else {"id": None, "time_ns": None, "dir": str(m)}
               for m in (old, new)]
    doc = {"schema": CHANGE_SCHEMA, "status": "refused", "code": e.code, "reason": e.reason,
           "old_flight": flights[0], "new_flight": flights[1], "alignment": _alignment_json(alignment)}
    out.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out / "change.json", json.dumps(doc, indent=1, default=_json_default))
    write_change_html(out / "change.html", doc, None)
    return e


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON: {type(o).__name__}")


def _grid(result, old: MapBundle) -> T.Dem:
    """The change's grid as a `Dem` (the rasters' writers take one): the old map's DEM grid."""
    g = result.grid
    shape = tuple(getattr(g, "shape", old.dem.shape))
    return T.Dem(np.zeros(shape), np.zeros(shape, np.int32), float(g.x_min), float(g.y_max), float(g.cell_m))


def _write_rasters(out: Path, result, old: MapBundle, max_px: int) -> tuple[dict, float]:
    """dod.tif (DoD, changed, threshold) and dod.png on the old grid; (the files' facts, the picture's scale)."""
    grid = _grid(result, old)
    dod = np.asarray(result.dod, float)
    changed = np.where(np.isfinite(dod), np.asarray(result.changed, bool).astype(float), np.nan)
    bands = np.stack([dod, changed, np.asarray(result.threshold_m, float)])
    names = ["height change, new minus old [m] (NaN: not compared)",
             "changed: 1 over the detection threshold, 0 under (NaN: not compared)",
             "detection threshold [m], from both maps' uncertainty and the alignment"]
    info = write_raster(out / "dod.tif", bands, grid, geo=old.georef, bands=names, units=["m", "flag", "m"],
                        resampling=["bilinear", "nearest", "bilinear"],
                        description="DEM of difference (new minus old) on the previous map's grid")
    scale = dod_scale_m(dod)
    atomic.write_bytes(out / "dod.png", png_bytes(dod_picture(dod, result.changed, scale, max_px)))
    # The same rasters on the previous map's own {W} grid (dod.tif may be warped to UTM): what
    # `slopemap evaluate` and scripts in {W} read back without resampling.
    with atomic.atomic_path(out / "change.npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, dod=dod.astype(np.float32), changed=np.asarray(result.changed, bool),
                                threshold_m=np.asarray(result.threshold_m, np.float32),
                                x_min=grid.x_min, y_max=grid.y_max, cell_m=grid.cell_m)
    return {"dod": info, "picture": "dod.png", "npz": "change.npz"}, scale


def _write_site_map(out: Path, old: MapBundle, new: MapBundle, alignment) -> dict:
    """site_dem.tif + site_dem.npz (the old map with the new flight's measured cells) and the seam."""
    site, seam = merge_site_map(old, new.dem, alignment)
    window = float((old.report.get("terrain") or {}).get("slope_window_m") or 1.5)
    write_dem(out / "site_dem.npz", site, T.slope_map(site, window))
    grid, bands, units, how = dem_bands(site, "height above the previous map's machine origin", old.georef)
    info = write_raster(out / "site_dem.tif", grid, site, geo=old.georef, bands=bands, units=units, resampling=how,
                        description="site map: the previous map with the new flight's cells put in; "
                                    f"band 1: {bands[0]}")
    return {"files": {"tif": "site_dem.tif", "npz": "site_dem.npz", "grid_w": info.get("grid_w")},
            "seam": seam.to_json_dict(),
            "new_covers_fraction": seam.replaced_cells / max(1, seam.replaced_cells + seam.kept_cells)}


def _say(progress, stage: str, fraction: float, message: str = "") -> None:
    if progress is not None:
        progress(stage, fraction, message)


def run_change(old_dir, new_dir, out_dir, conf: dict, progress=None):
    """Compare the flight in `new_dir` with the previous map in `old_dir`; write the products into `out_dir`.

    ChangeError: "not_a_map" (either folder), "same_flight", "different_sites", "not_aligned" (with the
    RMS), or what `align`/`change` raise; every refusal is written to change.json first. A previous run's
    products in `out_dir` are removed first (`clear_products`); other files there are left alone.
    `progress(stage, fraction, message)` as the pipeline's (`core.progress.StageProgress`)."""
    out = Path(out_dir)
    if out.is_dir():
        clear_products(out)
    try:
        old, new = load_map(old_dir), load_map(new_dir)
    except ChangeError as e:
        raise _refuse(out, old_dir, new_dir, e) from None
    from . import align, change  # the change maths; imported here so the products load without them

    out.mkdir(parents=True, exist_ok=True)
    try:
        same_flight(old, new)
        same_site(old, new)
        _say(progress, "align", 0.0)
        alignment = align.align_maps(old, new, conf)
        _say(progress, "align", 1.0, f"rms {alignment.rms_m * 1000:.0f} mm")
    except ChangeError as e:
        raise _refuse(out, old, new, e) from None
    if not alignment.trustworthy:
        e = ChangeError(f"the new flight could not be aligned to the previous map ({alignment.method}, RMS "
                        f"{alignment.rms_m * 1000:.0f} mm on {alignment.stable_cells} stable cells): "
                        f"{alignment.reason}", code="not_aligned", details={"rms_m": alignment.rms_m})
        raise _refuse(out, old, new, e, alignment)
    try:
        _say(progress, "change", 0.0)
        result = change.compute_change(old, new, alignment, conf)
    except ChangeError as e:
        raise _refuse(out, old, new, e, alignment) from None
    _say(progress, "products", 0.0)
    _write_products(out, result, old, new, alignment, conf)
    _say(progress, "products", 1.0)
    return result


def _write_products(out: Path, result, old: MapBundle, new: MapBundle, alignment, conf: dict) -> dict:
    max_px = int(((conf.get("products") or {}).get("picture_max_px")) or 1200)
    files, scale = _write_rasters(out, result, old, max_px)
    site = _write_site_map(out, old, new, alignment)
    doc = {"schema": CHANGE_SCHEMA, "status": "ok", **result.to_json_dict(), "old_flight": _flight(old),
           "new_flight": _flight(new), "alignment": _alignment_json(alignment),
           "machine": _machine(alignment), "slope_now_over_limit": _over_limit(result, old),
           "site_map": site, "files": {"dod_tif": "dod.tif", "dod_png": "dod.png", "dod_npz": "change.npz", "page": "change.html",
                                       **site["files"]},
           "picture": {"scale_m": scale, "colours": "red lower (cut), blue higher (fill), pale under the "
                       "detection threshold, grey not compared (no ground in either map, "
                       "or under either machine's footprint)"},
           "georeference": old.georef, "dod_grid_w": files["dod"].get("grid_w")}
    atomic.write_text(out / "change.json", json.dumps(doc, indent=1, default=_json_default))
    write_change_html(out / "change.html", doc, (out / "dod.png").read_bytes())
    return doc


def _machine(a) -> dict:
    """Where the machine went between the flights, in words' numbers: moved, horizontal shift, turn."""
    s = [float(v) for v in a.machine_shift_m]
    return {"moved": bool(a.machine_moved), "shift_m": s, "horizontal_shift_m": math.hypot(s[0], s[1]),
            "turn_deg": float(a.machine_turn_deg), "tilt_change_deg": float(a.machine_tilt_change_deg)}


def _over_limit(result, old: MapBundle) -> dict:
    """The cells that crossed the climb limit: their area and where (bounding box and centre in old {W})."""
    m = np.asarray(result.slope_now_over_limit, bool)
    g = _grid(result, old)
    out = {"cells": int(m.sum()), "area_m2": float(m.sum()) * g.cell_m ** 2,
           "climb_limit_deg": float(getattr(result, "climb_limit_deg", old.climb_limit_deg))}
    if m.any():
        X, Y = g.centres()
        out.update(centre_w=[float(X[m].mean()), float(Y[m].mean())],
                   bbox_w=[float(X[m].min()), float(Y[m].min()), float(X[m].max()), float(Y[m].max())])
    return out
