"""The correction stage: the SfM model made metric and level, in the world frame {W}.

Decisions first, each a pure function on arrays (`correct.estimate_marker_sim3` for scale and the
machine frame, `focal` for the vertical scale); then the edge: the model is moved into {W}, each
vertical correction that was decided is applied, and the model is written to ``DIR/model``.

Without markers (no layout, or none seen) `run_gps` scales and levels the model from the photos'
GPS/baro positions instead (`correct.estimate_gps_sim3`): {W} is then east-north-up around the
mean fix horizontally and z = 0 at the take-off point (relative altitudes) or the GPS altitude datum,
and the result says how far to trust it (`GpsFit.expected_*`); the report marks such a map
degraded.

{W} is east-north-up. Its north, on a marker-corrected map (`_north`): the photos' GPS where enough
registered photos have it (the map, levelled by the IMU, turned about z onto the camera centres' GPS
positions, `correct.fit_heading`); else the magnetometer's yaw less the World Magnetic Model's
declination at the photos' or the site's position; else magnetic north or the machine's heading, and
the report says which (`correct.North`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import datetime as _dt
import math

import numpy as np

from ..core import atomic
from . import correct, focal
from .correct import GpsFit, MarkerFit, North, Sim3
from .errors import PipelineError
from .markers import MarkersResult
from .source import FlightInput
from .stages import StageRunner

__all__ = ["CorrectionResult", "north_warnings", "run", "run_gps"]

GPS_SIGMA_FLOOR_M = {"relative_altitude": (0.5, 0.1), "gps_altitude": (0.5, 1.0)}
"""Least per-axis noise (horizontal, vertical) assumed between photos for the expected errors of a GPS
fit: consumer GNSS wanders by decimetres within a flight even when the residuals look smaller, a
barometer by about 0.1 m, GNSS altitude by a metre."""


@dataclass(frozen=True)
class CorrectionResult:
    fit: MarkerFit | GpsFit
    """{O} → {R} over the marker corners, or {O} → {W} over the GPS positions (`method` "gps")."""
    M: np.ndarray
    """{R} → {W}: ``T(t_W) Rz Ry Rx`` from the machine's attitude."""
    sim_w: Sim3
    """{O} → {W} as applied to the model (before any vertical correction)."""
    focal_check: focal.FocalCheck
    rec: object
    """The corrected pycolmap.Reconstruction in {W} (also written to ``DIR/model``)."""
    north: North | None = None
    """Where {W}'s y axis points, and the machine's yaw against it (the report's attitude north fields)."""

    @property
    def method(self) -> str:
        """"markers" or "gps"."""
        return "gps" if isinstance(self.fit, GpsFit) else "markers"

    @property
    def warnings(self) -> list[str]:
        north = north_warnings(self.north) if self.north is not None else []
        return list(getattr(self.fit, "warnings", ())) + self.focal_check.warnings + north

    def correction_json(self) -> dict:
        return {"method": self.method, "M": self.M.tolist(), "formula": "x_W = M (s R x_O + t)",
                "sim3_W_from_O": self.sim_w.to_json_dict()}

    def marker_quads_w(self, corners_o: dict[int, np.ndarray] | None, layout) -> np.ndarray:
        """The markers' corners in {W} (those fully triangulated), for drawing the machine on the map."""
        if self.method == "gps" or layout is None or corners_o is None:
            return np.zeros((0, 4, 3))
        s = self.fit.sim3
        return np.array([correct.apply_to_points(corners_o[m.id], s.s, s.R, s.t, self.M)
                         for m in layout.markers if np.isfinite(corners_o[m.id]).all()])


def run(conf: dict, flight: FlightInput, rec, markers: MarkersResult, out_dir: Path,
        stages: StageRunner) -> CorrectionResult:
    """Scale, level and check the model `rec` (in {O}, edited in place into {W}); writes ``out_dir/model``."""
    with stages.timed("correct"):
        mk, gc = conf["markers"], conf["gravity_stretch"]
        layout = flight.layout
        thr = max(mk["inlier_threshold_m"], mk["inlier_threshold_rel"] * layout.span_m)
        tri = markers.triangulation
        fit = correct.estimate_marker_sim3(tri.corners_o, {m.id: m.corners for m in layout.markers},
                                           threshold_m=thr, min_markers=mk["min_markers"])
        att = flight.attitude
        north = _north(flight, rec, fit.sim3)
        M = correct.world_from_machine(att.roll_deg, att.pitch_deg, correct.yaw_from_north_to_enu(north.yaw_deg))
        priors, priors_warning = _priors_check(flight, rec, gc)
        sim_w = correct.apply_to_reconstruction(rec, fit.sim3.s, fit.sim3.R, fit.sim3.t, M)
        ground = None
        if gc["enabled"]:
            gz = layout.ground_z_m if layout.ground_z_m is not None else mk["ground_z_m"]
            ground = focal.ground_decision(_points(rec), layout, fit, M, gz, gc, conf["terrain"]["machine_margin_m"])
            focal.apply_stretch(rec, ground)
        map_w, layout_w = _marker_corners_w(tri.corners_o, layout, fit, M)
        on_markers = focal.marker_decision(map_w, layout_w, gc)
        focal.apply_stretch(rec, on_markers)
        _write_model(rec, Path(out_dir) / "model")
    return CorrectionResult(fit, M, sim_w, focal.FocalCheck(priors, priors_warning, ground, on_markers), rec, north)


def _north(flight: FlightInput, rec, sim_r: Sim3) -> North:
    """`correct.decide_north` for this flight: the declination at its position, the GPS heading fit.

    The heading is fitted with the map already turned by the compass yaw (less the declination) so that
    the fitted turn is the compass's own error; photos whose GPS disagrees leave the fit, and too few or
    no spread leaves the compass yaw in charge (the reason is in `North.note`)."""
    att = flight.attitude
    decl = _declination(flight) if att.yaw_reference == "north" else None
    heading, why = None, ""
    names, centres, priors = _centres_and_priors(flight, rec)
    if flight.has_gps and len(names) >= 3:
        start = correct.yaw_before_gps(att.yaw_deg, att.yaw_reference, decl)
        m0 = correct.world_from_machine(att.roll_deg, att.pitch_deg, correct.yaw_from_north_to_enu(start))
        cw = correct.apply_to_points(centres, sim_r.s, sim_r.R, sim_r.t, m0)
        try:
            heading = correct.fit_heading(cw[:, :2], priors[:, :2],
                                          sigma_floor_m=GPS_SIGMA_FLOOR_M[flight.heights_source][0])
        except ValueError as e:
            why = f"no GPS heading: {e}"
    north = correct.decide_north(att.yaw_deg, att.yaw_reference, decl, heading)
    if why:
        north = North(north.label, north.source, north.sigma_deg, north.yaw_deg, north.magnetic_yaw_deg,
                      north.declination_deg, None, f"{why}; {north.note}".strip("; "))
    return north


def _declination(flight: FlightInput) -> float | None:
    """WMM declination at the photos' mean GPS position on the flight's date; None where no photo has GPS."""
    origin = flight.geo_origin()
    if origin is None:
        return None
    lat, lon, alt = origin
    times = [im.time_ns for im in flight.images if im.time_ns is not None]
    when = _dt.datetime.fromtimestamp(float(np.median(times)) / 1e9, _dt.timezone.utc) if times else \
        _dt.datetime.now(_dt.timezone.utc)
    start = _dt.datetime(when.year, 1, 1, tzinfo=_dt.timezone.utc)
    year = when.year + (when - start).total_seconds() / (365.25 * 86400)
    return correct.declination_deg(lat, lon, alt if alt is not None and math.isfinite(alt) else 0.0, year)


def run_gps(conf: dict, flight: FlightInput, rec, out_dir: Path, stages: StageRunner) -> CorrectionResult:
    """Scale and level `rec` from the camera centres' GPS/baro positions (no markers); writes ``out_dir/model``.

    Raises `PipelineError` ("no_scale") when the photos have no usable GPS: nothing else can scale the map."""
    with stages.timed("correct"):
        names, centres, priors = _centres_and_priors(flight, rec)
        if not flight.has_gps or len(names) < 3:
            raise PipelineError(f"no marker and no GPS: {len(names)} registered photos have a GPS position, so "
                                "nothing gives the map its scale or level; put the machine's markers in view or "
                                "use photos with GPS", code="no_scale")
        try:
            fit = correct.estimate_gps_sim3(names, centres, priors,
                                            sigma_floor_m=GPS_SIGMA_FLOOR_M[flight.heights_source])
        except ValueError as e:
            raise PipelineError(f"cannot scale the map from GPS: {e}", code="no_scale") from e
        priors_check, priors_warning = focal.priors_check(centres, priors, conf["gravity_stretch"]) \
            if conf["gravity_stretch"]["enabled"] else (None, None)
        correct.apply_sim3_to_reconstruction(rec, fit.sim3)
        _write_model(rec, Path(out_dir) / "model")
    skipped = focal.StretchDecision({"note": "no markers: no vertical check on the machine"})
    north = _gps_north(fit, names, centres, priors, GPS_SIGMA_FLOOR_M[flight.heights_source][0])
    return CorrectionResult(fit, np.eye(4), fit.sim3, focal.FocalCheck(priors_check, priors_warning, None, skipped),
                            rec, north)


def _gps_north(fit: GpsFit, names: list[str], centres: np.ndarray, priors: np.ndarray, floor_m: float) -> North:
    """A GPS-only map is east-north-up from the fit itself; the heading's 1σ from its inlier residuals.

    The machine is not in such a map, so no machine yaw is reported against it (`yaw_deg` NaN)."""
    keep = [i for i, n in enumerate(names) if n in set(fit.inliers)]
    try:
        h = correct.fit_heading(fit.sim3.apply(centres[keep])[:, :2], priors[keep][:, :2], sigma_floor_m=floor_m)
        sigma = h.sigma_deg
    except ValueError:
        h, sigma = None, None
    return North("true north (GPS)", "gps", sigma, float("nan"), None, None, h,
                 "the map is fitted to the photos' GPS positions (no markers)", map_from_gps=True)


def north_warnings(north: North) -> list[str]:
    """The warning the map's north needs, in words of what was used: only when it came from the compass.

    Decided here, after the north is known, not where the IMU is read: a compass yaw the GPS then
    replaced biases nothing."""
    sigma = f"±{north.sigma_deg:.0f}°" if north.sigma_deg is not None else "degrees"
    if north.source == "magnetometer":
        return [f"the map's north is magnetic north from the machine's compass (no GPS position, so no "
                f"declination), uncertain by {sigma}: steel and motors nearby bias a compass by degrees (slope "
                "and scale do not depend on it)"]
    if north.source == "magnetometer+declination":
        return [f"the map's north is the machine's compass corrected by the declination, uncertain by {sigma}: "
                "the machine's own magnetic disturbance is unmeasured (too few photos with GPS to fit the "
                "heading; slope and scale do not depend on it)"]
    return []


def _centres_and_priors(flight: FlightInput, rec) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, camera centres in {O}, local GPS/baro positions) of the registered photos with GPS.

    The positions keep their heights' own zero (`FlightInput.height_datum`: the take-off point, or the
    GPS altitude datum), so the map's heights are above that, not above the photos' mean height."""
    ok, pos = flight.local_positions(vertical="datum")
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    names, c, p = [], [], []
    for im, q in zip([im for im, g in zip(flight.images, ok) if g], pos):
        if im.name in by_name:
            names.append(im.name)
            c.append(by_name[im.name].projection_center())
            p.append(q)
    return names, np.array(c, dtype=float).reshape(-1, 3), np.array(p, dtype=float).reshape(-1, 3)


def _priors_check(flight: FlightInput, rec, gc: dict) -> tuple[dict | None, str | None]:
    """The model's camera centres in {O} against their GPS/baro positions (`focal.priors_check`)."""
    if not gc["enabled"] or not flight.has_gps:
        return None, None
    ok, pos = flight.local_positions()
    by_name = {rec.image(i).name: rec.image(i) for i in rec.reg_image_ids()}
    c, p = [], []
    it = iter(pos)
    for im, g in zip(flight.images, ok):
        if not g:
            continue
        q = next(it)
        if im.name in by_name:
            c.append(by_name[im.name].projection_center())
            p.append(q)
    return focal.priors_check(np.array(c).reshape(-1, 3), np.array(p).reshape(-1, 3), gc)


def _points(rec) -> np.ndarray:
    return np.array([p.xyz for p in rec.points3D.values()], dtype=float).reshape(-1, 3)


def _marker_corners_w(corners_o: dict[int, np.ndarray], layout, fit: MarkerFit, M: np.ndarray):
    """(mapped, layout) corners of the inlier markers in {W}, those triangulated."""
    lay, obs = [], []
    for i in fit.inlier_ids:
        o = corners_o[i]
        ok = np.isfinite(o).all(axis=1)
        lay.append(layout.by_id()[i].corners[ok])
        obs.append(o[ok])
    lay_w = correct.apply_to_points(np.concatenate(lay), 1.0, np.eye(3), np.zeros(3), M)
    map_w = correct.apply_to_points(np.concatenate(obs), fit.sim3.s, fit.sim3.R, fit.sim3.t, M)
    return map_w, lay_w


def _write_model(rec, model_out: Path) -> None:
    """pycolmap writes its own files: into a temporary folder that replaces ``model/`` once fsynced."""
    with atomic.atomic_dir(model_out) as tmp:
        rec.write(tmp)
