"""The terrain: an analytic heightfield z = h(x, y) with its exact gradient.

A tilted plane (the site's slope), gentle long undulations, shallow pits, soil mounds and a straight
road cut level across the slope. Analytic rather than gridded because the truth must be exact (the
gauges, the region slope and the renderer's ray intersections all use the same function) and the
gradient is needed by Newton's method when intersecting rays. Every feature is C¹ (smoothstep
profiles), so normals are continuous and Newton converges.

All functions take numpy arrays of x and y (any shape, float32 or float64) and work element-wise;
features are evaluated only where their support reaches, since most points lie outside any one pit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .frames import compass_to_world_xy, world_xy_to_compass
from .scenario import Mound, Pit, Road, TerrainSpec


def _smoothstep(u):
    """3u² − 2u³ on [0, 1] (clamped) and its derivative."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u), 6.0 * u * (1.0 - u)


@dataclass(frozen=True)
class Wave:
    amplitude_m: float
    kx: float
    ky: float
    phase: float


class Terrain:
    """The heightfield of a `TerrainSpec`; `seed` fixes the undulation waves."""

    def __init__(self, spec: TerrainSpec, seed: int = 0):
        self.spec = spec
        down = compass_to_world_xy(spec.downhill_azimuth_deg)
        t = math.tan(math.radians(spec.slope_deg))
        # z = a x + b y falls along `down` at tan(slope).
        self.plane_ab = (-t * float(down[0]), -t * float(down[1]))
        rng = np.random.default_rng([seed, 0x7E44A1])
        waves = []
        if spec.undulation_m > 0:
            amps = rng.uniform(0.5, 1.0, spec.undulation_waves)
            amps *= spec.undulation_m / amps.sum()
            for a in amps:
                lam = rng.uniform(10.0, 40.0)
                th = rng.uniform(0, 2 * math.pi)
                k = 2 * math.pi / lam
                waves.append(Wave(float(a), k * math.cos(th), k * math.sin(th), float(rng.uniform(0, 2 * math.pi))))
        self.waves = tuple(waves)
        road = spec.road
        if road is not None:
            self._road_along = compass_to_world_xy(road.azimuth_deg)
            self._road_across = np.array([-self._road_along[1], self._road_along[0]])  # 90° to the left
        # Bounds of h − plane, for bracketing ray intersections.
        wave_sum = sum(w.amplitude_m for w in self.waves)
        road_tilt = 0.0 if road is None else t * (road.width_m / 2 + road.shoulder_m)
        self.above_plane_m = sum(m.height_m for m in spec.mounds) + wave_sum + road_tilt + 0.01
        self.below_plane_m = (max([p.depth_m for p in spec.pits], default=0.0)
                              + (0.0 if road is None else road.cut_m) + wave_sum + road_tilt + 0.01)

    # -- the function ----------------------------------------------------------------------------
    def plane(self, x, y):
        a, b = self.plane_ab
        return a * x + b * y

    def _natural(self, x, y, grad: bool):
        """Plane + waves + mounds + pits (everything but the road)."""
        a, b = self.plane_ab
        h = a * x + b * y
        if grad:
            hx = np.full_like(h, a)
            hy = np.full_like(h, b)
        for w in self.waves:
            arg = w.kx * x + w.ky * y + w.phase
            h = h + w.amplitude_m * np.sin(arg)
            if grad:
                c = w.amplitude_m * np.cos(arg)
                hx = hx + w.kx * c
                hy = hy + w.ky * c
        for f in (*self.spec.mounds, *self.spec.pits):
            cx, cy = f.centre_m
            r = f.radius_m
            dx = x - cx
            dy = y - cy
            inside = np.nonzero((np.abs(dx) < r) & (np.abs(dy) < r))
            if inside[0].size == 0:
                continue
            dxi, dyi = dx[inside], dy[inside]
            rr = np.sqrt(dxi * dxi + dyi * dyi)
            if isinstance(f, Mound):
                u = np.minimum(rr / r, 1.0)
                s = 1.0 - u * u
                dh = f.height_m * s * s
                # d/dr = H · 2 s · (−2u / R); divided by r for the x, y components: −4 H s / R².
                k = -4.0 * f.height_m * s / (r * r)
            else:
                assert isinstance(f, Pit)
                v, dv = _smoothstep((r - rr) / f.wall_m)
                dh = -f.depth_m * v
                # d/dr of −D S((R − r)/w) = D S'/w; per unit dx: (D S'/w) / r · dx.
                k = f.depth_m * dv / f.wall_m / np.maximum(rr, 1e-9)
            h[inside] += dh.astype(h.dtype, copy=False)
            if grad:
                hx[inside] += (k * dxi).astype(h.dtype, copy=False)
                hy[inside] += (k * dyi).astype(h.dtype, copy=False)
        return (h, hx, hy) if grad else h

    def height(self, x, y):
        """z = h(x, y)."""
        return self.height_and_gradient(np.asarray(x), np.asarray(y), grad=False)

    def height_and_gradient(self, x, y, grad: bool = True):
        """(h, ∂h/∂x, ∂h/∂y), or just h when `grad` is False."""
        x = np.asarray(x)
        y = np.asarray(y)
        if x.dtype not in (np.float32, np.float64):
            x = x.astype(np.float64)
            y = y.astype(np.float64)
        x, y = np.broadcast_arrays(x, y)
        shape = x.shape
        x = x.ravel()
        y = y.ravel()
        out = self._natural(x, y, grad)
        road = self.spec.road
        if road is not None:
            out = self._with_road(x, y, out, grad, road)
        if grad:
            return tuple(o.reshape(shape) for o in out)
        return out.reshape(shape)

    def _with_road(self, x, y, nat, grad: bool, road: Road):
        """Blend the natural surface into the road's: level across, natural height of the centre line.

        Inside the road the height is that of the natural ground under the centre line, minus the cut;
        over the shoulder a smoothstep blends back to the natural ground.
        """
        ax, ay = self._road_along
        nx, ny = self._road_across
        px, py = road.through_m
        s = (x - px) * nx + (y - py) * ny  # signed distance across (left positive)
        half = road.width_m / 2
        near = np.nonzero(np.abs(s) < half + road.shoulder_m)[0]
        if near.size == 0:
            return nat
        si = s[near]
        cxs = x[near] - si * nx  # the centre-line point
        cys = y[near] - si * ny
        centre = self._natural(cxs, cys, grad)
        w, dw = _smoothstep((half + road.shoulder_m - np.abs(si)) / road.shoulder_m)
        if grad:
            h, hx, hy = (np.array(a, copy=True) for a in nat)
            hc, hcx, hcy = centre
            hc = hc - road.cut_m
            # ∇ of the road surface: only the along-road slope of the centre line survives.
            slope_along = hcx * ax + hcy * ay
            rx, ry = slope_along * ax, slope_along * ay
            hn, hnx, hny = h[near], hx[near], hy[near]
            # ∂w/∂s = −dw/shoulder · sign(s); ∇s = across.
            dws = -dw / road.shoulder_m * np.sign(si)
            diff = hc - hn
            h[near] = hn + w * diff
            hx[near] = hnx + w * (rx - hnx) + dws * nx * diff
            hy[near] = hny + w * (ry - hny) + dws * ny * diff
            return h, hx, hy
        h = np.array(nat, copy=True)
        hn = h[near]
        h[near] = hn + w * ((centre - road.cut_m) - hn)
        return h

    def normal(self, x, y) -> np.ndarray:
        """Unit upward normals, shape (..., 3)."""
        _, hx, hy = self.height_and_gradient(np.asarray(x, float), np.asarray(y, float))
        n = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    # -- derived geometry for the truth -----------------------------------------------------------
    def point(self, x: float, y: float) -> np.ndarray:
        """The world point on the surface above (x, y)."""
        return np.array([x, y, float(self.height(np.array([x]), np.array([y]))[0])])

    def road_edge_points(self, station_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The two road edges (where the level road surface ends) across the road at `station_m`."""
        road = self.spec.road
        if road is None:
            raise ValueError("the terrain has no road")
        c = np.asarray(road.through_m) + station_m * self._road_along
        half = road.width_m / 2
        left = c + half * self._road_across
        right = c - half * self._road_across
        return self.point(*left), self.point(*right)

    def pit_rim_points(self, index: int, azimuth_deg: float) -> tuple[np.ndarray, np.ndarray]:
        """Two points on the pit's rim (r = radius, where the wall meets the natural ground), opposite."""
        pit = self.spec.pits[index]
        d = compass_to_world_xy(azimuth_deg) * pit.radius_m
        c = np.asarray(pit.centre_m)
        return self.point(*(c - d)), self.point(*(c + d))

    def height_grid(self, cell_m: float, margin_m: float = 0.0):
        """Heights on a regular grid covering the extent: (x0, y0, heights[i, j] at x0 + i·cell, y0 + j·cell)."""
        ex, ey = self.spec.extent_m
        nx = int(round((ex + 2 * margin_m) / cell_m)) + 1
        ny = int(round((ey + 2 * margin_m) / cell_m)) + 1
        x0, y0 = -ex / 2 - margin_m, -ey / 2 - margin_m
        xs = x0 + cell_m * np.arange(nx)
        ys = y0 + cell_m * np.arange(ny)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        return x0, y0, self.height(gx, gy)

    def fit_plane(self, x, y) -> tuple[np.ndarray, float, float]:
        """Least-squares plane z = a x + b y + c through the surface at the sample points: (normal, slope°, aspect°).

        The aspect is the compass bearing of the downhill direction. This is the "mean slope of a
        region" the pipeline's plane fit estimates, hence the truth it is judged against.
        """
        x = np.asarray(x, float).ravel()
        y = np.asarray(y, float).ravel()
        z = self.height(x, y)
        a = np.stack([x, y, np.ones_like(x)], axis=1)
        (pa, pb, _), *_ = np.linalg.lstsq(a, z, rcond=None)
        n = np.array([-pa, -pb, 1.0])
        n /= np.linalg.norm(n)
        slope = math.degrees(math.atan(math.hypot(pa, pb)))
        aspect = world_xy_to_compass((-pa, -pb)) if math.hypot(pa, pb) > 1e-12 else 0.0
        return n, slope, aspect

    def local_slope_deg(self, x, y) -> np.ndarray:
        """Slope angle of the surface at each point (degrees)."""
        _, hx, hy = self.height_and_gradient(np.asarray(x, float), np.asarray(y, float))
        return np.degrees(np.arctan(np.hypot(hx, hy)))

    def describe(self) -> dict:
        """The function's parameters, for the truth file (enough to re-implement `height`)."""
        s = self.spec
        a, b = self.plane_ab
        return {
            "formula": ("h = a*x + b*y + sum_waves A*sin(kx*x + ky*y + phase) + sum_mounds H*(1-(r/R)^2)^2 [r<R] "
                        "- sum_pits D*smoothstep((R-r)/wall), then the road: within |s| < width/2 the height "
                        "is h_natural(centre-line point) - cut, blended back to h_natural over the shoulder with "
                        "smoothstep((width/2 + shoulder - |s|)/shoulder); s = signed distance across the road; "
                        "smoothstep(u) = 3u^2 - 2u^3 on [0,1]"),
            "extent_m": list(s.extent_m),
            "slope_deg": s.slope_deg,
            "downhill_azimuth_deg": s.downhill_azimuth_deg,
            "plane": {"a": a, "b": b},
            "waves": [{"amplitude_m": w.amplitude_m, "kx": w.kx, "ky": w.ky, "phase": w.phase} for w in self.waves],
            "pits": [{"centre_m": list(p.centre_m), "radius_m": p.radius_m, "depth_m": p.depth_m, "wall_m": p.wall_m}
                     for p in s.pits],
            "mounds": [{"centre_m": list(m.centre_m), "radius_m": m.radius_m, "height_m": m.height_m}
                       for m in s.mounds],
            "road": None if s.road is None else {
                "through_m": list(s.road.through_m), "azimuth_deg": s.road.azimuth_deg, "width_m": s.road.width_m,
                "cut_m": s.road.cut_m, "shoulder_m": s.road.shoulder_m,
                "along_xy": self._road_along.tolist(), "across_xy": self._road_across.tolist()},
        }


def points_in_polygon(x: np.ndarray, y: np.ndarray, poly) -> np.ndarray:
    """Even-odd rule, vectorised over the points."""
    inside = np.zeros(np.shape(x), bool)
    pts = list(poly)
    for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1]):
        cond = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= cond & (x < xc)
    return inside


def polygon_samples(poly, spacing_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Grid points inside a polygon."""
    p = np.asarray(poly, float)
    xs = np.arange(p[:, 0].min(), p[:, 0].max() + spacing_m / 2, spacing_m)
    ys = np.arange(p[:, 1].min(), p[:, 1].max() + spacing_m / 2, spacing_m)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    m = points_in_polygon(gx, gy, [tuple(q) for q in p])
    return gx[m], gy[m]
