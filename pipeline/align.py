"""Relate a new flight's map to the site's previous one: `new_to_old`, x_old = new_to_old @ x_new in {W}.

Both maps sit in machine-anchored {W} frames (origin at the machine frame {R}, levelled by the IMU). If
the machine did not move between the flights (the IMU's roll/pitch/yaw, the marker corners and the GPS
origins agree within their own noise), the two frames coincide and the marker corners fix the small
rest ("markers"). Otherwise the frames differ by the machine's own move, and the stable terrain fixes it:
a GPS seed (the georeferences place the new origin in the old map's local plane, `core.geodesy`), a
coarse grid search around it, then a trimmed point-to-plane ICP of the new cloud on the old DEM,
excluding both machine footprints ("terrain"). The result says when it is not to be trusted, and why:
a change map from a bad alignment shows the misalignment as earthworks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.geodesy import enu_from_geodetic
from . import change_maths as cm
from . import terrain

__all__ = ["Alignment", "align_maps", "footprints", "machine_still", "stable_ground"]


@dataclass(frozen=True)
class Alignment:
    method: str
    """"markers" (machine still: the frames equal up to marker noise) or "terrain"."""
    new_to_old: np.ndarray
    """4x4 rigid: x_old = new_to_old @ x_new (new flight's {W} → old flight's {W})."""
    rms_m: float
    """Marker corners' fit RMS ("markers") or the height differences' RMS on stable ground ("terrain")."""
    stable_cells: int
    stable_fraction: float
    machine_moved: bool
    machine_shift_m: tuple[float, float, float]
    """The machine frame's origin, new minus old, in old {W}."""
    machine_turn_deg: float
    """About the vertical, counter-clockwise seen from above."""
    machine_tilt_change_deg: float
    trustworthy: bool
    reason: str
    seed: str
    """"gps", "markers" or "identity"."""

    def to_json_dict(self) -> dict:
        d = dict(self.__dict__)
        d["new_to_old"] = np.asarray(self.new_to_old, float).round(6).tolist()
        d["machine_shift_m"] = [round(float(v), 4) for v in self.machine_shift_m]
        return {k: (float(v) if isinstance(v, np.floating) else v) for k, v in d.items()}


def align_maps(old, new, conf: dict) -> Alignment:
    """The new map's {W} in the old one's; `trustworthy` False with a `reason` when it cannot be told."""
    still, why = machine_still(old, new, conf["change"])
    if still:
        a = _by_markers(old, new, conf)
        if a.trustworthy:
            return a
        why = a.reason
    return _by_terrain(old, new, conf, why)


# -- machine still: the markers ------------------------------------------------------------------------

def _common_corners(old, new) -> tuple[np.ndarray, np.ndarray]:
    ids = sorted(set(old.markers_w or {}) & set(new.markers_w or {}))
    if not ids:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return (np.concatenate([np.asarray(old.markers_w[i], float).reshape(-1, 3) for i in ids]),
            np.concatenate([np.asarray(new.markers_w[i], float).reshape(-1, 3) for i in ids]))


def _angle_diff(a: float, b: float) -> float:
    return (float(b) - float(a) + 180.0) % 360.0 - 180.0


def machine_still(old, new, cc: dict) -> tuple[bool, str]:
    """(still, why not): the IMU attitude, the marker corners and the GPS origins all say it stayed."""
    co, cn = _common_corners(old, new)
    if len(co) < 3:
        return False, "no marker seen in both flights"
    ao, an = old.attitude or {}, new.attitude or {}
    for k in ("roll", "pitch"):
        if ao.get(f"{k}_deg") is None or an.get(f"{k}_deg") is None:
            return False, f"no {k} in both flights' attitude"
        s = math.hypot(ao.get(f"{k}_std_deg") or 0.0, an.get(f"{k}_std_deg") or 0.0)
        d = abs(_angle_diff(ao[f"{k}_deg"], an[f"{k}_deg"]))
        if d > max(cc["still_tilt_deg"], 3.0 * s):
            return False, f"the machine's {k} changed by {d:.2f}°"
    if ao.get("yaw_deg") is not None and an.get("yaw_deg") is not None:
        d = abs(_angle_diff(ao["yaw_deg"], an["yaw_deg"]))
        if d > cc["still_yaw_deg"]:
            return False, f"the machine's yaw changed by {d:.1f}°"
    rms = float(np.sqrt(np.mean(np.sum((cn - co) ** 2, axis=1))))
    if rms > cc["still_marker_m"]:
        return False, f"the marker corners moved by {rms:.3f} m RMS in {{W}}"
    gps = _gps_shift(old.georef, new.georef)
    if gps is not None and math.hypot(gps[0], gps[1]) > cc["still_gps_m"]:
        return False, f"the GPS origins are {math.hypot(gps[0], gps[1]):.1f} m apart"
    return True, ""


def _by_markers(old, new, conf: dict) -> Alignment:
    co, cn = _common_corners(old, new)
    T, rms = cm.rigid_fit(cn, co)
    st = stable_ground(old, new, T, conf)
    cc = conf["change"]
    ok = st["stable_fraction"] >= cc["min_stable_fraction"] and rms <= cc["max_rms_m"]
    reason = "" if ok else (f"the markers agree ({rms:.3f} m) but only {st['stable_fraction']:.0%} of the ground "
                            "does: the frames do not coincide")
    return _result(old, new, "markers", T, rms, st, False, ok, reason, "markers")


# -- machine moved: the terrain ------------------------------------------------------------------------

def _gps_shift(geo_old: dict | None, geo_new: dict | None) -> np.ndarray | None:
    """The new {W} origin in the old map's local plane (east, north, up), from both georeferences."""
    keys = ("origin_lat_deg", "origin_lon_deg")
    if not geo_old or not geo_new or any(g.get(k) is None for g in (geo_old, geo_new) for k in keys):
        return None
    en = enu_from_geodetic(geo_new["origin_lat_deg"], geo_new["origin_lon_deg"],
                           geo_old["origin_lat_deg"], geo_old["origin_lon_deg"])[0]
    ho, hn = geo_old.get("origin_height_m"), geo_new.get("origin_height_m")
    return np.array([en[0], en[1], (hn - ho) if ho is not None and hn is not None else 0.0])


def footprints(old, new, T: np.ndarray, margin_m: float) -> list[np.ndarray]:
    """Both machines' footprints, (4, 2) x, y polygons in old {W} (none where a map has no markers)."""
    out = []
    for b, move in ((old, np.eye(4)), (new, T)):
        if b.markers_w:
            c = cm.transform(move, np.concatenate([np.asarray(v, float).reshape(-1, 3) for v in b.markers_w.values()]))
            M = None if b.machine_m is None else move @ np.asarray(b.machine_m, float)
            out.append(cm.footprint_polygon(c, M, margin_m))
    return out


def _outside(xy: np.ndarray, polys: list[np.ndarray]) -> np.ndarray:
    keep = np.ones(len(xy), bool)
    for poly in polys:
        keep &= ~terrain.points_in_polygon(xy, poly)
    return keep


def _old_surface(old, polys) -> tuple:
    X, Y = old.dem.centres()
    h = old.dem.heights.copy()
    h[~_outside(np.column_stack([X.ravel(), Y.ravel()]), polys).reshape(h.shape)] = np.nan
    return h, old.dem.x_min, old.dem.y_max, old.dem.cell_m


def stable_ground(old, new, T: np.ndarray, conf: dict) -> dict:
    """The new cloud moved by T, re-gridded on the old DEM (both footprints out): the cells compared,
    those within min_detectable_m of the old height (stable) and their share, and the RMS difference
    over every compared cell but gross changes (|dh| >= gross_change_m). The RMS is not taken on the
    stable cells alone: a slid alignment or a distorted map leaves 10-25 cm misfits that the 10 cm
    cut would hide (4 cm "on the inliers" where the truly unchanged ground showed 10 cm)."""
    polys = footprints(old, new, T, conf["terrain"]["machine_margin_m"])
    p = cm.transform(T, new.cloud)
    p = p[_outside(p[:, :2], polys)]
    surf = _old_surface(old, polys)
    try:
        d = terrain.build_dem(p, old.dem.cell_m, bounds=old.dem.bounds)
    except ValueError:
        return {"compared": 0, "stable_cells": 0, "stable_fraction": 0.0, "rms_m": math.inf}
    dod = d.heights - surf[0]
    comp = np.isfinite(dod)
    cc = conf["change"]
    stable = comp & (np.abs(dod) < cc["min_detectable_m"])
    ground = comp & (np.abs(dod) < cc["gross_change_m"])
    n = int(comp.sum())
    return {"compared": n, "stable_cells": int(stable.sum()), "stable_fraction": float(stable.sum()) / max(1, n),
            "rms_m": float(np.sqrt(np.mean(dod[ground] ** 2))) if ground.any() else math.inf}


def _new_points(old, new, conf: dict, n_max: int) -> np.ndarray:
    polys = footprints(new, new, np.eye(4), conf["terrain"]["machine_margin_m"])[:1] if new.markers_w else []
    p = np.asarray(new.cloud, float).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1) & _outside(p[:, :2], polys)]
    if len(p) > n_max:
        p = p[np.random.default_rng(0).choice(len(p), n_max, replace=False)]
    return p


def _relief_points(new, conf: dict) -> tuple[np.ndarray, np.ndarray]:
    """The new DEM's measured cells off its machine (x, y, h in new {W}) and their relief."""
    cc = conf["change"]
    d = new.dem
    rel = cm.relief(d.heights, d.cell_m, cc["relief_window_m"])
    X, Y = d.centres()
    p = np.column_stack([X.ravel(), Y.ravel(), d.heights.ravel()])
    r = rel.ravel()
    polys = footprints(new, new, np.eye(4), conf["terrain"]["machine_margin_m"])[:1] if new.markers_w else []
    keep = np.isfinite(r) & np.isfinite(p[:, 2]) & _outside(p[:, :2], polys)
    return p[keep], r[keep]


def _seed(old, new, surf, conf: dict) -> tuple[np.ndarray | None, str, float]:
    """(T, seed, relief score): the GPS seed (or identity), placed in x, y and yaw by the relief of both
    DEMs, then lifted to the old heights by the median height difference."""
    cc = conf["change"]
    gps = _gps_shift(old.georef, new.georef)
    T0 = np.eye(4)
    if gps is not None:
        T0[:3, 3] = gps
    p, r = _relief_points(new, conf)
    rel_old = (cm.relief(surf[0], surf[3], cc["relief_window_m"]),) + surf[1:]
    few = np.random.default_rng(0).choice(len(p), min(len(p), int(cc["coarse_points"])), replace=False)
    T, score = cm.relief_search(p[few], r[few], rel_old, T0, cc["coarse_search_m"], cc["coarse_step_m"],
                                cc["coarse_yaw_deg"], cc["coarse_yaw_step_deg"], cc["relief_cap_m"],
                                cc["min_overlap_fraction"], levels=1)
    if T is not None:
        many = np.random.default_rng(1).choice(len(p), min(len(p), 8 * int(cc["coarse_points"])), replace=False)
        T, score = cm.relief_search(p[many], r[many], rel_old, T, cc["coarse_step_m"], cc["coarse_step_m"] / 5.0,
                                    cc["coarse_yaw_step_deg"], cc["coarse_yaw_step_deg"] / 5.0, cc["relief_cap_m"],
                                    cc["min_overlap_fraction"], levels=2)
    if T is None:
        return None, "gps" if gps is not None else "identity", math.inf
    q = cm.transform(T, p)
    dz = q[:, 2] - cm.sample_surface(*surf, q[:, 0], q[:, 1])[0]
    if np.isfinite(dz).any():
        T = T.copy()
        T[2, 3] -= float(np.nanmedian(dz))
    return T, "gps" if gps is not None else "identity", score


def _by_terrain(old, new, conf: dict, why_moved: str) -> Alignment:
    cc = conf["change"]
    polys = footprints(old, old, np.eye(4), conf["terrain"]["machine_margin_m"])
    surf = _old_surface(old, polys)
    pts = _new_points(old, new, conf, int(cc["icp_max_points"]))
    T, seed, _score = _seed(old, new, surf, conf)
    none = {"compared": 0, "stable_cells": 0, "stable_fraction": 0.0, "rms_m": math.inf}
    if T is None:
        return _result(old, new, "terrain", np.eye(4), math.inf, none, True, False,
                       f"the new map overlaps the old one by less than {cc['min_overlap_fraction']:.0%} "
                       f"anywhere within ±{cc['coarse_search_m']} m of the {seed} seed", seed)
    icp = cm.icp_point_to_plane(pts, surf, T, tuple(cc["icp_trim"]), int(cc["icp_max_iterations"]),
                                cc["icp_converged_m"])
    st = stable_ground(old, new, icp.T, conf) if np.isfinite(icp.rms_m) else none
    problem = _terrain_problem(icp, st, cc)
    reason = problem or f"the machine moved ({why_moved}): aligned on the stable terrain, seeded by {seed}"
    return _result(old, new, "terrain", icp.T, st["rms_m"], st, True, not problem, reason, seed)


def _terrain_problem(icp: cm.IcpResult, st: dict, cc: dict) -> str:
    """Why the terrain alignment is not to be trusted ("" when it is)."""
    if icp.overlap < cc["min_overlap_fraction"]:
        return f"the maps overlap by {icp.overlap:.0%} of the new points (at least {cc['min_overlap_fraction']:.0%})"
    if icp.conditioning < cc["icp_min_conditioning"]:
        return (f"the ground is too flat or featureless to fix the horizontal position and heading "
                f"(conditioning {icp.conditioning:.1e} < {cc['icp_min_conditioning']:.1e})")
    if not icp.converged:
        return f"the terrain registration did not converge in {icp.iterations} iterations"
    if st["stable_fraction"] < cc["min_stable_fraction"]:
        return (f"only {st['stable_fraction']:.0%} of the compared ground is stable "
                f"(at least {cc['min_stable_fraction']:.0%})")
    if st["rms_m"] > cc["max_rms_m"]:
        return (f"the maps differ by {st['rms_m']:.3f} m RMS over the ground that did not grossly change (at most "
                f"{cc['max_rms_m']} m): a slid alignment, or one map distorted")
    return ""


def _result(old, new, method, T, rms, st, moved, ok, reason, seed) -> Alignment:
    shift, turn, tilt = machine_motion(old.machine_m, new.machine_m, T)
    return Alignment(method, T, float(rms), int(st["stable_cells"]), float(st["stable_fraction"]), bool(moved),
                     shift, turn, tilt, bool(ok), reason, seed)


def machine_motion(m_old, m_new, T: np.ndarray) -> tuple[tuple[float, float, float], float, float]:
    """(shift of {R}'s origin in old {W}, turn about the vertical, tilt change) of the machine between the
    flights, from each map's M (identity where a map has none) and new_to_old."""
    Mo = np.eye(4) if m_old is None else np.asarray(m_old, float)
    Mn = T @ (np.eye(4) if m_new is None else np.asarray(m_new, float))
    shift = tuple(float(v) for v in Mn[:3, 3] - Mo[:3, 3])
    turn = _angle_diff(math.degrees(math.atan2(Mo[1, 0], Mo[0, 0])), math.degrees(math.atan2(Mn[1, 0], Mn[0, 0])))
    tilt = math.degrees(math.acos(float(np.clip(Mo[:3, 2] @ Mn[:3, 2], -1.0, 1.0))))
    return shift, turn, tilt
