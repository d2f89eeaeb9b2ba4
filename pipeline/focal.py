"""The focal-length trap: three checks of the map's vertical scale, each a pure decision on arrays.

Nadir photos cannot tell a focal length that is k times too long from a scene k times too tall; slopes
then read ``atan(k tan θ)``. Three independent measurements expose it:

* the camera heights of the GPS/baro priors against the model's (report only: consumer altitude is
  too coarse to correct with);
* the ground around the machine against the markers' known height over it (``ground_z_m``);
* the marker corners' heights against their horizontal distances (side-face markers).

Each returns a decision — what goes into ``report.json`` → ``focal_check``, the warning, and the
stretch to apply, if any. Applying a decision to the pycolmap model is `apply_stretch`, the one
function here that edits a model; the correction stage calls it explicitly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import correct
from .correct import MarkerFit, Sim3

__all__ = ["FocalCheck", "StretchDecision", "apply_stretch", "ground_decision", "marker_decision",
           "priors_check"]


@dataclass(frozen=True)
class StretchDecision:
    """One check's outcome: its report entry, its warning, and the vertical correction it calls for.

    When `factor` is set, heights in {W} are scaled by `factor` about ``z = z0``, then `refit` (if any)
    moves the whole model."""

    report: dict
    warning: str | None = None
    factor: float | None = None
    z0: float = 0.0
    refit: Sim3 | None = None

    @property
    def applied(self) -> bool:
        return self.factor is not None


@dataclass(frozen=True)
class FocalCheck:
    """The three checks together, as ``report.json`` → ``focal_check`` has them."""

    priors: dict | None
    """From the camera-height priors (None: no GPS, or the check is disabled)."""
    priors_warning: str | None
    ground: StretchDecision | None
    """None when the checks are disabled (``gravity_stretch.enabled = false``)."""
    markers: StretchDecision

    @property
    def warnings(self) -> list[str]:
        return [w for w in (self.priors_warning, self.ground and self.ground.warning, self.markers.warning) if w]

    def to_json_dict(self) -> dict:
        d = dict(self.priors or {})
        if self.ground is not None:
            d["ground"] = self.ground.report
        d["markers"] = self.markers.report
        return d


def priors_check(centres_o: np.ndarray, priors: np.ndarray, gc: dict) -> tuple[dict | None, str | None]:
    """Vertical stretch of the model against the camera heights of the priors: (report entry, warning).

    `centres_o`: registered camera centres in {O}; `priors`: their local metric GPS/baro positions."""
    if len(centres_o) < gc["min_images"]:
        return None, None
    # Consumer GNSS altitude errors wander slowly (tens of seconds): photos of one height level share
    # one error, so the stretch is known only to about sigma·√2 / (height span), whatever the count.
    sigma_v = gc["prior_vertical_sigma_m"]
    c, p = np.asarray(centres_o, float), np.asarray(priors, float)
    if np.ptp(p[:, 2]) < gc["min_height_span_m"]:
        return {"note": f"photos within {np.ptp(p[:, 2]):.1f} m of height: the vertical stretch is not observable"}, \
            None
    try:
        vs = correct.estimate_vertical_stretch(c, p)
    except ValueError as e:
        return {"note": str(e)}, None
    d = vs.to_json_dict()
    k_std = max(vs.k_std, math.sqrt(2.0) * sigma_v / max(vs.height_span_m, 1e-6))
    d["k_std_correlated"] = k_std
    warning = None
    if abs(vs.k - 1) > gc["apply_min_sigma"] * k_std and abs(vs.k - 1) > 0.01:
        warning = (f"the model's heights differ from the GPS camera heights by {100 * (vs.k - 1):+.1f} % "
                   f"(± {100 * k_std:.1f} %): if real, a focal-length "
                   "error tilts slopes; give calibrated intrinsics or fly oblique photos")
    return d, warning


def ground_decision(points_w: np.ndarray, layout, fit: MarkerFit, M: np.ndarray, ground_z_m: float | None,
                    gc: dict, machine_margin_m: float) -> StretchDecision:
    """The trap measured on the markers' known height over the ground around the machine (in {W})."""
    if ground_z_m is None:
        return StretchDecision({"note": "the layout gives no ground_z_m: the markers' height over the ground is "
                                        "not used to check the map's vertical scale"})
    corners = np.concatenate([layout.by_id()[i].corners for i in fit.inlier_ids])
    half = np.abs(np.concatenate([m.corners for m in layout.markers])[:, :2]).max(axis=0) + machine_margin_m
    try:
        gs = correct.estimate_ground_stretch(points_w, corners.mean(axis=0), M, float(ground_z_m),
                                             (float(half[0]), float(half[1])), tuple(gc["ground_ring_m"]))
    except ValueError as e:
        return StretchDecision({"note": str(e)})
    d = gs.to_json_dict()
    if abs(gs.k - 1.0) > gc["max_abs_stretch"]:
        return StretchDecision({**d, "applied": False},
                               f"the ground around the machine is {100 * (gs.k - 1):+.1f} % off the height the layout "
                               "implies: implausible as a focal-length error; check ground_z_m in the layout "
                               "(not corrected)")
    if not gs.significant(gc["apply_min_sigma"]):
        return StretchDecision({**d, "applied": False})
    z0 = float((M[:3, :3] @ corners.mean(axis=0) + M[:3, 3])[2])
    return StretchDecision({**d, "applied": True},
                           f"the map was {100 * (gs.k - 1):+.2f} % too tall against the markers' height over the "
                           f"ground (a focal-length error); heights corrected (± {100 * gs.k_std:.2f} %)",
                           factor=1.0 / gs.k, z0=z0)


def marker_decision(map_w: np.ndarray, layout_w: np.ndarray, gc: dict) -> StretchDecision:
    """Vertical against horizontal marker distances (corners in {W}: as mapped, and as the layout has them).

    With markers at different heights (side faces), a map stretched along gravity shows as heights that
    do not fit the layout; when the stretch is clear it is removed from the whole model."""
    span = float(np.ptp(layout_w[:, 2]))
    if span < gc["min_marker_height_span_m"]:
        return StretchDecision({"note": f"marker corners span {span:.2f} m in height: the vertical scale cannot be "
                                        "checked on the markers (side-face markers make it checkable)"})
    k, k_std = correct.estimate_marker_vertical_stretch(map_w, layout_w)
    d = {"k": k, "k_std": k_std, "height_span_m": span, "corners": int(len(layout_w)), "applied": False}
    if abs(k - 1.0) <= max(gc["min_marker_stretch"], gc["apply_min_sigma"] * k_std):
        return StretchDecision(d)
    if not gc["enabled"] or abs(k - 1.0) > gc["max_abs_stretch"]:
        return StretchDecision(d, f"marker heights in the map are stretched {100 * (k - 1):+.2f} % "
                                  f"(± {100 * k_std:.2f} %) against their horizontal distances (not corrected): "
                                  "check the camera calibration")
    z0 = float(map_w[:, 2].mean())
    fixed = map_w.copy()
    fixed[:, 2] = z0 + (fixed[:, 2] - z0) / k
    tweak = correct.umeyama_sim3(fixed, layout_w)
    d.update(applied=True, refit=tweak.to_json_dict(),
             rms_after_m=float(np.sqrt(np.mean(np.sum((tweak.apply(fixed) - layout_w) ** 2, axis=1)))))
    return StretchDecision(d, f"the map was {100 * (k - 1):+.2f} % (± {100 * k_std:.2f} %) too tall against the "
                              "markers' heights (a focal-length error, the nadir-photo trap): heights corrected; a "
                              "camera calibration avoids it", factor=1.0 / k, z0=z0, refit=tweak)


def apply_stretch(rec, decision: StretchDecision) -> None:
    """Apply a decision to a pycolmap.Reconstruction in {W}, in place (nothing when it applies nothing)."""
    if decision.factor is None:
        return
    correct.stretch_reconstruction_vertical(rec, decision.factor, decision.z0)
    if decision.refit is not None:
        correct.apply_sim3_to_reconstruction(rec, decision.refit)
