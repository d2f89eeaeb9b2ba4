"""The camera model: OpenCV pinhole with radial-tangential distortion (k1, k2, p1, p2).

Pixel convention: OpenCV's, pixel centres at integer coordinates, (0, 0) the centre of the top-left
pixel, which is also what cv2.aruco reports. COLMAP puts the top-left pixel's centre at (0.5, 0.5):
its "OPENCV" model has the same fx, fy, k1, k2, p1, p2 and cx, cy larger by 0.5 (`colmap_params`).
Mixing the two shifts every point by half a pixel, a classic bias in marker triangulation.

Undistortion is done here by Newton's method on the exact forward model rather than by
cv2.undistortPoints, whose fixed few iterations leave errors of a few hundredths of a pixel in the
image corners; the renderer's rays must be exact to keep reprojections sub-pixel true.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scenario import CameraSpec


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    """OpenCV convention (pixel centres at integers)."""
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """For cv2 functions: (k1, k2, p1, p2)."""
        return np.array([self.k1, self.k2, self.p1, self.p2])

    def scaled_focal(self, factor: float) -> "CameraIntrinsics":
        return CameraIntrinsics(self.width, self.height, self.fx * factor, self.fy * factor, self.cx, self.cy,
                                self.k1, self.k2, self.p1, self.p2)

    def without_distortion(self) -> "CameraIntrinsics":
        return CameraIntrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def colmap_params(self) -> list[float]:
        """COLMAP "OPENCV" params: fx, fy, cx, cy, k1, k2, p1, p2 with COLMAP's half-pixel shift."""
        return [self.fx, self.fy, self.cx + 0.5, self.cy + 0.5, self.k1, self.k2, self.p1, self.p2]

    def to_json_dict(self) -> dict:
        return {"width": self.width, "height": self.height,
                "opencv": {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                           "k1": self.k1, "k2": self.k2, "p1": self.p1, "p2": self.p2},
                "colmap": {"model": "OPENCV", "width": self.width, "height": self.height,
                           "params": self.colmap_params()}}

    # -- the model ------------------------------------------------------------------------------
    def distort(self, x, y):
        """Normalised undistorted (x, y) → normalised distorted (x, y)."""
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + self.k2 * r2)
        xy = x * y
        xd = x * radial + 2.0 * self.p1 * xy + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * xy
        return xd, yd

    def undistort_normalized(self, xd, yd, iterations: int = 20, tol: float = 1e-13):
        """Normalised distorted → undistorted, by Newton's method on `distort` (element-wise)."""
        xd = np.asarray(xd, np.float64)
        yd = np.asarray(yd, np.float64)
        x, y = xd.copy(), yd.copy()
        k1, k2, p1, p2 = self.k1, self.k2, self.p1, self.p2
        if k1 == k2 == p1 == p2 == 0.0:
            return x, y
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + k2 * r2)
            drad = 2.0 * k1 + 4.0 * k2 * r2  # d(radial)/d(x) = drad * x
            fx_, fy_ = self.distort(x, y)
            ex, ey = fx_ - xd, fy_ - yd
            a = radial + x * drad * x + 2.0 * p1 * y + 6.0 * p2 * x  # ∂xd/∂x
            b = x * drad * y + 2.0 * p1 * x + 2.0 * p2 * y  # ∂xd/∂y
            c = y * drad * x + 2.0 * p1 * x + 2.0 * p2 * y  # ∂yd/∂x
            d = radial + y * drad * y + 6.0 * p1 * y + 2.0 * p2 * x  # ∂yd/∂y
            det = a * d - b * c
            x = x - (d * ex - b * ey) / det
            y = y - (-c * ex + a * ey) / det
            if max(float(np.abs(ex).max(initial=0.0)), float(np.abs(ey).max(initial=0.0))) < tol:
                break
        return x, y

    def pixel_to_normalized(self, u, v):
        """Pixels (OpenCV) → normalised undistorted coordinates (the ray is (x, y, 1))."""
        xd = (np.asarray(u, np.float64) - self.cx) / self.fx
        yd = (np.asarray(v, np.float64) - self.cy) / self.fy
        return self.undistort_normalized(xd, yd)

    def normalized_to_pixel(self, x, y):
        xd, yd = self.distort(np.asarray(x, np.float64), np.asarray(y, np.float64))
        return self.fx * xd + self.cx, self.fy * yd + self.cy

    def project(self, r_world_cam: np.ndarray, centre: np.ndarray, points_world) -> tuple[np.ndarray, np.ndarray]:
        """(pixels (N, 2), depth (N,)) of world points seen by a camera at `centre` with `r_world_cam`."""
        p = np.atleast_2d(np.asarray(points_world, np.float64))
        pc = (p - np.asarray(centre, np.float64)) @ np.asarray(r_world_cam, np.float64)  # Rᵀ (X − C), row-wise
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = self.normalized_to_pixel(pc[:, 0] / z, pc[:, 1] / z)
        return np.stack([u, v], axis=1), z

    def in_image(self, px: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether pixel positions lie inside the image (OpenCV: −0.5 .. width − 0.5)."""
        return ((px[:, 0] >= -0.5 + margin) & (px[:, 0] <= self.width - 0.5 - margin)
                & (px[:, 1] >= -0.5 + margin) & (px[:, 1] <= self.height - 0.5 - margin))


def true_intrinsics(spec: CameraSpec) -> CameraIntrinsics:
    """The lens the photos are rendered with."""
    w, h = spec.image_size
    f = (w / 2) / math.tan(math.radians(spec.hfov_deg) / 2)
    ox, oy = spec.principal_offset_px
    k1, k2, p1, p2 = spec.distortion
    return CameraIntrinsics(w, h, f, f, (w - 1) / 2 + ox, (h - 1) / 2 + oy, k1, k2, p1, p2)


def nominal_intrinsics(spec: CameraSpec) -> CameraIntrinsics:
    """What the pipeline is told: the true lens with the configured focal error (and maybe no distortion)."""
    n = true_intrinsics(spec).scaled_focal(1 + spec.nominal_focal_error)
    return n.without_distortion() if spec.nominal_distortion == "none" else n
