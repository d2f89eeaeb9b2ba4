"""The correction stage: the SfM model made metric and level, in the world frame {W}.

Decisions first, each a pure function on arrays (`correct.estimate_marker_sim3` for scale and the
machine frame, `focal` for the vertical scale); then the edge: the model is moved into {W}, each
vertical correction that was decided is applied, and the model is written to ``DIR/model``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import atomic
from . import correct, focal
from .correct import MarkerFit, Sim3
from .markers import MarkersResult
from .source import FlightInput
from .stages import StageRunner

__all__ = ["CorrectionResult", "run"]


@dataclass(frozen=True)
class CorrectionResult:
    fit: MarkerFit
    """{O} → {R} over the marker corners."""
    M: np.ndarray
    """{R} → {W}: ``T(t_W) Rz Ry Rx`` from the machine's attitude."""
    sim_w: Sim3
    """{O} → {W} as applied to the model (before any vertical correction)."""
    focal_check: focal.FocalCheck
    rec: object
    """The corrected pycolmap.Reconstruction in {W} (also written to ``DIR/model``)."""

    @property
    def warnings(self) -> list[str]:
        return list(self.fit.warnings) + self.focal_check.warnings

    def correction_json(self) -> dict:
        return {"M": self.M.tolist(), "formula": "x_W = M (s R x_O + t)", "sim3_W_from_O": self.sim_w.to_json_dict()}

    def marker_quads_w(self, corners_o: dict[int, np.ndarray], layout) -> np.ndarray:
        """The markers' corners in {W} (those fully triangulated), for drawing the machine on the map."""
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
        M = correct.world_from_machine(att.roll_deg, att.pitch_deg, att.yaw_deg)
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
    return CorrectionResult(fit, M, sim_w, focal.FocalCheck(priors, priors_warning, ground, on_markers), rec)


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
