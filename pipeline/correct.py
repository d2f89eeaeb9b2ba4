"""Scale, machine frame and gravity: the corrections that make an SfM model metric and level.

Pure maths on numpy arrays (OpenSfM style), tested with exact answers; only
`apply_to_reconstruction`, `apply_sim3_to_reconstruction` and `stretch_reconstruction_vertical` touch a
pycolmap object (and import pycolmap, so the maths loads without it).

Frames: {O} the SfM model (arbitrary similarity), {R} the machine (marker layout), {W} world
east-north-up (x east, y north, z up against gravity). A map point is ``x_W = M · (s R x_O + t)`` with
``M = T(t_W) Rz(γ) Ry(β) Rx(α)``; γ is the machine's yaw counter-clockwise from east, i.e. 90° plus
the yaw from north that the IMU and the report give (`yaw_from_north_to_enu`). Which north: the
photos' GPS where there is any (`fit_heading`), else the magnetometer with the declination
(`declination_deg`), decided in `decide_north`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from ..core.rotations import euler_to_matrix
from .errors import MarkerError
from .terrain import fit_plane

__all__ = [
    "MarkerFit",
    "PairResidual",
    "Sim3",
    "VerticalStretch",
    "apply_to_points",
    "apply_sim3_to_reconstruction",
    "apply_to_reconstruction",
    "attitude_matrix",
    "HeadingFit",
    "North",
    "declination_deg",
    "decide_north",
    "fit_heading",
    "yaw_before_gps",
    "yaw_from_north_to_enu",
    "GpsFit",
    "compose_world_from_model",
    "estimate_gps_sim3",
    "estimate_marker_sim3",
    "estimate_vertical_stretch",
    "one_pair_scale",
    "stretch_along_axis",
    "umeyama_sim3",
    "world_from_machine",
]


@dataclass(frozen=True)
class Sim3:
    """``y = s R x + t``."""

    s: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return self.s * x @ self.R.T + self.t

    def inverse(self) -> "Sim3":
        ri = self.R.T
        return Sim3(1.0 / self.s, ri, -(ri @ self.t) / self.s)

    @property
    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.s * self.R
        m[:3, 3] = self.t
        return m

    def to_json_dict(self) -> dict:
        return {"scale": self.s, "rotation": self.R.tolist(), "translation": self.t.tolist()}


def umeyama_sim3(src, dst, weights=None) -> Sim3:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991), optionally weighted.

    Needs at least three non-collinear points; raises ValueError otherwise.
    """
    src = np.asarray(src, dtype=float).reshape(-1, 3)
    dst = np.asarray(dst, dtype=float).reshape(-1, 3)
    if src.shape != dst.shape or len(src) < 3:
        raise ValueError("umeyama_sim3: need two (N>=3, 3) arrays of the same shape")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape[0] != len(src) or (w < 0).any() or w.sum() <= 0:
        raise ValueError("umeyama_sim3: weights must be non-negative, one per point, not all zero")
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    xs = src - mu_s
    xd = dst - mu_d
    var_s = float(w @ (xs * xs).sum(axis=1))
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    if var_s <= 0 or d[1] <= 1e-12 * max(d[0], 1e-300):
        raise ValueError("umeyama_sim3: points are degenerate (coincident or collinear)")
    e = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2] = -1.0
    r = u @ np.diag(e) @ vt
    s = float((d * e).sum() / var_s)
    t = mu_d - s * r @ mu_s
    return Sim3(s, r, t)


# -- GPS (no markers) -------------------------------------------------------------------------------

@dataclass(frozen=True)
class GpsFit:
    """{O} → {W} from the camera centres to their GPS/baro positions (a map without markers)."""

    sim3: Sim3
    inliers: tuple[str, ...]
    outliers: tuple[str, ...]
    rms_horizontal_m: float
    rms_vertical_m: float
    spread_m: float
    """RMS horizontal distance of the inlier positions from their centroid: the lever arm of the fit."""
    expected_scale_error_pct: float
    expected_slope_error_deg: float

    @property
    def rms_m(self) -> float:
        return math.hypot(self.rms_horizontal_m, self.rms_vertical_m)

    def to_json_dict(self) -> dict:
        return {"method": "gps", "scale": self.sim3.s, "sim3_W_from_O": self.sim3.to_json_dict(),
                "inlier_images": list(self.inliers), "outlier_images": list(self.outliers),
                "rms_m": self.rms_m, "rms_horizontal_m": self.rms_horizontal_m, "rms_vertical_m": self.rms_vertical_m,
                "spread_m": self.spread_m, "expected_scale_error_pct": self.expected_scale_error_pct,
                "expected_slope_error_deg": self.expected_slope_error_deg}


def _horizontal_scatter(g: np.ndarray) -> np.ndarray:
    """Eigenvalues (ascending) of ``Σ (p_i − p̄)(p_i − p̄)ᵀ`` over the horizontal positions; ValueError on a line."""
    h = g[:, :2] - g[:, :2].mean(axis=0)
    scatter = np.linalg.eigvalsh(h.T @ h)
    if scatter[0] < 1e-4 * max(scatter[1], 1e-12) or scatter[0] <= 1e-6:
        raise ValueError("the GPS positions lie on one line: a single flight line cannot level the map")
    return scatter


def estimate_gps_sim3(names: list[str], centres_o, priors_w, *, min_images: int = 3, threshold_m: float = 2.0,
                      iterations: int = 3, sigma_floor_m: tuple[float, float] = (0.0, 0.0)) -> GpsFit:
    """Robust similarity from camera centres {O} to GPS positions {W} (east-north-up), with its error.

    Umeyama on all pairs, then again on those within ``max(threshold_m, 3 × 1.4826 × MAD)`` of the fit,
    `iterations` times (a photo whose GPS jumped leaves the fit). Expected errors, 1σ, from the inlier
    residuals (σ per axis, with the 7 degrees of freedom of a similarity taken off):

    * scale: the fitted scale is ``Σ y·(sRx) / Σ |x|²``; noise σ_h on each horizontal coordinate gives
      ``σ_s / s = σ_h / sqrt(Σ |y_i − ȳ|²)`` (horizontal lever arms of the N positions);
    * level (slope): a tilt about a horizontal axis is fixed by the heights along the other one:
      ``σ_θ = σ_v / sqrt(λ_min)``, λ_min the smaller eigenvalue of the horizontal scatter matrix
      ``Σ (p_i − p̄)(p_i − p̄)ᵀ``. A slope measured on the map carries that tilt.

    Residuals measure the noise between photos only: a GPS bias common to the flight is invisible to
    them (it shifts the map, not its scale or slope), a slow barometric drift is not (it tilts the map
    and shows as a vertical residual); `sigma_floor_m` (horizontal, vertical) bounds σ from below for
    the correlated part the residuals cannot see. Raises ValueError when fewer than `min_images` pairs remain or
    the positions lie on a line (a single straight flight line cannot level the map).
    """
    c = np.asarray(centres_o, dtype=float).reshape(-1, 3)
    g = np.asarray(priors_w, dtype=float).reshape(-1, 3)
    if len(c) < min_images:
        raise ValueError(f"only {len(c)} registered photos with GPS (at least {min_images} needed)")
    _horizontal_scatter(g)
    keep = np.ones(len(c), dtype=bool)
    for _ in range(max(1, iterations)):
        if keep.sum() < min_images:
            break
        sim = umeyama_sim3(c[keep], g[keep])
        r = np.linalg.norm(g - sim.apply(c), axis=1)
        med = float(np.median(r[keep]))
        mad = float(np.median(np.abs(r[keep] - med)))
        keep = r <= max(threshold_m, med + 3.0 * 1.4826 * mad)
    if keep.sum() < min_images:
        raise ValueError(f"only {int(keep.sum())} photos agree with their GPS positions (at least {min_images})")
    gi = g[keep]
    scatter = _horizontal_scatter(gi)
    sim = umeyama_sim3(c[keep], gi)
    res = gi - sim.apply(c[keep])
    dof = max(1.0, len(gi) - 7.0 / 3.0)
    sig_h = max(sigma_floor_m[0], float(np.sqrt((res[:, :2] ** 2).sum() / (2 * dof))))
    sig_v = max(sigma_floor_m[1], float(np.sqrt((res[:, 2] ** 2).sum() / dof)))
    lever2 = float(scatter.sum())
    name = np.asarray(names, dtype=object)
    return GpsFit(sim, tuple(name[keep]), tuple(name[~keep]),
                  float(np.sqrt((res[:, :2] ** 2).sum(axis=1).mean())), float(np.sqrt((res[:, 2] ** 2).mean())),
                  float(np.sqrt(lever2 / len(gi))), 100.0 * sig_h / math.sqrt(lever2),
                  math.degrees(sig_v / math.sqrt(float(scatter[0]))))


# -- markers ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PairResidual:
    """Distance between two marker centres: layout vs corrected map, split horizontal/vertical."""

    a: int
    b: int
    true_m: float
    map_m: float
    error_m: float
    error_pct: float
    horizontal_true_m: float
    horizontal_error_m: float
    vertical_true_m: float
    vertical_error_m: float
    one_pair_scale: float
    """The study's s: layout distance / model distance for this pair alone."""

    def to_json_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class MarkerFit:
    sim3: Sim3
    """{O} → {R}."""
    inlier_ids: tuple[int, ...]
    outlier_ids: tuple[int, ...]
    corner_residuals: dict[tuple[int, int], np.ndarray]
    """(marker id, corner index) → residual vector in {R} [m] (layout − mapped), outliers included."""
    marker_residual_m: dict[int, float]
    """Largest corner residual of each marker [m]."""
    pairs: tuple[PairResidual, ...]
    threshold_m: float
    rms_m: float
    rms_horizontal_m: float
    rms_vertical_m: float
    warnings: tuple[str, ...] = field(default=())
    tag_size_bias: float = 0.0
    """Detected tags' size relative to the layout, minus one (absorbed, not left in the scale)."""

    @property
    def study_scale(self) -> PairResidual | None:
        """The longest marker pair: the study's one-pair scale and how far it is from the Sim3's."""
        return max(self.pairs, key=lambda p: p.true_m) if self.pairs else None

    def to_json_dict(self) -> dict:
        sp = self.study_scale
        return {
            "scale": self.sim3.s,
            "sim3_R_from_O": self.sim3.to_json_dict(),
            "inlier_markers": list(self.inlier_ids),
            "outlier_markers": list(self.outlier_ids),
            "threshold_m": self.threshold_m,
            "rms_m": self.rms_m,
            "rms_horizontal_m": self.rms_horizontal_m,
            "rms_vertical_m": self.rms_vertical_m,
            "marker_residual_m": {str(k): v for k, v in self.marker_residual_m.items()},
            "corners": [{"marker": m, "corner": c, "residual_m": r.tolist(),
                         "horizontal_m": float(np.hypot(r[0], r[1])), "vertical_m": float(r[2])}
                        for (m, c), r in sorted(self.corner_residuals.items())],
            "pairs": [p.to_json_dict() for p in self.pairs],
            "one_pair_scale": None if sp is None else {
                "markers": [sp.a, sp.b], "scale": sp.one_pair_scale,
                "vs_sim3_pct": 100.0 * (sp.one_pair_scale / self.sim3.s - 1.0)},
            "tag_size_bias_pct": 100.0 * self.tag_size_bias,
            "warnings": list(self.warnings),
        }


def _points(obs: dict[int, np.ndarray], layout: dict[int, np.ndarray], ids) -> tuple[np.ndarray, np.ndarray]:
    src, dst = [], []
    for i in ids:
        o = obs[i]
        ok = np.isfinite(o).all(axis=1)
        src.append(o[ok])
        dst.append(layout[i][ok])
    return np.concatenate(src), np.concatenate(dst)


def _marker_residuals(sim: Sim3, obs, layout, ids) -> dict[int, float]:
    out = {}
    for i in ids:
        o = obs[i]
        ok = np.isfinite(o).all(axis=1)
        out[i] = float(np.linalg.norm(layout[i][ok] - sim.apply(o[ok]), axis=1).max())
    return out


def _scaled_tag(corners: np.ndarray, factor: float) -> np.ndarray:
    c = corners.mean(axis=0)
    return c + factor * (corners - c)


def estimate_marker_sim3(observed: dict[int, np.ndarray], layout: dict[int, np.ndarray], *,
                         threshold_m: float = 0.03, min_markers: int = 2, fit_tag_size: bool = True) -> MarkerFit:
    """Robust Sim(3) {O}→{R} over every triangulated marker corner.

    `observed`: marker id → (4, 3) corners in {O} (NaN rows for corners not triangulated);
    `layout`: marker id → (4, 3) corners in {R}. Hypotheses from every pair of markers (a single tag
    is too short a baseline to judge the others by); the one that agrees with most markers wins and
    is refitted on them. A marker whose corners stay more than `threshold_m` from the layout after the
    fit is an outlier (a wrong layout entry, a moved or damaged tag) and is reported, not used.
    """
    usable = sorted(i for i, o in observed.items()
                    if i in layout and np.isfinite(np.asarray(o)).all(axis=1).sum() >= 2)
    obs = {i: np.asarray(observed[i], dtype=float) for i in usable}
    lay = {i: np.asarray(layout[i], dtype=float) for i in usable}
    if len(usable) < min_markers:
        raise MarkerError(
            f"{len(usable)} marker(s) triangulated ({usable}); the scale needs at least {min_markers} "
            f"of the layout's markers {sorted(layout)} seen in two or more photos",
            code="too_few_markers", details={"triangulated": usable, "layout": sorted(layout)})
    sim, inliers, res, hypotheses = _best_hypothesis(obs, lay, usable, threshold_m)
    outliers = tuple(i for i in usable if i not in inliers)
    tag_bias = 0.0
    if fit_tag_size and len(inliers) >= 2:
        sim, tag_bias = _fit_tag_size(obs, lay, inliers)
        res = _marker_residuals(sim, obs, {i: _scaled_tag(lay[i], 1.0 + tag_bias) for i in lay}, usable)
    _require_consistent(inliers, usable, res, hypotheses, threshold_m, min_markers)
    warnings = tuple(f"marker {i}: corners {res[i]:.3f} m from where the layout puts them (threshold "
                     f"{threshold_m:.3f} m): wrong layout entry, or the tag moved; left out of the fit"
                     for i in outliers)
    corner_res = _corner_residuals(sim, obs, lay, usable, tag_bias)
    inl_res = np.array([r for (i, _), r in corner_res.items() if i in inliers])
    rms = float(np.sqrt((inl_res ** 2).sum(axis=1).mean()))
    rms_h = float(np.sqrt((inl_res[:, :2] ** 2).sum(axis=1).mean()))
    rms_v = float(np.sqrt((inl_res[:, 2] ** 2).mean()))
    return MarkerFit(sim, tuple(inliers), outliers, corner_res, {i: res[i] for i in usable},
                     _pair_residuals(sim, obs, lay, inliers), threshold_m, rms, rms_h, rms_v, warnings, tag_bias)


def _fit(obs, lay, ids) -> Sim3 | None:
    try:
        return umeyama_sim3(*_points(obs, lay, ids))
    except ValueError:
        return None


def _best_hypothesis(obs, lay, usable: list[int], threshold_m: float):
    """(Sim3, inlier ids, residual per marker, every hypothesis) from every pair of markers, each refitted
    on the markers that agree with it until that set stops changing."""
    best: tuple | None = None
    hypotheses = []
    for pair in itertools.combinations(usable, 2):
        sim = _fit(obs, lay, pair)
        if sim is None:
            continue
        res = _marker_residuals(sim, obs, lay, usable)
        inl = tuple(i for i in usable if res[i] <= threshold_m)
        for _ in range(5):
            if len(inl) < 2:
                break
            sim2 = _fit(obs, lay, inl)
            if sim2 is None:
                break
            res2 = _marker_residuals(sim2, obs, lay, usable)
            inl2 = tuple(i for i in usable if res2[i] <= threshold_m)
            sim, res = sim2, res2
            if inl2 == inl:
                break
            inl = inl2
        score = (len(inl), -sum(min(res[i], threshold_m) for i in usable))
        hypotheses.append((inl, score))
        if best is None or score > best[0]:
            best = (score, sim, inl, res)
    if best is None:
        raise MarkerError("marker corners are degenerate (collinear): no Sim(3) can be fitted",
                          code="markers_degenerate")
    _, sim, inliers, res = best
    return sim, inliers, res, hypotheses


def _fit_tag_size(obs, lay, inliers) -> tuple[Sim3, float]:
    """(Sim3, tag size bias) with one common size factor for every tag.

    Detected corners sit slightly inside (or outside) the printed square — blur, thresholding and
    sub-pixel refinement on an L-corner all pull them — so every tag looks a little small or big. Left
    alone, the fit splits that between scale and residuals; a common size factor per tag absorbs it, so
    the scale comes from the distances between the tags."""
    tag_bias = 0.0
    sim = None
    for _ in range(20):
        adj = {i: _scaled_tag(lay[i], 1.0 + tag_bias) for i in inliers}
        sim = umeyama_sim3(*_points(obs, adj, inliers))
        num = den = 0.0
        for i in inliers:
            ok = np.isfinite(obs[i]).all(axis=1)
            v = lay[i][ok] - lay[i].mean(axis=0)
            m = sim.apply(obs[i][ok]) - lay[i].mean(axis=0)
            num += float(np.sum(v * m))
            den += float(np.sum(v * v))
        new = num / den - 1.0 if den > 0 else 0.0
        if abs(new) > 0.1:  # not a detection bias: leave the layout as it is
            return umeyama_sim3(*_points(obs, lay, inliers)), 0.0
        if abs(new - tag_bias) < 1e-9:
            return sim, new
        tag_bias = new
    return sim, tag_bias


def _require_consistent(inliers, usable, res, hypotheses, threshold_m: float, min_markers: int) -> None:
    if len(inliers) < min_markers:
        worst = ", ".join(f"{i}: {res[i]:.3f} m" for i in usable)
        raise MarkerError(
            f"the triangulated markers do not agree with the layout: no {min_markers} markers fit within "
            f"{threshold_m:.3f} m (largest corner residual per marker: {worst}); check the layout file "
            "or whether a tag moved", code="markers_inconsistent",
            details={"marker_residual_m": {str(k): v for k, v in res.items()}})
    # Two different sets of markers explaining the data equally well: we cannot tell which is wrong.
    rivals = {h[0] for h in hypotheses if h[1][0] == len(inliers) and set(h[0]) != set(inliers)
              and not set(h[0]) <= set(inliers)}
    if rivals and len(inliers) <= len(usable) / 2:
        raise MarkerError(
            f"markers {sorted(inliers)} and {sorted(next(iter(rivals)))} each fit the layout but not together: "
            "cannot tell which marker's layout entry is wrong", code="markers_ambiguous",
            details={"marker_residual_m": {str(k): v for k, v in res.items()}})


def _corner_residuals(sim: Sim3, obs, lay, usable, tag_bias: float) -> dict[tuple[int, int], np.ndarray]:
    corner_res: dict[tuple[int, int], np.ndarray] = {}
    for i in usable:
        mapped = sim.apply(obs[i])
        target = _scaled_tag(lay[i], 1.0 + tag_bias)
        for c in range(4):
            if np.isfinite(obs[i][c]).all():
                corner_res[(i, c)] = target[c] - mapped[c]
    return corner_res


def _pair_residuals(sim: Sim3, obs, lay, inliers) -> tuple[PairResidual, ...]:
    pairs = []
    centres_o = {i: np.nanmean(obs[i], axis=0) for i in inliers}
    centres_r = {i: lay[i][np.isfinite(obs[i]).all(axis=1)].mean(axis=0) for i in inliers}
    for a, b in itertools.combinations(inliers, 2):
        d_true = centres_r[b] - centres_r[a]
        d_o = centres_o[b] - centres_o[a]
        d_map = sim.s * sim.R @ d_o
        t, m = float(np.linalg.norm(d_true)), float(np.linalg.norm(d_map))
        ht, hm = float(np.hypot(*d_true[:2])), float(np.hypot(*d_map[:2]))
        pairs.append(PairResidual(a, b, t, m, m - t, 100.0 * (m - t) / t if t > 0 else float("nan"),
                                  ht, hm - ht, float(d_true[2]), float(d_map[2] - d_true[2]),
                                  one_pair_scale(d_o, d_true)))
    return tuple(pairs)


def one_pair_scale(d_model, d_true) -> float:
    """The study's scale: a measured distance over the same distance in the model."""
    dm = float(np.linalg.norm(np.asarray(d_model, dtype=float)))
    if dm <= 0:
        raise ValueError("one_pair_scale: zero model distance")
    return float(np.linalg.norm(np.asarray(d_true, dtype=float))) / dm


# -- attitude ---------------------------------------------------------------------------------------

def attitude_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)``: machine vectors → world vectors (the study's eq. 7)."""
    return euler_to_matrix(roll_deg, pitch_deg, yaw_deg)


def world_from_machine(roll_deg: float, pitch_deg: float, yaw_deg: float, t_w=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``M = T(t_W) Rz(γ) Ry(β) Rx(α)`` as a 4×4 matrix."""
    m = np.eye(4)
    m[:3, :3] = attitude_matrix(roll_deg, pitch_deg, yaw_deg)
    m[:3, 3] = np.asarray(t_w, dtype=float)
    return m


def compose_world_from_model(sim_r_from_o: Sim3, m: np.ndarray) -> Sim3:
    """``x_W = M (s R x_O + t)`` as one similarity."""
    rm, tm = np.asarray(m)[:3, :3], np.asarray(m)[:3, 3]
    return Sim3(sim_r_from_o.s, rm @ sim_r_from_o.R, rm @ sim_r_from_o.t + tm)


def apply_to_points(x_o, s: float, R: np.ndarray, t: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``x_W = M · (s R x_O + t)`` for an (N, 3) array."""
    return compose_world_from_model(Sim3(float(s), np.asarray(R, float), np.asarray(t, float)), M).apply(x_o)


def apply_to_reconstruction(rec, s: float, R: np.ndarray, t: np.ndarray, M: np.ndarray) -> Sim3:
    """Move a pycolmap.Reconstruction (points and cameras) from {O} into {W}; returns the similarity used."""
    sim = compose_world_from_model(Sim3(float(s), np.asarray(R, float), np.asarray(t, float)), M)
    apply_sim3_to_reconstruction(rec, sim)
    return sim


def apply_sim3_to_reconstruction(rec, sim: Sim3) -> None:
    """Move a pycolmap.Reconstruction (points and cameras) by `sim`, in place."""
    import pycolmap

    rec.transform(pycolmap.Sim3d(sim.s, pycolmap.Rotation3d(sim.R), sim.t.reshape(3, 1)))


# -- the focal-length trap --------------------------------------------------------------------------

@dataclass(frozen=True)
class VerticalStretch:
    """How much the model is stretched along gravity relative to the camera height priors.

    ``k`` > 1: the model's heights are ``k`` times too large (a nominal focal length ``k`` times too
    long, for nadir photos); a slope θ then reads ``atan(k tan θ)``.
    """

    k: float
    k_std: float
    up_o: np.ndarray
    """Gravity's up direction in {O}, from the camera positions against their priors."""
    gps_from_model: Sim3
    n: int
    height_span_m: float
    rms_m: float

    def significant(self, min_sigma: float) -> bool:
        return abs(self.k - 1.0) > min_sigma * self.k_std

    def to_json_dict(self) -> dict:
        return {"k": self.k, "k_std": self.k_std, "images": self.n, "height_span_m": self.height_span_m,
                "prior_residual_rms_m": self.rms_m, "up_in_model": self.up_o.tolist(),
                "slope_error_at_7deg_deg": math.degrees(math.atan(self.k * math.tan(math.radians(7.0)))) - 7.0}


def estimate_vertical_stretch(centres_o: np.ndarray, priors_local: np.ndarray, iterations: int = 20
                              ) -> VerticalStretch:
    """Fit ``p ≈ diag(1, 1, 1/k) (s R c + t)``: camera centres `c` in {O} against prior positions `p` in a
    local z-up metric frame (x, y from GPS, z from the altitude), with robust (Huber) weights.

    Separating a vertical factor from the isotropic similarity is what exposes the nadir ambiguity
    between focal length and depth; it needs cameras at clearly different heights.
    """
    c = np.asarray(centres_o, dtype=float)
    p = np.asarray(priors_local, dtype=float)
    if len(c) < 4 or c.shape != p.shape:
        raise ValueError("estimate_vertical_stretch: need >= 4 matching camera centres and priors")
    k = 1.0
    w = np.ones(len(c))
    sim = umeyama_sim3(c, p, w)
    for _ in range(iterations):
        # In the similarity-aligned frame, heights are k times the prior heights.
        q = sim.apply(c)
        zq, zp = q[:, 2], p[:, 2]
        mz_q, mz_p = np.average(zq, weights=w), np.average(zp, weights=w)
        dz_p = zp - mz_p
        denom = float(np.sum(w * dz_p * dz_p))
        if denom <= 0:
            raise ValueError("estimate_vertical_stretch: priors at one height")
        k_new = float(np.sum(w * (zq - mz_q) * dz_p) / denom)
        p_stretched = p.copy()
        p_stretched[:, 2] = mz_p + k_new * dz_p
        sim = umeyama_sim3(c, p_stretched, w)
        r = np.linalg.norm(sim.apply(c) - p_stretched, axis=1)
        sigma = 1.4826 * float(np.median(r)) + 1e-9
        w = np.where(r <= 2.0 * sigma, 1.0, 2.0 * sigma / r)
        if abs(k_new - k) < 1e-9:
            k = k_new
            break
        k = k_new
    q = sim.apply(c)
    zq, zp = q[:, 2], p[:, 2]
    mz_q, mz_p = np.average(zq, weights=w), np.average(zp, weights=w)
    dz = zp - mz_p
    resid = (zq - mz_q) - k * dz
    n = len(c)
    dof = max(1, n - 2)
    s2 = float(np.sum(w * resid ** 2) / max(1e-12, np.sum(w)) * n / dof)
    k_std = math.sqrt(s2 / max(1e-12, float(np.sum(w * dz * dz) / max(1e-12, np.mean(w)))))
    up_o = sim.R.T @ np.array([0.0, 0.0, 1.0])
    rms = float(np.sqrt(np.mean(np.linalg.norm(q - np.column_stack([p[:, :2], mz_p + k * dz]), axis=1) ** 2)))
    return VerticalStretch(k, k_std, up_o, sim, n, float(np.ptp(zp)), rms)


def stretch_along_axis(x: np.ndarray, axis: np.ndarray, factor: float, origin: np.ndarray) -> np.ndarray:
    """Scale the component of each point along `axis` (unit) about `origin` by `factor`."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(axis, dtype=float)
    u = u / np.linalg.norm(u)
    d = (x - origin) @ u
    return x + ((factor - 1.0) * d)[..., None] * u


@dataclass(frozen=True)
class GroundStretch:
    """The map's vertical stretch measured against the markers' known height above the ground.

    ``k`` = measured / true vertical distance from the markers down to the ground plane around the
    machine; a nominal focal length ``k`` times too long gives ``k`` > 1 for nadir photos.
    """

    k: float
    k_std: float
    measured_m: float
    true_m: float
    points: int
    plane_rms_m: float

    def significant(self, min_sigma: float) -> bool:
        return abs(self.k - 1.0) > min_sigma * self.k_std

    def to_json_dict(self) -> dict:
        return {"k": self.k, "k_std": self.k_std, "measured_m": self.measured_m, "true_m": self.true_m,
                "points": self.points, "plane_rms_m": self.plane_rms_m,
                "slope_error_at_7deg_deg": math.degrees(math.atan(self.k * math.tan(math.radians(7.0)))) - 7.0}


def estimate_ground_stretch(points_w: np.ndarray, marker_centre_r: np.ndarray, M: np.ndarray, ground_z_r: float,
                            footprint_half_r: tuple[float, float], ring_m: tuple[float, float] = (0.4, 3.0)
                            ) -> GroundStretch:
    """Vertical stretch of a map in {W} from the ground around the machine.

    The ground plane is fitted (robustly) to map points in a ring around the machine's footprint
    (``footprint_half_r``: half length and width in {R}, grown by ``ring_m`` inner and outer margins);
    the vertical distance from the markers' centre down to that plane is compared with the one the layout
    implies: the perpendicular height of the markers over the ground plane ``z_R = ground_z_r`` divided by
    the cosine of the machine's tilt.
    """
    p = np.asarray(points_w, dtype=float).reshape(-1, 3)
    rm, tm = np.asarray(M)[:3, :3], np.asarray(M)[:3, 3]
    pr = (p - tm) @ rm
    hx, hy = footprint_half_r
    ax, ay = np.abs(pr[:, 0]), np.abs(pr[:, 1])
    inner = (ax <= hx + ring_m[0]) & (ay <= hy + ring_m[0])
    outer = (ax <= hx + ring_m[1]) & (ay <= hy + ring_m[1])
    ring = outer & ~inner
    if ring.sum() < 50:
        raise ValueError(f"estimate_ground_stretch: only {int(ring.sum())} map points on the ground around the machine")
    (a, b, c), rms, w = fit_plane(p[ring])
    mc_w = rm @ np.asarray(marker_centre_r, float) + tm
    measured = float(mc_w[2] - (a * mc_w[0] + b * mc_w[1] + c))
    tilt_cos = float(rm[2, 2])  # cos of the angle between {R} z and gravity
    true = float((marker_centre_r[2] - ground_z_r) / tilt_cos)
    if true <= 0.1:
        raise ValueError("estimate_ground_stretch: the markers are not above the ground plane")
    k = measured / true
    # Uncertainty of the plane height at the markers: residual spread over the number of points,
    # inflated because neighbouring points share texture (not independent) and the ground is not flat.
    n_eff = max(1.0, float(w.sum()) / 10.0)
    k_std = float(math.hypot(rms / math.sqrt(n_eff), 0.005) / true)
    return GroundStretch(float(k), k_std, measured, true, int(ring.sum()), rms)


def stretch_reconstruction_vertical(rec, factor: float, z0: float) -> None:
    """Scale every height of a pycolmap.Reconstruction in {W} about ``z = z0`` by `factor`, in place.

    The exact counterpart of a nadir focal-length error: points and camera centres move along z, the
    focal length scales by `factor` and the distortion coefficients follow, so that every pixel still
    projects where it did (exact for cameras looking straight down; near for small tilts).
    """
    import pycolmap

    for pid, pt in rec.points3D.items():
        x = np.asarray(pt.xyz, float).copy()
        x[2] = z0 + (x[2] - z0) * factor
        pt.xyz = x
    for cam_id, cam in rec.cameras.items():
        params = np.asarray(cam.params, float).copy()
        name = cam.model.name
        for i in cam.focal_length_idxs():
            params[i] *= factor
        if name in ("OPENCV", "FULL_OPENCV", "RADIAL", "SIMPLE_RADIAL"):
            # Normalised coordinates scale by 1/factor: k_n scales by factor^(2n), p by factor.
            extra = list(cam.extra_params_idxs())
            if name == "SIMPLE_RADIAL":
                params[extra[0]] *= factor ** 2
            elif name == "RADIAL":
                params[extra[0]] *= factor ** 2
                params[extra[1]] *= factor ** 4
            else:
                params[extra[0]] *= factor ** 2
                params[extra[1]] *= factor ** 4
                params[extra[2]] *= factor
                params[extra[3]] *= factor
        cam.params = params
    for fid, frame in rec.frames.items():
        if not (frame.has_pose() if callable(frame.has_pose) else frame.has_pose):
            continue
        rig_from_world = frame.rig_from_world
        r = np.asarray(rig_from_world.rotation.matrix())
        t = np.asarray(rig_from_world.translation).reshape(3)
        centre = -r.T @ t
        centre[2] = z0 + (centre[2] - z0) * factor
        frame.rig_from_world = pycolmap.Rigid3d(rig_from_world.rotation, -r @ centre)


def stretch_leverage_m(layout_w: np.ndarray) -> float:
    """How much a vertical stretch of the layout's corners (in {W}) shows once a similarity is refitted:
    the RMS displacement, per unit of stretch, that no small scale, turn and shift undoes (metres).

    It is the first-order sensitivity of `estimate_marker_vertical_stretch`. Corners at different heights
    are not enough: markers in one plane that is only tilted (a machine on a slope) span tens of
    centimetres in height, yet stretching them only tilts the plane a little more, which the similarity
    absorbs; what is left is a second-order change of in-plane distances, a few tenths of a percent for
    a 10 % stretch, the size of the map's own horizontal anisotropy. Such a layout gives ~0.01 m; side
    faces give 0.2–0.6 m."""
    c = np.asarray(layout_w, dtype=float)
    c = c - c.mean(axis=0)
    n = len(c)
    u = np.zeros_like(c)
    u[:, 2] = c[:, 2]
    cols = [c.ravel()] + [np.cross(e, c).ravel() for e in np.eye(3)] + [np.tile(e, (n, 1)).ravel() for e in np.eye(3)]
    a = np.stack(cols, axis=1)
    x, *_ = np.linalg.lstsq(a, u.ravel(), rcond=None)
    return float(np.sqrt(np.sum((u.ravel() - a @ x) ** 2) / max(n, 1)))


def estimate_marker_vertical_stretch(mapped_w: np.ndarray, layout_w: np.ndarray) -> tuple[float, float]:
    """Vertical stretch ``k`` of marker corners in {W} against the layout (also in {W}): the ``k`` for
    which heights divided by ``k`` (about their mean) fit the layout best by a similarity, and its standard
    error from the curvature of the misfit. Needs corners at different heights (side-face markers)."""
    q0 = np.asarray(mapped_w, dtype=float)
    lay = np.asarray(layout_w, dtype=float)
    zc = q0[:, 2].mean()

    def sse(k: float) -> float:
        q = q0.copy()
        q[:, 2] = zc + (q[:, 2] - zc) / k
        sim = umeyama_sim3(q, lay)
        return float(np.sum((sim.apply(q) - lay) ** 2))

    lo, hi = 0.85, 1.15
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = sse(a), sse(b)
    for _ in range(60):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = sse(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = sse(b)
    k = 0.5 * (lo + hi)
    h = 1e-3
    f0, fp, fm = sse(k), sse(k + h), sse(k - h)
    curv = (fp + fm - 2.0 * f0) / (h * h)  # d²SSE/dk² = 2a
    dof = max(1, 3 * len(q0) - 8)
    sigma2 = f0 / dof
    k_std = math.sqrt(2.0 * sigma2 / curv) if curv > 0 else float("inf")
    return float(k), float(k_std)


# -- north ------------------------------------------------------------------------------------------

DEFAULT_LEVER_ARM_M = 0.1
"""GNSS antenna to camera centre on a small UAV: a decimetre, unknown in direction."""
WMM_SIGMA_DEG = 0.5
"""The World Magnetic Model's own declination error at mid latitudes (its stated 1σ is ~0.4°)."""
MACHINE_DISTURBANCE_SIGMA_DEG = 5.0
"""What a steel machine's field can do to a compass on it, unmeasured: several degrees."""


def yaw_from_north_to_enu(yaw_from_north_deg: float) -> float:
    """The yaw about z counter-clockwise from east ({W}'s x) of a heading given counter-clockwise from north.

    The AHRS, the simulator and the report give yaw from north (NWU); in east-north-up a machine facing
    north has its x axis along +y, a turn of 90°."""
    return float(yaw_from_north_deg) + 90.0


@dataclass(frozen=True)
class HeadingFit:
    """A 2D rigid fit of map positions to GPS positions: ``gps ≈ Rz(rotation) map + offset`` (horizontal)."""

    rotation_deg: float
    """Counter-clockwise turn about z that takes the map's horizontal axes onto east/north."""
    offset_m: np.ndarray
    """(east, north) of the map's origin in the GPS frame, after the turn."""
    sigma_deg: float
    """1σ of `rotation_deg`: the residual noise over the positions' spread, and the lever arm."""
    residual_rms_m: float
    inliers: int
    used: int
    spread_m: float

    def to_json_dict(self) -> dict:
        return {"rotation_deg": self.rotation_deg, "offset_m": [float(v) for v in self.offset_m],
                "sigma_deg": self.sigma_deg, "residual_rms_m": self.residual_rms_m, "inliers": self.inliers,
                "photos": self.used, "spread_m": self.spread_m}


def rigid_2d(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    """(angle rad, offset): the least-squares ``b ≈ R(angle) a + offset`` (2D Kabsch: one atan2). The one
    2D rotation fit: `fit_heading` and the georeference's check (`products.georeference`) use it."""
    am, bm = a.mean(axis=0), b.mean(axis=0)
    p, q = a - am, b - bm
    ang = math.atan2(float(np.sum(p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0])), float(np.sum(p * q)))
    c, s = math.cos(ang), math.sin(ang)
    return ang, bm - np.array([[c, -s], [s, c]]) @ am


def fit_heading(map_xy, gps_xy, *, threshold_m: float = 2.0, iterations: int = 3,
                lever_arm_m: float = DEFAULT_LEVER_ARM_M, min_points: int = 3, sigma_floor_m: float = 0.0
                ) -> HeadingFit:
    """Turn about z between camera centres in a levelled, metric map and their local GPS east/north.

    Scale and level are the map's own (markers and IMU); only the heading and the horizontal offset are
    fitted, on all pairs and then `iterations` times on those within ``max(threshold_m, median + 3 ×
    1.4826 × MAD)`` of the fit (a photo whose GPS jumped leaves it). 1σ of the angle: noise σ per axis
    on N positions at RMS distance ρ from their centroid gives ``σ_θ = σ / (ρ √N)`` (σ from the inlier
    residuals, 3 parameters taken off); an unknown lever arm ℓ between the antenna and the camera
    centre turns with the UAV's heading and can bias the angle by up to ``ℓ / ρ``, added in quadrature.
    GNSS wander is correlated over a flight, which the residuals do not see (the simulated demo: 1 m
    σ with a 60 s correlation turned a 31-photo map by 1.06° while its residuals said 0.59°):
    `sigma_floor_m` bounds σ from below, as `estimate_gps_sim3` does.
    ValueError with fewer than `min_points` pairs, or positions that do not spread (a turn needs a lever).
    """
    a = np.asarray(map_xy, dtype=float).reshape(-1, 2)
    b = np.asarray(gps_xy, dtype=float).reshape(-1, 2)
    if len(a) < min_points or len(a) != len(b):
        raise ValueError(f"only {len(a)} photos with both a map position and GPS (at least {min_points} needed)")
    keep = np.ones(len(a), dtype=bool)
    for _ in range(max(1, iterations)):
        ang, off = rigid_2d(a[keep], b[keep])
        r = np.linalg.norm(b - _turn(a, ang) - off, axis=1)
        med = float(np.median(r[keep]))
        keep = r <= max(threshold_m, med + 3.0 * 1.4826 * float(np.median(np.abs(r[keep] - med))))
        if keep.sum() < min_points:
            raise ValueError(f"only {int(keep.sum())} photos agree with their GPS positions (at least {min_points})")
    ang, off = rigid_2d(a[keep], b[keep])
    res = b[keep] - _turn(a[keep], ang) - off
    n = int(keep.sum())
    rho = float(np.sqrt(np.mean(np.sum((a[keep] - a[keep].mean(axis=0)) ** 2, axis=1))))
    if rho < 1e-3:
        raise ValueError("the photos' positions do not spread horizontally: no heading can be fitted")
    sigma = max(sigma_floor_m, float(np.sqrt(np.sum(res ** 2) / max(1.0, 2.0 * n - 3.0))))
    sig = math.hypot(sigma / (rho * math.sqrt(n)), lever_arm_m / rho)
    return HeadingFit(math.degrees(ang), off, math.degrees(sig), float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))),
                      n, len(a), rho)


def _turn(xy: np.ndarray, ang: float) -> np.ndarray:
    c, s = math.cos(ang), math.sin(ang)
    return xy @ np.array([[c, -s], [s, c]]).T


def declination_deg(lat_deg: float, lon_deg: float, height_m: float, decimal_year: float) -> float:
    """Magnetic declination (east positive, degrees) from the World Magnetic Model (`pygeomag`).

    A date outside the model's five-year span is allowed (the secular variation extrapolated; a
    fraction of a degree per year) rather than refusing a map."""
    from pygeomag import GeoMag

    r = GeoMag().calculate(glat=float(lat_deg), glon=float(lon_deg), alt=float(height_m) / 1000.0,
                           time=float(decimal_year), allow_date_outside_lifespan=True)
    return float(r.d)


@dataclass(frozen=True)
class North:
    """Where {W}'s y axis points and how the machine's yaw stands against true north."""

    label: str
    """The georeference's ``north``: "true north (GPS)", "true north (magnetometer + declination)",
    "magnetic north", "machine heading", "given (by hand)"."""
    source: str
    """"gps", "magnetometer+declination", "magnetometer", "machine", "given"."""
    sigma_deg: float | None
    yaw_deg: float
    """The machine's yaw from {W}'s y axis (counter-clockwise), what M is built with (+ 90°)."""
    magnetic_yaw_deg: float | None = None
    declination_deg: float | None = None
    heading: HeadingFit | None = None
    note: str = ""
    map_from_gps: bool = False
    """True on a GPS-only map (`correction.run_gps`): {W} is the photos' own local east-north-up frame around
    their mean fix, so its origin is that fix (no offset to estimate) and no machine yaw is in it."""

    @property
    def true(self) -> bool:
        return self.label.startswith("true north")

    @property
    def disturbance_deg(self) -> float | None:
        """Measured compass error of the machine: GPS true heading − (magnetic heading + declination).

        Headings clockwise (compass); with yaws counter-clockwise that is (mag yaw − decl) − true yaw."""
        if self.source != "gps" or self.magnetic_yaw_deg is None or self.declination_deg is None:
            return None
        return _wrap180(self.magnetic_yaw_deg - self.declination_deg - self.yaw_deg)

    def to_json_dict(self) -> dict:
        """The report's ``attitude`` north fields (added to the IMU's attitude)."""
        ym = _wrap180(self.yaw_deg) if math.isfinite(self.yaw_deg) else None
        yt = ym if self.true else None
        d = {"north_source": self.label, "north_sigma_deg": self.sigma_deg, "yaw_true_deg": yt,
             "heading_true_deg": None if yt is None else (-yt) % 360.0, "yaw_map_deg": ym,
             "yaw_magnetic_deg": self.magnetic_yaw_deg, "declination_deg": self.declination_deg,
             "magnetic_disturbance_deg": self.disturbance_deg}
        if self.heading is not None:
            d["gps_heading_fit"] = self.heading.to_json_dict()
        if self.note:
            d["north_note"] = self.note
        return d


def _wrap180(deg: float) -> float:
    return (float(deg) + 180.0) % 360.0 - 180.0


def decide_north(yaw_deg: float, yaw_reference: str, declination: float | None,
                 heading: HeadingFit | None) -> North:
    """North for a marker-corrected map, best first: the GPS heading fit (`heading`, found with the map
    turned by the yaw below), else the magnetometer yaw less the declination, else what the yaw is.

    `yaw_deg` is the IMU's yaw from its reference (magnetic north for "north"); `declination` None
    when the site's position is unknown."""
    mag = float(yaw_deg) if yaw_reference == "north" else None
    start = yaw_before_gps(yaw_deg, yaw_reference, declination)
    if heading is not None:
        return North("true north (GPS)", "gps", heading.sigma_deg, start + heading.rotation_deg, mag, declination,
                     heading, "the map is turned onto the photos' GPS positions (the camera centres' fit)")
    if mag is not None and declination is not None:
        return North("true north (magnetometer + declination)", "magnetometer+declination",
                     math.hypot(WMM_SIGMA_DEG, MACHINE_DISTURBANCE_SIGMA_DEG), start, mag, declination, None,
                     "magnetometer yaw corrected by the World Magnetic Model's declination; the machine's own "
                     "magnetic disturbance is unmeasured: several degrees")
    if mag is not None:
        return North("magnetic north", "magnetometer", MACHINE_DISTURBANCE_SIGMA_DEG, start, mag, None, None,
                     "the site's position is unknown (no GPS), so no declination: north is magnetic")
    if yaw_reference == "given":
        return North("given (by hand)", "given", None, start)
    return North("machine heading", "machine", None, start)


def yaw_before_gps(yaw_deg: float, yaw_reference: str, declination: float | None) -> float:
    """The yaw the map is first built with: a magnetic yaw turned to true north where the declination is
    known (a compass heading h_true = h_mag + D, so a counter-clockwise yaw loses D)."""
    if yaw_reference == "north" and declination is not None:
        return float(yaw_deg) - float(declination)
    return float(yaw_deg)
