"""A processed flight's map as one value (`MapBundle`, `load_map`), and the site map a partial new flight updates.

A change between two flights needs more of a map than its DEM: the per-cell uncertainty, the cloud, the
markers' corners and the machine's pose in {W}, the georeference (where {W}'s origin is on the Earth)
and the flight's time. `load_map` gathers them from the folder `slopemap process` (or the daemon)
wrote, and refuses a folder that holds no finished map with `ChangeError` ("not_a_map") and a reason.

`merge_site_map` is the incremental site map: when a new flight covers part of the site, the site map
is the old one with the new flight's measured cells put in (on the old map's grid, in its frame), and
the seam between them is reported, since a height step along it means a bad alignment or a real change
at the edge of the new flight.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import terrain as T
from .errors import ChangeError, InputError
from .products import load_dem, read_ply

__all__ = ["MapBundle", "Seam", "load_map", "merge_site_map", "resample_dem"]


@dataclass(frozen=True)
class MapBundle:
    """What a change between flights reads of one processed flight, every position in its own {W}."""

    dir: Path
    flight_id: str
    dem: T.Dem
    """With its confidence band where dem.npz has one."""
    slope: np.ndarray
    """(rows, cols) slope [deg] on the DEM's grid."""
    dem_sigma: np.ndarray | None
    """(rows, cols) standard uncertainty of each cell's height [m] (`products.cell_sigma`; NaN: too few
    points); None for a dem.npz written before it was stored."""
    cloud: np.ndarray
    """(N, 3) the corrected cloud in {W} (cloud.ply; else the model's points; else the DEM's cells)."""
    markers_w: dict[int, np.ndarray] | None
    """marker id → (4, 3) triangulated corners in {W}; None on a map not corrected through markers."""
    machine_m: np.ndarray | None
    """(4, 4) M, machine frame {R} → {W}; None where the report gives none (a GPS-only map)."""
    attitude: dict
    georef: dict | None
    climb_limit_deg: float
    time_ns: int | None
    """The flight's start (report ``input.time.start_ns``)."""
    report: dict = field(default_factory=dict, repr=False)
    cloud_source: str = "cloud.ply"


def _not_a_map(d: Path, why: str) -> ChangeError:
    return ChangeError(f"{d}: not a processed map: {why}", code="not_a_map", details={"dir": str(d)})


def _read_report(d: Path) -> dict:
    """report.json of a finished run (ok or degraded), or ChangeError("not_a_map") saying what it is instead."""
    if not d.is_dir():
        raise _not_a_map(d, "no such folder" if not d.exists() else "a file, not a folder")
    try:
        r = json.loads((d / "report.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise _not_a_map(d, "no report.json (give the output folder of `slopemap process`)") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise _not_a_map(d, f"report.json is unreadable ({type(e).__name__})") from None
    if not isinstance(r, dict):
        raise _not_a_map(d, "report.json is not a report")
    status = r.get("status")
    if status == "failed":
        f = r.get("failure") if isinstance(r.get("failure"), dict) else {}
        raise _not_a_map(d, f"the run failed ({f.get('code')}: {f.get('reason')})")
    if status not in ("ok", "degraded"):
        raise _not_a_map(d, f"the run has not finished (status {status!r})")
    return r


def _dem_extras(d: Path, dem: T.Dem) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(confidence band, sigma_m) of dem.npz where it holds them with the DEM's shape, else None each."""
    try:
        with np.load(d / "dem.npz", allow_pickle=False) as z:
            out = [np.asarray(z[k]) if k in z.files else None for k in ("confidence", "sigma_m")]
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None, None
    conf, sigma = (a if a is not None and a.shape == dem.shape else None for a in out)
    return (conf.astype(np.uint8) if conf is not None else None,
            sigma.astype(float) if sigma is not None else None)


def _cloud(d: Path, dem: T.Dem) -> tuple[np.ndarray, str]:
    """The corrected cloud in {W}: cloud.ply, else the corrected model's points, else the DEM's cells."""
    if (d / "cloud.ply").is_file():
        try:
            return read_ply(d / "cloud.ply")[0], "cloud.ply"
        except (OSError, ValueError, KeyError, StopIteration):
            pass
    if (d / "model" / "points3D.bin").is_file() or (d / "model" / "points3D.txt").is_file():
        try:
            import pycolmap

            rec = pycolmap.Reconstruction(str(d / "model"))
            xyz = np.array([p.xyz for p in rec.points3D.values()], float).reshape(-1, 3)
            if len(xyz):
                return xyz, "model"
        except Exception:  # noqa: BLE001 - an unreadable model leaves the DEM's cells, said in cloud_source
            pass
    return dem.valid_points(), "dem cells"


def markers_w_from_report(r: dict) -> dict[int, np.ndarray] | None:
    """marker id → (4, 3) corners in {W}: the report's triangulated corners (in the model's frame {O})
    through the correction's ``sim3_W_from_O``; None on a GPS-only map or without corners. A corner not
    triangulated is NaN."""
    cor, mk = r.get("correction") or {}, r.get("markers") or {}
    sim = cor.get("sim3_W_from_O")
    if cor.get("method") != "markers" or not isinstance(sim, dict) or not mk.get("corners"):
        return None
    s, R, t = float(sim["scale"]), np.asarray(sim["rotation"], float), np.asarray(sim["translation"], float)
    out: dict[int, np.ndarray] = {}
    for c in mk["corners"]:
        q = out.setdefault(int(c["marker"]), np.full((4, 3), np.nan))
        xyz = np.asarray(c.get("xyz") or [np.nan] * 3, float)
        if 0 <= int(c["corner"]) < 4 and xyz.shape == (3,):
            q[int(c["corner"])] = s * R @ xyz + t
    return out or None


def load_map(flight_dir) -> MapBundle:
    """The map in `flight_dir` (a `slopemap process` output or a daemon flight's map folder).

    ChangeError "not_a_map": no folder, no or unreadable report.json, a failed or unfinished run, no
    readable DEM."""
    d = Path(flight_dir)
    r = _read_report(d)
    try:
        dem, slope = load_dem(d)
    except InputError as e:
        raise _not_a_map(d, e.reason) from None
    conf_band, sigma = _dem_extras(d, dem)
    dem = T.Dem(dem.heights, dem.counts, dem.x_min, dem.y_max, dem.cell_m, conf_band)
    cloud, source = _cloud(d, dem)
    m = (r.get("correction") or {}).get("M")
    t = ((r.get("input") or {}).get("time") or {}).get("start_ns")
    return MapBundle(d, str(r.get("flight_id") or d.name), dem, slope, sigma, cloud, markers_w_from_report(r),
                     np.asarray(m, float) if m is not None else None, dict(r.get("attitude") or {}),
                     r.get("georeference"), float((r.get("terrain") or {}).get("climb_limit_deg") or 30.0),
                     int(t) if isinstance(t, (int, float)) else None, r, source)


# -- the incremental site map -------------------------------------------------------------------------

@dataclass(frozen=True)
class Seam:
    """The boundary between the cells the new flight replaced and the old map's cells kept."""

    length_m: float
    """Length of the boundary (cell edges between a replaced and a kept measured cell)."""
    edges: int
    median_step_m: float | None
    """Median of (new − old height) across those edges (None: no edge); a real step is a bad alignment
    or a real change at the new flight's edge."""
    p95_abs_step_m: float | None
    replaced_cells: int
    kept_cells: int
    added_cells: int
    """New cells where the old map had none (the site map grew)."""

    def to_json_dict(self) -> dict:
        return dict(self.__dict__)


def _new_cells(dem: T.Dem, new_to_old: np.ndarray, grid: T.Dem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each of `grid`'s cells (the old map's, in the old {W}): the (row, col) of `dem`'s cell (a new
    flight, in its {W}) under it, and that cell's height in the old frame (NaN: `dem` has none there).

    The old cell centre goes into the new frame (old_to_new at the height found, refined once so a
    tilted transform's height does not shift the point), the height is read there (nearest cell) and
    brought back into the old frame."""
    A = np.asarray(new_to_old, float)
    inv = np.linalg.inv(A)
    X, Y = grid.centres()
    target = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    pn = inv[:3, :3] @ target + inv[:3, 3:4]
    for _ in range(3):
        r, c = dem.index(pn[0], pn[1])
        ok = (r >= 0) & (r < dem.shape[0]) & (c >= 0) & (c < dem.shape[1])
        zn = np.full(X.size, np.nan)
        zn[ok] = dem.heights[r[ok], c[ok]]
        po = A[:3, :3] @ np.stack([pn[0], pn[1], np.nan_to_num(zn)]) + A[:3, 3:4]
        shift = np.stack([X.ravel() - po[0], Y.ravel() - po[1], np.zeros(X.size)])
        pn = pn + inv[:3, :3] @ shift
    h = np.where(np.isfinite(zn), po[2], np.nan).reshape(grid.shape)
    return np.where(ok, r, -1).reshape(grid.shape), np.where(ok, c, -1).reshape(grid.shape), h


def _new_band(dem: T.Dem, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The confidence band of `dem`'s cells at (r, c) (-1: outside); measured (`T.SPARSE`) where it has none."""
    inside = r >= 0
    rr, cc = np.clip(r, 0, None), np.clip(c, 0, None)
    band = dem.confidence if dem.confidence is not None else np.where(np.isfinite(dem.heights), T.SPARSE, T.EMPTY)
    return np.where(inside, band[rr, cc], T.EMPTY).astype(np.uint8)


def resample_dem(dem: T.Dem, new_to_old: np.ndarray, grid: T.Dem, measured_only: bool = False) -> np.ndarray:
    """`dem`'s heights (a new flight, in its {W}) on `grid`'s cells (the old map's, in the old {W}),
    nearest cell, NaN where `dem` has none; `measured_only`: NaN also where its confidence band says
    interpolated (an interpolated cell is a guess, not a measurement)."""
    r, c, h = _new_cells(dem, new_to_old, grid)
    if measured_only:
        h = np.where(_new_band(dem, r, c) >= T.SPARSE, h, np.nan)
    return h


def merge_site_map(old: MapBundle, new_dem: T.Dem, alignment) -> tuple[T.Dem, Seam]:
    """The site map: the old map with the new flight's cells in their place (on the old grid, in the old
    {W}); the rest of the old map kept. `alignment.new_to_old` takes the new flight's {W} into the old one's.

    A new measured cell (SfM or dense) replaces the old one; a new interpolated cell only an old cell
    that was not measured either (interpolated or empty): an interpolated cell is a guess, and where the
    old flight measured the ground its measurement stays. The seam is reported (`seam`)."""
    r, c, h_new = _new_cells(new_dem, alignment.new_to_old, old.dem)
    band_new = np.where(np.isfinite(h_new), _new_band(new_dem, r, c), T.EMPTY)
    g = old.dem
    band_old = g.confidence if g.confidence is not None else np.where(np.isfinite(g.heights), T.SPARSE, T.EMPTY)
    take = (band_new >= T.SPARSE) | ((band_new == T.INTERPOLATED) & (band_old < T.SPARSE))
    heights = np.where(take, h_new, g.heights)
    conf = np.where(take, band_new, band_old).astype(np.uint8)
    site = T.Dem(heights, np.where(take, 0, g.counts), g.x_min, g.y_max, g.cell_m, conf)
    return site, seam(take, np.where(take, h_new, np.nan), g.heights, g.cell_m)


def seam(take: np.ndarray, h_new: np.ndarray, h_old: np.ndarray, cell_m: float) -> Seam:
    """The seam between replaced cells (`take`) and kept old cells with a height: its length (cell edges
    between the two, 4-neighbours) and the height step the merged surface has across it beyond the old
    surface's own relief: new − old at the replaced cell of each edge (where the old map had no height
    there, the difference to the kept neighbour itself)."""
    kept = ~take & np.isfinite(h_old)
    steps = []
    for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        for t_side, k_side in ((a, b), (b, a)):
            e = take[t_side] & kept[k_side]
            d = h_new[t_side] - h_old[t_side]
            raw = h_new[t_side] - h_old[k_side]
            steps.append(np.where(np.isfinite(d), d, raw)[e])
    s = np.concatenate(steps) if steps else np.zeros(0)
    s = s[np.isfinite(s)]
    return Seam(float(len(s) * cell_m), int(len(s)), float(np.median(s)) if len(s) else None,
                float(np.percentile(np.abs(s), 95)) if len(s) else None, int(take.sum()),
                int(kept.sum()), int((take & ~np.isfinite(h_old)).sum()))
