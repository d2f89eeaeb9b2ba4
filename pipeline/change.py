"""What changed between two flights of a site, on the old map's DEM grid: DoD, changed regions, volumes, slopes.

The new cloud, moved into the old {W} by the alignment, is re-gridded on the old DEM's grid with the
DEM's own rule (per-cell median, `terrain.build_dem`), so both heights of a cell come from the same
square of ground. A cell changed where |new − old| is over max(min_detectable, k·σ): σ from both maps'
own uncertainty (the per-cell spread of the points, at least the confidence band's sigma) and the
alignment's residual, so a rough or sparse map flags less and says so. Changed cells group into cut and
fill regions (hysteresis: seeds at the threshold grow through same-signed cells over grow_k·σ, so a
mound's shallow skirt counts in its volume); both machine footprints are left out: the machine is not
terrain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import change_maths as cm
from . import terrain
from .align import Alignment, footprints
from .errors import ChangeError

__all__ = ["ChangeGrid", "ChangeRegion", "ChangeResult", "compute_change"]


@dataclass(frozen=True)
class ChangeGrid:
    """The old map's DEM grid (`terrain.Dem` conventions: row 0 north, column 0 west)."""
    x_min: float
    y_max: float
    cell_m: float
    shape: tuple[int, int]

    def to_json_dict(self) -> dict:
        return {"x_min": self.x_min, "y_max": self.y_max, "cell_m": self.cell_m, "shape": list(self.shape)}


@dataclass(frozen=True)
class ChangeRegion:
    id: int
    kind: str
    """"cut" (ground lower now) or "fill" (higher)."""
    area_m2: float
    volume_m3: float
    """Positive for both kinds."""
    volume_sigma_m3: float
    max_abs_m: float
    centroid_w: tuple[float, float]
    bbox_w: tuple[float, float, float, float]
    """(x_min, y_min, x_max, y_max) in old {W}."""

    def to_json_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class ChangeResult:
    grid: ChangeGrid
    dod: np.ndarray
    """New − old height per cell [m]; NaN where either is missing or a machine stands."""
    threshold_m: np.ndarray
    changed: np.ndarray
    cut_m3: float
    fill_m3: float
    net_m3: float
    """fill − cut."""
    volume_sigma_m3: float
    regions: list[ChangeRegion]
    compared_area_m2: float
    changed_area_m2: float
    slope_old: np.ndarray
    slope_new: np.ndarray
    slope_now_over_limit: np.ndarray
    """Cells under the climb limit on the old map and at or over it on the new one."""
    alignment: Alignment
    climb_limit_deg: float = 20.0

    def to_json_dict(self) -> dict:
        a = self.cell_area
        return {"grid": self.grid.to_json_dict(), "cut_m3": self.cut_m3, "fill_m3": self.fill_m3,
                "net_m3": self.net_m3, "volume_sigma_m3": self.volume_sigma_m3,
                "compared_area_m2": self.compared_area_m2, "changed_area_m2": self.changed_area_m2,
                "threshold_m": {"min": _stat(np.nanmin, self.threshold_m), "median": _stat(np.nanmedian, self.threshold_m)},
                "regions": [r.to_json_dict() for r in self.regions], "climb_limit_deg": self.climb_limit_deg,
                "slope_now_over_limit_m2": float(self.slope_now_over_limit.sum()) * a,
                "alignment": self.alignment.to_json_dict()}

    @property
    def cell_area(self) -> float:
        return self.grid.cell_m ** 2


def _stat(f, a: np.ndarray) -> float | None:
    return float(f(a)) if np.isfinite(a).any() else None


def compute_change(old, new, alignment: Alignment, conf: dict) -> ChangeResult:
    """The change from `old` to `new` on the old DEM's grid; ChangeError when the alignment is not trusted."""
    if not alignment.trustworthy:
        raise ChangeError(f"the flights cannot be compared: {alignment.reason}", code="alignment_untrusted")
    cc, g = conf["change"], old.dem
    T = np.asarray(alignment.new_to_old, float)
    off = _footprint_cells(old, new, T, conf)
    new_h, sig_new = _new_on_old_grid(old, new, T, off, cc, conf["terrain"]["fill_holes_m"])
    old_h = np.where(off, np.nan, g.heights)
    band = g.confidence if g.confidence is not None else np.where(np.isfinite(g.heights), terrain.SPARSE, 0)
    compared = np.isfinite(old_h) & np.isfinite(new_h) & (band >= terrain.INTERPOLATED)
    if not compared.any():
        raise ChangeError("the flights cannot be compared: no cell of the old map is measured in the new one",
                          code="no_overlap")
    dod = np.where(compared, new_h - old_h, np.nan)
    sig_old = _old_sigma(old, band, cc)
    sig = np.sqrt(sig_old ** 2 + sig_new ** 2)
    thr = np.maximum(cc["min_detectable_m"], cc["k_sigma"] * np.sqrt(sig ** 2 + alignment.rms_m ** 2))
    thr = np.where(compared, thr, np.nan)
    cell_a = g.cell_m ** 2
    changed, masks = cm.grow_regions(dod, np.sqrt(sig ** 2 + alignment.rms_m ** 2), np.nan_to_num(thr, nan=np.inf),
                                     compared, cc["grow_k_sigma"], math.ceil(cc["min_region_m2"] / cell_a - 1e-9))
    skirt = max(0, int(round(cc["volume_skirt_m"] / g.cell_m)))
    regions = [_region(i + 1, kind, m, _with_skirt(m, changed, compared, skirt), dod, sig, alignment.rms_m, g)
               for i, (kind, m) in enumerate(masks)]
    slope_new, over = _slopes(old, new, new_h, compared, conf)
    cut = sum(r.volume_m3 for r in regions if r.kind == "cut")
    fill = sum(r.volume_m3 for r in regions if r.kind == "fill")
    vsig = math.sqrt(sum(r.volume_sigma_m3 ** 2 for r in regions))
    return ChangeResult(ChangeGrid(g.x_min, g.y_max, g.cell_m, g.shape), dod, thr, changed, cut, fill, fill - cut,
                        vsig, regions, float(compared.sum()) * cell_a, float(changed.sum()) * cell_a,
                        np.asarray(old.slope, float), slope_new, over, alignment, float(new.climb_limit_deg))


def _footprint_cells(old, new, T: np.ndarray, conf: dict) -> np.ndarray:
    """Cells of the old grid under either machine (the footprints in old {W})."""
    X, Y = old.dem.centres()
    xy = np.column_stack([X.ravel(), Y.ravel()])
    off = np.zeros(len(xy), bool)
    for poly in footprints(old, new, T, conf["terrain"]["machine_margin_m"]):
        off |= terrain.points_in_polygon(xy, poly)
    return off.reshape(X.shape)


def _new_on_old_grid(old, new, T: np.ndarray, off: np.ndarray, cc: dict, fill_m: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(heights, sigma) of the new map on the old grid: the moved cloud's per-cell median (the DEM's rule)
    and its standard error 1.25·1.4826·MAD/√n, at least the new DEM's band sigma at that ground."""
    g = old.dem
    p = cm.transform(T, new.cloud)
    p = p[np.isfinite(p).all(axis=1)]
    try:
        d = terrain.build_dem(p, g.cell_m, bounds=g.bounds)
    except ValueError:
        raise ChangeError("the flights cannot be compared: the new map has no points", code="no_overlap") from None
    mad = cm.cell_spread(p, d.heights, g.x_min, g.y_max, g.cell_m)
    with np.errstate(invalid="ignore", divide="ignore"):
        se = 1.2533 * 1.4826 * mad / np.sqrt(np.maximum(d.counts, 1))
    band = _new_band(new, T, g)
    # Small holes close as the terrain stage closes them (`terrain.fill_holes`), where the old map has
    # ground; the footprints are blanked first, so a gap beside the machine never takes its roof's heights.
    allowed = np.isfinite(g.heights) & ~off
    h, filled = terrain.fill_holes(np.where(off, np.nan, d.heights), allowed, max(0, int(round(fill_m / g.cell_m))))
    band[filled] = terrain.INTERPOLATED
    return h, np.fmax(np.where(filled, 0.0, np.nan_to_num(se, nan=0.0)), _band_sigma(band, cc))


def _new_band(new, T: np.ndarray, g: terrain.Dem) -> np.ndarray:
    """The new DEM's confidence band at each old cell's ground (the cell centre moved back into new {W})."""
    X, Y = g.centres()
    c = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    q = cm.transform(np.linalg.inv(T), c)
    r, k = new.dem.index(q[:, 0], q[:, 1])
    ok = (r >= 0) & (r < new.dem.shape[0]) & (k >= 0) & (k < new.dem.shape[1])
    nb = new.dem.confidence if new.dem.confidence is not None else \
        np.where(np.isfinite(new.dem.heights), terrain.SPARSE, terrain.EMPTY)
    out = np.full(X.size, terrain.SPARSE, dtype=np.uint8)
    out[ok] = np.maximum(nb[r[ok], k[ok]], terrain.INTERPOLATED)
    return out.reshape(X.shape)


def _band_sigma(band: np.ndarray, cc: dict) -> np.ndarray:
    s = np.full(band.shape, cc["sigma_sparse_m"])
    s[band == terrain.DENSE] = cc["sigma_dense_m"]
    s[band <= terrain.INTERPOLATED] = cc["sigma_interpolated_m"]
    return s


def _old_sigma(old, band: np.ndarray, cc: dict) -> np.ndarray:
    """The old map's per-cell sigma where it gives one, at least its band's sigma."""
    floor = _band_sigma(band, cc)
    if old.dem_sigma is None:
        return floor
    return np.fmax(np.nan_to_num(np.asarray(old.dem_sigma, float), nan=0.0), floor)


def _with_skirt(m: np.ndarray, changed: np.ndarray, compared: np.ndarray, k: int) -> np.ndarray:
    """The region and the compared, unchanged cells within `k` cells of it: the shallow edge under the
    threshold still holds earth, and summing the DoD signed over it adds no bias (its noise cancels)."""
    if k < 1:
        return m
    from scipy import ndimage

    grown = ndimage.binary_dilation(m, structure=np.ones((3, 3), bool), iterations=k)
    return m | (grown & compared & ~changed)


def _region(i: int, kind: str, m: np.ndarray, vm: np.ndarray, dod, sig, rms: float, g: terrain.Dem) -> ChangeRegion:
    """One region; its volume (and sigma) summed signed over `vm`, the region with its skirt."""
    a = g.cell_m ** 2
    X, Y = g.centres()
    vol = abs(float(np.sum(dod[vm]))) * a
    area = float(m.sum()) * a
    vs = math.hypot(math.sqrt(float(np.sum((sig[vm] * a) ** 2))), rms * float(vm.sum()) * a)
    h = g.cell_m / 2
    return ChangeRegion(i, kind, area, vol, vs, float(np.abs(dod[m]).max()), (float(X[m].mean()), float(Y[m].mean())),
                        (float(X[m].min() - h), float(Y[m].min() - h), float(X[m].max() + h), float(Y[m].max() + h)))


def _slopes(old, new, new_h: np.ndarray, compared: np.ndarray, conf: dict) -> tuple[np.ndarray, np.ndarray]:
    """The new map's slope on the old grid (`terrain.slope_map`, same window) and the cells that crossed
    the climb limit: under it before, at or over it now, steeper by at least min_slope_change_deg (ground
    near the limit would otherwise flip with the maps' noise)."""
    g = old.dem
    s = terrain.slope_map(terrain.Dem(new_h, np.isfinite(new_h).astype(np.int32), g.x_min, g.y_max, g.cell_m),
                          conf["terrain"]["slope_window_m"]).slope_deg
    lim = float(new.climb_limit_deg)
    so = np.asarray(old.slope, float)
    with np.errstate(invalid="ignore"):
        over = compared & (s >= lim) & (so < lim) & (s - so >= conf["change"]["min_slope_change_deg"])
    return s, over
