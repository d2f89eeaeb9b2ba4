"""Photo-like procedural textures: the ground's colour map and the mip-mapped sampler the renderer uses.

What SIFT needs, at every flying height: blobs and corners at all scales and no flat-colour areas.
The ground is multi-octave noise fields (soil brightness, clay, moisture, grass) turned into colour,
with roads, pits and mounds coloured by the terrain's own geometry, and thousands of stones drawn on
top (each with its shadow and highlight, which is what a stone looks like from the air). Two maps:
a coarse one over the whole site (about the 20 m GSD) and a detail patch around the machine (about
the 5 m GSD) with pebbles and grass blades. The patch is made from the coarse map upsampled, with
the detail added, and the coarse map under it is replaced by the patch averaged back down; so both
describe one world, and a 5 m photo and a 20 m photo see the same stones.

Sampling is mip-mapped (trilinear between levels, chosen from each sample's footprint on the
ground), so a texel never aliases into false features and a marker edge's position stays true.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from .frames import compass_to_world_xy
from .scenario import TextureSpec
from .terrain import Terrain

TEXTURE_VERSION = 3
"""Bump when the generator changes what it draws: it is part of the cache key."""


_REMAP_ROW = 4096

# -- sampling -------------------------------------------------------------------------------------

class MipTexture:
    """An image over a rectangle of a 2D parameter space (u along columns, v along rows) with its pyramid.

    Texel (r, c) of level k covers u in [u0 + c·τk, u0 + (c+1)·τk], with τk = τ0·2^k; a texel's value is
    the mean over its area (levels are built with INTER_AREA), so bilinear sampling at texel centres
    reconstructs an area-filtered image.
    """

    def __init__(self, levels: Sequence[np.ndarray], texel_m: float, origin: tuple[float, float] = (0.0, 0.0),
                 border: int = cv2.BORDER_REPLICATE):
        self.levels = list(levels)
        self.texel_m = float(texel_m)
        self.origin = (float(origin[0]), float(origin[1]))
        self.border = border
        """Beyond the image: replicated edge (faces) or mirrored (the ground far away, seen by obliques)."""

    @classmethod
    def build(cls, image: np.ndarray, texel_m: float, origin=(0.0, 0.0), max_levels: int = 12,
              min_size: int = 4, border: int = cv2.BORDER_REPLICATE) -> "MipTexture":
        levels = [image]
        while len(levels) < max_levels and min(levels[-1].shape[:2]) >= 2 * min_size:
            prev = levels[-1]
            h, w = prev.shape[:2]
            if h % 2 or w % 2:  # keep level k's texels exactly 2^k level-0 texels wide
                prev = prev[: h - h % 2, : w - w % 2]
            levels.append(cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA))
        return cls(levels, texel_m, origin, border)

    @property
    def size_m(self) -> tuple[float, float]:
        h, w = self.levels[0].shape[:2]
        return w * self.texel_m, h * self.texel_m

    def sample(self, u: np.ndarray, v: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Colours (N, 3) float32 at parameter points, filtered to each point's footprint (metres)."""
        n = u.shape[0]
        out = np.empty((n, 3), np.float32)
        if n == 0:
            return out
        lam = np.log2(np.maximum(footprint_m, 1e-9) / self.texel_m)
        lam = np.clip(lam, 0.0, len(self.levels) - 1.0)
        lo = np.minimum(np.floor(lam).astype(np.int32), len(self.levels) - 1)
        frac = (lam - lo).astype(np.float32)
        k_lo, k_hi = int(lo.min()), int(lo.max())
        for k in range(k_lo, k_hi + 1):
            idx = np.nonzero(lo == k)[0] if k_lo != k_hi else np.arange(n)
            if idx.size == 0:
                continue
            a = self._bilinear(k, u[idx], v[idx])
            if k + 1 < len(self.levels):
                b = self._bilinear(k + 1, u[idx], v[idx])
                f = frac[idx, None]
                a = a + (b - a) * f
            out[idx] = a
        return out

    def _bilinear(self, k: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        tau = self.texel_m * (1 << k)
        n = u.shape[0]
        # cv2.remap wants both map dimensions below 32767: lay the points out in rows of 4096.
        rows = -(-n // _REMAP_ROW)
        mx = np.zeros(rows * _REMAP_ROW, np.float32)
        my = np.zeros(rows * _REMAP_ROW, np.float32)
        mx[:n] = (u - self.origin[0]) / tau - 0.5
        my[:n] = (v - self.origin[1]) / tau - 0.5
        img = self.levels[k]
        res = cv2.remap(img, mx.reshape(rows, _REMAP_ROW), my.reshape(rows, _REMAP_ROW), cv2.INTER_LINEAR,
                        borderMode=self.border)
        return res.reshape(rows * _REMAP_ROW, -1)[:n].astype(np.float32)


@dataclass
class GroundTexture:
    """The ground's albedo (BGR, 0–255): the coarse map everywhere, the detail patch where it is finer."""

    coarse: MipTexture
    detail: MipTexture | None

    def sample(self, x: np.ndarray, y: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        out = np.empty((x.shape[0], 3), np.float32)
        use_detail = np.zeros(x.shape[0], bool)
        if self.detail is not None:
            (u0, v0), (su, sv) = self.detail.origin, self.detail.size_m
            use_detail = ((footprint_m < self.coarse.texel_m) & (x > u0) & (x < u0 + su) & (y > v0) & (y < v0 + sv))
            idx = np.nonzero(use_detail)[0]
            if idx.size:
                out[idx] = self.detail.sample(x[idx], y[idx], footprint_m[idx])
        idx = np.nonzero(~use_detail)[0]
        if idx.size:
            out[idx] = self.coarse.sample(x[idx], y[idx], footprint_m[idx])
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        d = {f"coarse{k}": a for k, a in enumerate(self.coarse.levels)}
        if self.detail is not None:
            d.update({f"detail{k}": a for k, a in enumerate(self.detail.levels)})
        return d

    def meta(self) -> dict:
        m = {"coarse": {"texel_m": self.coarse.texel_m, "origin": list(self.coarse.origin),
                        "levels": len(self.coarse.levels)}}
        if self.detail is not None:
            m["detail"] = {"texel_m": self.detail.texel_m, "origin": list(self.detail.origin),
                           "levels": len(self.detail.levels)}
        return m

    @classmethod
    def from_arrays(cls, meta: dict, arrays) -> "GroundTexture":
        c = meta["coarse"]
        coarse = MipTexture([arrays[f"coarse{k}"] for k in range(c["levels"])], c["texel_m"], tuple(c["origin"]),
                            cv2.BORDER_REFLECT_101)
        detail = None
        if "detail" in meta:
            d = meta["detail"]
            detail = MipTexture([arrays[f"detail{k}"] for k in range(d["levels"])], d["texel_m"], tuple(d["origin"]))
        return cls(coarse, detail)


# -- noise ----------------------------------------------------------------------------------------

def fractal_noise(shape: tuple[int, int], texel_m: float, wavelengths_m: Sequence[float],
                  rng: np.random.Generator, exponent: float = 0.5) -> np.ndarray:
    """Sum of smooth random fields (bicubic value noise), one per wavelength, amplitude ∝ λ^exponent.

    Normalised to zero mean and unit standard deviation. Wavelengths shorter than two texels are
    skipped: they cannot be represented and would only alias.
    """
    h, w = shape
    out = np.zeros(shape, np.float32)
    for lam in wavelengths_m:
        cell = lam / texel_m
        if cell < 2.0:
            continue
        # Long waves are made at a lower resolution (8+ samples per wave) and enlarged bilinearly:
        # the same field, at a fraction of the cost of bicubic interpolation at full size.
        sub = max(1, int(cell // 8))
        hs, ws = -(-h // sub), -(-w // sub)
        c = cell / sub
        gh, gw = int(hs / c) + 4, int(ws / c) + 4
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        off = float(rng.uniform(1.0, 2.0))
        m = np.array([[1.0 / c, 0.0, off], [0.0, 1.0 / c, off]], np.float32)
        layer = cv2.warpAffine(g, m, (ws, hs), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REFLECT)
        if sub > 1:
            layer = cv2.resize(layer, (ws * sub, hs * sub), interpolation=cv2.INTER_LINEAR)[:h, :w]
        out += layer * np.float32(lam ** exponent)
    sd = float(out.std())
    if sd > 0:
        out -= float(out.mean())
        out /= sd
    return out


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _lerp(a, b, t):
    return a + (b - a) * t


# -- the ground -----------------------------------------------------------------------------------

_BGR = {
    "dry": (116, 140, 160), "clay": (92, 114, 150), "wet": (72, 86, 102), "grass": (58, 112, 88),
    "dry_grass": (86, 140, 150), "gravel": (140, 144, 147), "rut": (104, 110, 116), "pit": (64, 76, 90),
    "wall": (84, 100, 118), "loose": (120, 148, 170), "shoulder": (122, 142, 156), "track": (88, 104, 118),
}


def _col(name: str) -> np.ndarray:
    return np.array(_BGR[name], np.float32)


@dataclass(frozen=True)
class PaintMark:
    """A surveyor's paint mark on the ground: a white cross with a red dot, at a gauge's endpoint."""

    x: float
    y: float
    arm_m: float = 0.15
    line_m: float = 0.03


@dataclass(frozen=True)
class TrackPath:
    """Crawler tracks left on the ground: two bands `gauge_m` apart along a polyline (world x, y)."""

    points: tuple[tuple[float, float], ...]
    gauge_m: float = 2.0
    band_m: float = 0.5
    strength: float = 1.0
    """0–1: how fresh (dark and sharp) the marks are."""


class _Canvas:
    """A uint8 BGR image over a world rectangle, with world → pixel helpers for cv2 drawing."""

    SHIFT = 4

    def __init__(self, image: np.ndarray, x0: float, y0: float, texel_m: float):
        self.image = image
        self.x0, self.y0, self.texel_m = x0, y0, texel_m
        self._k = (1 << self.SHIFT) / texel_m
        self._off = 0.5 * (1 << self.SHIFT)

    def px(self, x: float, y: float) -> tuple[int, int]:
        # Texel centres sit at half-integers of world/texel, as `MipTexture` samples them.
        return int((x - self.x0) * self._k - self._off + 0.5), int((y - self.y0) * self._k - self._off + 0.5)

    def contains(self, x: float, y: float, r: float) -> bool:
        h, w = self.image.shape[:2]
        return (self.x0 - r < x < self.x0 + w * self.texel_m + r) and (self.y0 - r < y < self.y0 + h * self.texel_m + r)

    def inside(self, x: float, y: float, r: float) -> bool:
        h, w = self.image.shape[:2]
        return (self.x0 + r < x < self.x0 + w * self.texel_m - r) and (self.y0 + r < y < self.y0 + h * self.texel_m - r)

    def ellipse(self, x, y, ax_m, ay_m, angle, color) -> None:
        axes = (max(1, int(ax_m * self._k + 0.5)), max(1, int(ay_m * self._k + 0.5)))
        cv2.ellipse(self.image, self.px(x, y), axes, angle, 0, 360, color, -1, cv2.LINE_AA, self.SHIFT)

    def line(self, x0, y0, x1, y1, width_m, color) -> None:
        t = max(1, int(round(width_m / self.texel_m)))
        cv2.line(self.image, self.px(x0, y0), self.px(x1, y1), color, t, cv2.LINE_AA, self.SHIFT)


@dataclass(frozen=True)
class _Stones:
    """Stones to draw, one row each: position, radii, angle and body colour (BGR)."""

    x: np.ndarray
    y: np.ndarray
    r: np.ndarray
    ry: np.ndarray
    angle: np.ndarray
    body: np.ndarray

    @classmethod
    def make(cls, rng: np.random.Generator, x, y, r, base: np.ndarray) -> "_Stones":
        n = len(x)
        shade = rng.uniform(0.7, 1.25, n)[:, None]
        grey = base.mean(axis=1, keepdims=True)
        body = np.clip((0.55 * base + 0.45 * grey) * shade + rng.normal(0, 5, (n, 3)), 20, 240)
        return cls(np.asarray(x), np.asarray(y), np.asarray(r), np.asarray(r) * rng.uniform(0.55, 1.0, n),
                   rng.uniform(0, 180, n), body)


def _draw_stones(c: _Canvas, st: _Stones, idx, sun_xy: np.ndarray) -> None:
    """Stones seen from above: each one's cast shadow, a darker rim, its sunlit body, a highlight."""
    sun = (float(sun_xy[0]), float(sun_xy[1]))
    shadow = (st.body * 0.42).tolist()
    rim = (st.body * 0.78).tolist()
    light = np.minimum(255.0, st.body * 1.12 + 6).tolist()
    glint = np.minimum(255.0, st.body * 1.35 + 18).tolist()
    xs, ys, rs, rys, angs = st.x.tolist(), st.y.tolist(), st.r.tolist(), st.ry.tolist(), st.angle.tolist()
    for i in idx:
        x, y, r, ry, a = xs[i], ys[i], rs[i], rys[i], angs[i]
        c.ellipse(x - 0.45 * sun[0] * r, y - 0.45 * sun[1] * r, r * 1.02, ry * 1.02, a, shadow[i])
        c.ellipse(x, y, r, ry, a, rim[i])
        c.ellipse(x + 0.12 * sun[0] * r, y + 0.12 * sun[1] * r, r * 0.82, ry * 0.8, a, light[i])
        c.ellipse(x + 0.3 * sun[0] * r, y + 0.3 * sun[1] * r, r * 0.35, ry * 0.3, a, glint[i])


def _stone_radii(rng: np.random.Generator, n: int, r_min: float, r_max: float, alpha: float = 2.3) -> np.ndarray:
    """Truncated Pareto radii: many small stones, a few big ones, as on real ground."""
    u = rng.uniform(0, 1, n)
    a = r_min ** -alpha
    b = r_max ** -alpha
    return (a - u * (a - b)) ** (-1 / alpha)


def _compose(xs: np.ndarray, ys: np.ndarray, fields: dict[str, np.ndarray], terrain: Terrain,
             grass_cover: float) -> np.ndarray:
    """Albedo (BGR float32) of the texels at xs (columns) × ys (rows) from the noise fields."""
    soil, clay, moist, veg, grain = (fields[k] for k in ("soil", "clay", "moist", "veg", "grain"))
    X = xs[None, :]
    Y = ys[:, None]
    t_clay = _smooth(0.5 + 0.35 * clay)[..., None]
    col = _lerp(_col("dry"), _col("clay"), t_clay)
    col = _lerp(col, _col("wet"), _smooth(0.35 + 0.3 * moist)[..., None] * 0.6)
    col = col * (1.0 + 0.16 * soil + 0.06 * grain)[..., None]
    if grass_cover > 0:
        thr = float(np.quantile(veg[:: max(1, veg.shape[0] // 256), :: max(1, veg.shape[1] // 256)], 1 - grass_cover))
        g = _smooth((veg - thr) / 0.35)[..., None]
        grass = _lerp(_col("grass"), _col("dry_grass"), _smooth(0.5 + 0.5 * clay)[..., None])
        grass = grass * (1.0 + 0.25 * grain + 0.1 * soil)[..., None]
        col = _lerp(col, grass, g * 0.9)
    spec = terrain.spec
    for pit in spec.pits:
        r = np.sqrt((X - pit.centre_m[0]) ** 2 + (Y - pit.centre_m[1]) ** 2)
        inside = _smooth((pit.radius_m + 0.05 - r) / 0.25)[..., None]
        floor = _smooth((pit.radius_m - pit.wall_m - r) / 0.4)[..., None]
        pc = _col("pit") * (1.0 + 0.2 * soil + 0.12 * grain)[..., None]
        wall = _col("wall") * (1.0 + 0.15 * soil + 0.15 * grain)[..., None]
        col = _lerp(col, _lerp(wall, pc, floor), inside)
    for m in spec.mounds:
        r = np.sqrt((X - m.centre_m[0]) ** 2 + (Y - m.centre_m[1]) ** 2)
        t = _smooth((m.radius_m - r) / (0.3 * m.radius_m))[..., None]
        col = _lerp(col, _col("loose") * (1.0 + 0.2 * soil + 0.15 * grain)[..., None], t)
    road = spec.road
    if road is not None:
        along = compass_to_world_xy(road.azimuth_deg)
        across = np.array([-along[1], along[0]])
        s = (X - road.through_m[0]) * across[0] + (Y - road.through_m[1]) * across[1]
        half = road.width_m / 2
        a = np.abs(s)
        on_road = _smooth((half - a) / 0.06 + 0.5)[..., None]
        shoulder = _smooth((half + road.shoulder_m - a) / 0.3)[..., None] * (1 - on_road)
        gravel = _col("gravel") * (1.0 + 0.12 * soil + 0.14 * grain)[..., None]
        rut = np.exp(-((a - half * 0.5) / (0.22 + 0.05 * clay)) ** 2)[..., None]
        gravel = _lerp(gravel, _col("rut") * (1.0 + 0.1 * grain)[..., None], rut * 0.7)
        col = _lerp(col, _col("shoulder") * (1.0 + 0.12 * soil + 0.1 * grain)[..., None], shoulder * 0.8)
        col = _lerp(col, gravel, on_road)
    return col


def _fields(shape, texel_m: float, rng: np.random.Generator, finest_m: float) -> dict[str, np.ndarray]:
    oct_ = [24, 12, 6, 3, 1.5, 0.75, 0.36, 0.18, 0.09, 0.045, 0.022, 0.011]
    return {
        "soil": fractal_noise(shape, texel_m, [w for w in oct_ if w >= finest_m], rng, 0.45),
        "clay": fractal_noise(shape, texel_m, [20, 9, 4, 1.8], rng, 0.8),
        "moist": fractal_noise(shape, texel_m, [16, 7, 3, 1.2, 0.5], rng, 0.7),
        "veg": fractal_noise(shape, texel_m, [10, 4, 1.6, 0.6, 0.25], rng, 0.6),
        "grain": fractal_noise(shape, texel_m, [w for w in (0.16, 0.08, 0.04, 0.02, 0.01) if w >= finest_m], rng, 0.3),
    }


def _aligned(v: float, step: float) -> float:
    return math.floor(v / step) * step


@dataclass(frozen=True)
class GroundInputs:
    """Everything besides the terrain that the ground texture depends on (hashed for the cache)."""

    spec: TextureSpec
    detail_centre: tuple[float, float]
    marks: tuple[PaintMark, ...] = ()
    tracks: tuple[TrackPath, ...] = ()
    sun_azimuth_deg: float = 135.0
    seed: int = 0


def generate_ground(terrain: Terrain, inputs: GroundInputs) -> GroundTexture:
    """The ground texture of a site; deterministic in its arguments."""
    spec, detail_centre, marks, tracks, seed = (inputs.spec, inputs.detail_centre, inputs.marks, inputs.tracks,
                                                inputs.seed)
    rng = np.random.default_rng([seed, 0x6E0A7])
    sun_xy = compass_to_world_xy(inputs.sun_azimuth_deg)
    ex, ey = terrain.spec.extent_m
    tau = spec.texel_m
    factor = max(1, int(round(tau / spec.detail_texel_m)))
    x0 = _aligned(-ex / 2 - spec.margin_m, tau)
    y0 = _aligned(-ey / 2 - spec.margin_m, tau)
    nx = int(math.ceil((ex / 2 + spec.margin_m - x0) / tau / 16)) * 16
    ny = int(math.ceil((ey / 2 + spec.margin_m - y0) / tau / 16)) * 16
    xs = (x0 + (np.arange(nx) + 0.5) * tau).astype(np.float32)
    ys = (y0 + (np.arange(ny) + 0.5) * tau).astype(np.float32)

    fields = _fields((ny, nx), tau, rng, 2 * tau)
    coarse = np.empty((ny, nx, 3), np.uint8)
    step = 512
    for r0 in range(0, ny, step):
        sub = {k: v[r0:r0 + step] for k, v in fields.items()}
        coarse[r0:r0 + step] = np.clip(_compose(xs, ys[r0:r0 + step], sub, terrain, spec.grass_cover), 0, 255)
    del fields
    coarse_c = _Canvas(coarse, x0, y0, tau)

    # The detail patch, aligned to coarse texels.
    detail = None
    detail_c = None
    n_detail = int(round(spec.detail_size_m / tau / 4)) * 4
    if n_detail > 0 and factor > 1:
        dcx, dcy = detail_centre
        i0 = int(np.clip(round((dcx - spec.detail_size_m / 2 - x0) / tau), 0, nx - n_detail))
        j0 = int(np.clip(round((dcy - spec.detail_size_m / 2 - y0) / tau), 0, ny - n_detail))
        dtau = tau / factor
        dx0, dy0 = x0 + i0 * tau, y0 + j0 * tau
        crop = coarse[j0:j0 + n_detail, i0:i0 + n_detail].astype(np.float32)
        nd = n_detail * factor
        up = cv2.resize(crop, (nd, nd), interpolation=cv2.INTER_CUBIC)
        dxs = (dx0 + (np.arange(nd) + 0.5) * dtau).astype(np.float32)
        dys = (dy0 + (np.arange(nd) + 0.5) * dtau).astype(np.float32)
        grain = fractal_noise((nd, nd), dtau, [0.04, 0.02, 0.01], rng, 0.4)
        # Fine detail fades out over the patch's last metre, so its edge never shows as a seam.
        fade_x = _smooth(np.minimum(dxs - dx0, dx0 + nd * dtau - dxs) / 1.0)
        fade_y = _smooth(np.minimum(dys - dy0, dy0 + nd * dtau - dys) / 1.0)
        fade = (fade_y[:, None] * fade_x[None, :]).astype(np.float32)
        up *= (1.0 + 0.10 * grain * fade)[..., None]
        detail = np.clip(up, 0, 255).astype(np.uint8)
        del up, grain
        detail_c = _Canvas(detail, dx0, dy0, dtau)

    for c in (coarse_c, detail_c):
        if c is not None:
            for k, tr in enumerate(tracks):
                _draw_track(c, tr, np.random.default_rng([seed, 0x7AC5, k]))

    # Stones, drawn sharp on the finest map that holds them (both, where one straddles the patch edge).
    area = (nx * tau) * (ny * tau)
    n = int(spec.stone_density_per_m2 * area)
    sx = rng.uniform(x0, x0 + nx * tau, n)
    sy = rng.uniform(y0, y0 + ny * tau, n)
    sr = _stone_radii(rng, n, 0.025, 0.3)
    road = terrain.spec.road
    if road is not None:
        along = compass_to_world_xy(road.azimuth_deg)
        across = np.array([-along[1], along[0]])
        # Road gravel: more, smaller, greyer stones.
        m = int(spec.stone_density_per_m2 * 4 * road.width_m * math.hypot(nx * tau, ny * tau))
        t = rng.uniform(-0.5, 0.5, m) * math.hypot(nx * tau, ny * tau)
        s = rng.uniform(-road.width_m / 2, road.width_m / 2, m)
        gx = road.through_m[0] + t * along[0] + s * across[0]
        gy = road.through_m[1] + t * along[1] + s * across[1]
        sx = np.concatenate([sx, gx])
        sy = np.concatenate([sy, gy])
        sr = np.concatenate([sr, _stone_radii(rng, m, 0.022, 0.08)])
        kinds = np.concatenate([np.zeros(n, np.int8), np.ones(m, np.int8)])
    else:
        kinds = np.zeros(n, np.int8)
    palette = np.array([(118, 126, 134), (150, 156, 162), (96, 108, 122), (165, 168, 170)], np.float32)
    pick = rng.integers(0, 3, kinds.size)
    pick[(kinds == 1) & (rng.random(kinds.size) < 0.5)] = 3
    # Stones are the colour of the local rock, a little of the soil they sit in.
    ci = np.clip(((sy - y0) / tau).astype(int), 0, ny - 1)
    cj = np.clip(((sx - x0) / tau).astype(int), 0, nx - 1)
    stones = _Stones.make(rng, sx, sy, sr, 0.7 * palette[pick] + 0.3 * coarse[ci, cj].astype(np.float32))
    on_detail, on_coarse = [], []
    for i, (x, y, r) in enumerate(zip(sx.tolist(), sy.tolist(), sr.tolist())):
        if detail_c is not None and detail_c.contains(x, y, r * 1.6):
            on_detail.append(i)
            if detail_c.inside(x, y, r * 1.6):
                continue
        on_coarse.append(i)
    if detail_c is not None:
        _draw_stones(detail_c, stones, on_detail, sun_xy)
    _draw_stones(coarse_c, stones, on_coarse, sun_xy)

    if detail_c is not None:
        _detail_only(detail_c, rng, sun_xy, spec)
        nd = detail.shape[0]
        back = cv2.resize(detail, (nd // factor, nd // factor), interpolation=cv2.INTER_AREA)
        j0 = int(round((detail_c.y0 - y0) / tau))
        i0 = int(round((detail_c.x0 - x0) / tau))
        coarse[j0:j0 + back.shape[0], i0:i0 + back.shape[1]] = back
    for mark in marks:
        for c in (coarse_c, detail_c):
            if c is not None and c.contains(mark.x, mark.y, mark.arm_m):
                _draw_mark(c, mark)
    coarse_tex = MipTexture.build(coarse, tau, (x0, y0), border=cv2.BORDER_REFLECT_101)
    detail_tex = None
    if detail is not None:
        detail_tex = MipTexture.build(detail, detail_c.texel_m, (detail_c.x0, detail_c.y0),
                                      max_levels=int(round(math.log2(factor))) + 1)
    return GroundTexture(coarse_tex, detail_tex)


def _detail_only(c: _Canvas, rng: np.random.Generator, sun_xy: np.ndarray, spec: TextureSpec) -> None:
    """Pebbles and grass blades too small for the coarse map; they thin out near the patch edge."""
    h, w = c.image.shape[:2]
    size_x, size_y = w * c.texel_m, h * c.texel_m
    n = int(spec.stone_density_per_m2 * 40 * size_x * size_y)
    px = rng.uniform(c.x0, c.x0 + size_x, n)
    py = rng.uniform(c.y0, c.y0 + size_y, n)
    pr = _stone_radii(rng, n, 0.004, 0.025, 2.0)
    edge = np.minimum.reduce([px - c.x0, c.x0 + size_x - px, py - c.y0, c.y0 + size_y - py])
    keep = np.nonzero(rng.uniform(0, 1, n) < _smooth(edge / 1.0))[0]
    px, py, pr = px[keep], py[keep], pr[keep]
    img = c.image
    ii = np.minimum(((py - c.y0) / c.texel_m).astype(int), h - 1)
    jj = np.minimum(((px - c.x0) / c.texel_m).astype(int), w - 1)
    # Pebbles take the colour of the soil they lie on, lighter or darker.
    under = img[ii, jj].astype(np.float32)
    base = np.clip(under * rng.uniform(0.6, 1.5, (len(px), 1)) + rng.normal(0, 10, (len(px), 3)), 15, 240)
    _draw_stones(c, _Stones.make(rng, px, py, pr, base), range(len(px)), sun_xy)
    # Grass blades where the ground is green: tufts of 3-7 short strokes.
    m = int(60 * size_x * size_y * max(spec.grass_cover, 0.05))
    gx = rng.uniform(c.x0, c.x0 + size_x, m)
    gy = rng.uniform(c.y0, c.y0 + size_y, m)
    ii = np.minimum(((gy - c.y0) / c.texel_m).astype(int), h - 1)
    jj = np.minimum(((gx - c.x0) / c.texel_m).astype(int), w - 1)
    bgr = img[ii, jj].astype(np.float32)
    green = (bgr[:, 1] > bgr[:, 2] + 8) & (bgr[:, 1] > bgr[:, 0] + 20)
    for x, y, col in zip(gx[green].tolist(), gy[green].tolist(), bgr[green]):
        k = int(rng.integers(3, 8))
        ang = rng.uniform(0, 2 * math.pi, k)
        ln = rng.uniform(0.02, 0.07, k)
        off = rng.normal(0, 0.015, (k, 2))
        tint = np.minimum(255.0, col * rng.uniform([0.6, 0.8, 0.6], [1.3, 1.4, 1.3], (k, 3)))
        for a, l_, (ox, oy), t in zip(ang.tolist(), ln.tolist(), off.tolist(), tint.tolist()):
            c.line(x + ox, y + oy, x + ox + l_ * math.cos(a), y + oy + l_ * math.sin(a), 0.004, t)


def _draw_track(c: _Canvas, tr: TrackPath, rng: np.random.Generator) -> None:
    """Compacted bands with cleat marks across them (irregularly spaced, so nothing repeats exactly)."""
    pts = np.asarray(tr.points, float)
    if len(pts) < 2:
        return
    seg = np.diff(pts, axis=0)
    seglen = np.hypot(seg[:, 0], seg[:, 1])
    tang = seg / np.maximum(seglen, 1e-9)[:, None]
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    h, w = c.image.shape[:2]
    lo = pts.min(axis=0) - tr.gauge_m
    hi = pts.max(axis=0) + tr.gauge_m
    if hi[0] < c.x0 or hi[1] < c.y0 or lo[0] > c.x0 + w * c.texel_m or lo[1] > c.y0 + h * c.texel_m:
        return
    band = np.zeros((h, w), np.uint8)
    cleat = np.zeros((h, w), np.uint8)
    bc = _Canvas(band, c.x0, c.y0, c.texel_m)
    cc = _Canvas(cleat, c.x0, c.y0, c.texel_m)
    for side in (-0.5, 0.5):
        offs = np.vstack([normal[:1], (normal[:-1] + normal[1:]) / 2, normal[-1:]]) * side * tr.gauge_m
        line = pts + offs
        poly = np.array([bc.px(x, y) for x, y in line], np.int32).reshape(-1, 1, 2)
        cv2.polylines(band, [poly], False, 255, max(1, int(tr.band_m / c.texel_m)), cv2.LINE_AA, _Canvas.SHIFT)
        # Cleats: short strokes across the band every ~0.17 m, with jitter.
        for (ax, ay), t, n, L in zip(line[:-1], tang, normal, seglen):
            d = float(rng.uniform(0, 0.17))
            while d < L:
                px, py = ax + t[0] * d, ay + t[1] * d
                hb = tr.band_m * 0.45
                cc.line(px - n[0] * hb, py - n[1] * hb, px + n[0] * hb, py + n[1] * hb, 0.045, 255.0)
                d += float(rng.uniform(0.14, 0.2))
    rows = np.nonzero(band.any(axis=1))[0]
    if rows.size == 0:
        return
    r0, r1 = rows[0], rows[-1] + 1
    img = c.image[r0:r1].astype(np.float32)
    b = band[r0:r1].astype(np.float32)[..., None] / 255.0
    k = cleat[r0:r1].astype(np.float32)[..., None] / 255.0 * b
    img = img * (1 - 0.22 * tr.strength * b) + _col("track") * (0.12 * tr.strength * b)
    img = img * (1 - 0.25 * tr.strength * k)
    c.image[r0:r1] = np.clip(img, 0, 255).astype(np.uint8)


def _draw_mark(c: _Canvas, mark: PaintMark) -> None:
    a = mark.arm_m
    white = (235.0, 240.0, 242.0)
    c.line(mark.x - a, mark.y, mark.x + a, mark.y, mark.line_m, white)
    c.line(mark.x, mark.y - a, mark.x, mark.y + a, mark.line_m, white)
    c.ellipse(mark.x, mark.y, mark.line_m * 0.9, mark.line_m * 0.9, 0, (40.0, 40.0, 200.0))
