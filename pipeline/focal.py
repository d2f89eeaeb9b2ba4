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

__all__ = ["FocalCheck", "FocalPolicy", "NOMINAL_FOCAL_SIGMA", "NOMINAL_SOURCES", "StretchDecision", "apply_stretch", "focal_policy", "focal_slope_error",
           "ground_decision", "layout_stretch_leverage_m", "marker_decision", "priors_check"]

NOMINAL_FOCAL_SIGMA = {"exif_sensor_table": 0.025, "exif_focal_plane": 0.025, "exif_35mm": 0.03,
                       "camera_information": 0.025}
"""1σ relative error of a nominal focal length. A lens's marked focal length is a design value: ISO 517
lets the real one differ by up to ±5 %, and consumer drone lenses measured against their EXIF value
(e.g. OpenDroneMap's calibrations) sit within 2–3 %; FocalLengthIn35mmFilm adds its integer rounding
(up to ±2.5 % at 20 mm), hence 3 %. MAVLink CAMERA_INFORMATION carries the same marked focal length
and sensor size, so it is nominal too. A calibration counts as exact here (its own error is far smaller)."""

NOMINAL_SOURCES = frozenset(NOMINAL_FOCAL_SIGMA)
"""Camera priors that are a lens's marked value, not a calibration, whatever `CameraPrior.known` says."""


@dataclass(frozen=True)
class FocalPolicy:
    """Whether bundle adjustment may move the focal length, and why (``report.json`` → ``sfm.camera``)."""

    fixed: bool
    reason: str

    def to_json_dict(self) -> dict:
        return {"focal_fixed": self.fixed, "focal_fixed_reason": self.reason}


def focal_policy(source: str, known: bool, layout_leverage_m: float | None, prior_heights_m, conf: dict) -> FocalPolicy:
    """Decided before SfM, from the camera prior and the photos' GPS/baro heights alone.

    * ``mapper.ba_refine_focal_length`` false: fixed.
    * A calibration (`known`: camera file, the record's calibration, DJI XMP calibrated focal): fixed,
      unless ``camera.refine_known``.
    * The 1.2 × long-side guess (source "default"): refined (it is only a start).
    * A nominal focal (EXIF, or MAVLink CAMERA_INFORMATION's marked lens value): nadir photos cannot tell a focal error from a vertical stretch of the map;
      bundle adjustment then moves the focal freely (+28 % on brighton's 18 photos; +2.1 % from an exact
      nominal on the demo site, which read its mounds 3.6 % too big) and nothing shows it. It is refined
      only when something measures that stretch better than the nominal value is known
      (`NOMINAL_FOCAL_SIGMA`), and fixed otherwise:

      - markers at different heights on the machine (`layout_leverage_m`, `layout_stretch_leverage_m`,
        at least ``gravity_stretch.min_marker_stretch_leverage_m``): side faces do, top markers in one
        plane do not, however the machine tilts them;
      - camera heights of two flying levels, whose stretch is known to ``prior_vertical_sigma_m`` · √2 /
        span (`priors_check`): refined when that is finer than the nominal's own 1σ. With consumer GNSS
        (2 m) that needs over 100 m of height span, so in practice it takes a better height source.

    `layout_leverage_m`: None without a marker layout.
    """
    if not conf["mapper"]["ba_refine_focal_length"]:
        return FocalPolicy(True, "mapper.ba_refine_focal_length is false")
    if known and source not in NOMINAL_SOURCES:
        if conf["camera"]["refine_known"]:
            return FocalPolicy(False, f"a calibration ({source}), refined because camera.refine_known is set")
        return FocalPolicy(True, f"a calibration ({source}): kept as given (camera.refine_known is false)")
    if source == "default":
        return FocalPolicy(False, "no focal length in the photos or a camera file: the guess is refined")
    gc = conf["gravity_stretch"]
    lever_need = float(gc["min_marker_stretch_leverage_m"])
    if layout_leverage_m is not None and layout_leverage_m >= lever_need:
        return FocalPolicy(False, f"nominal focal ({source}) refined: markers at different heights on the machine "
                                  "check the vertical scale")
    markers = ("no markers" if layout_leverage_m is None else
               f"the markers lie in one plane (stretch leverage {layout_leverage_m:.2f} m < "
               f"gravity_stretch.min_marker_stretch_leverage_m {lever_need:g} m)")
    h = np.asarray(prior_heights_m if prior_heights_m is not None else [], dtype=float)
    h = h[np.isfinite(h)]
    span = float(np.ptp(h)) if len(h) else 0.0
    need = float(gc["min_height_span_m"])
    nominal = NOMINAL_FOCAL_SIGMA.get(source, max(NOMINAL_FOCAL_SIGMA.values()))
    if span >= need:
        k_std = math.sqrt(2.0) * float(gc["prior_vertical_sigma_m"]) / span
        if k_std < nominal:
            return FocalPolicy(False, f"nominal focal ({source}) refined: the photos' heights span {span:.1f} m, so "
                                      f"the GPS heights check the vertical scale to ±{100 * k_std:.1f} %")
        return FocalPolicy(True, f"nominal focal ({source}) kept: {markers}, and the photos' heights ({span:.1f} m "
                                 f"apart) check the vertical scale only to ±{100 * k_std:.0f} %, coarser than the "
                                 f"nominal value's ±{100 * nominal:.1f} %; bundle adjustment could not tell a focal "
                                 "error from a vertical stretch")
    return FocalPolicy(True, f"nominal focal ({source}) kept: {markers}, and the photos' heights span only "
                             f"{span:.1f} m (< gravity_stretch.min_height_span_m {need:g} m), so bundle adjustment "
                             "could not tell a focal error from a vertical stretch")


def layout_stretch_leverage_m(layout) -> float | None:
    """`correct.stretch_leverage_m` of a marker layout's corners in the machine frame (the machine's
    tilt adds next to nothing); None without a layout."""
    if layout is None:
        return None
    corners = np.concatenate([np.asarray(m.corners, dtype=float) for m in layout.markers]) \
        if layout.markers else np.zeros((0, 3))
    return correct.stretch_leverage_m(corners) if len(corners) >= 3 else 0.0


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


def focal_slope_error(sfm_camera: dict, climb_limit_deg: float, priors: dict | None = None) -> dict:
    """The focal length's share of a GPS-only map's slope error, at the climb limit (1σ).

    A focal error k stretches heights by k and turns a slope θ into ``atan((1 + k) tan θ)``. Fixed at a
    calibration: k = 0. Fixed at a nominal EXIF value: k = `NOMINAL_FOCAL_SIGMA` of its source. Refined:
    k is what the GPS heights measured (``priors.k_std_correlated``, two flying heights) or else
    unknown (``stretch_pct`` and ``slope_error_deg`` None): bundle adjustment may have traded the focal
    for a vertical stretch that nothing measured.
    """
    fixed, source = bool(sfm_camera.get("focal_fixed")), (sfm_camera.get("prior") or {}).get("source")
    known = bool((sfm_camera.get("prior") or {}).get("known")) and source not in NOMINAL_SOURCES
    k, why = None, None
    if fixed and known:
        k, why = 0.0, f"focal held at its calibration ({source})"
    elif fixed and source in NOMINAL_FOCAL_SIGMA:
        k = NOMINAL_FOCAL_SIGMA[source]
        why = f"focal held at its nominal EXIF value ({source}, assumed within ±{100 * k:.1f} %)"
    elif not fixed and priors and isinstance(priors.get("k_std_correlated"), (int, float)):
        k, why = float(priors["k_std_correlated"]), "focal refined; the vertical stretch measured on the GPS heights"
    if k is None:
        moved = float(sfm_camera.get("focal_change_pct") or 0.0)
        return {"stretch_pct": None, "slope_error_deg": None,
                "note": f"focal refined by bundle adjustment ({moved:+.1f} % from the prior) with nothing to check "
                        "the vertical scale: the height stretch is unknown"}
    t = math.tan(math.radians(climb_limit_deg))
    err = math.degrees(math.atan((1.0 + k) * t)) - climb_limit_deg
    return {"stretch_pct": 100.0 * k, "slope_error_deg": err,
            "note": f"{why}: heights ±{100 * k:.1f} %, ±{err:.2f}° at the {climb_limit_deg:g}° climb limit"}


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
    span = float(np.ptp(layout_w[:, 2])) if len(layout_w) else 0.0
    lever = correct.stretch_leverage_m(layout_w) if len(layout_w) >= 3 else 0.0
    if lever < gc["min_marker_stretch_leverage_m"]:
        return StretchDecision({"note": f"the marker corners span {span:.2f} m in height but a vertical stretch moves "
                                        f"them only {lever:.3f} m per unit once the map is turned and scaled (markers "
                                        "in one plane, tilted with the machine): the vertical scale cannot be checked "
                                        "on the markers (side-face markers make it checkable)",
                                "height_span_m": span, "leverage_m": lever})
    k, k_std = correct.estimate_marker_vertical_stretch(map_w, layout_w)
    d = {"k": k, "k_std": k_std, "height_span_m": span, "leverage_m": lever, "corners": int(len(layout_w)),
         "applied": False}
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
