"""The photo renderer: a vectorised numpy ray caster, and the cached, parallel rendering of a flight.

Each pixel's ray comes from the distorted camera model (the undistorted ray grid is cached per
camera), meets the heightfield (bracketed Newton, `raycast.intersect_terrain`) and the machine's box
(slab test); the nearest hit wins, so the machine hides the ground behind it. Colours are the
mip-filtered textures at the hit point times Lambertian sunlight, with the machine's soft shadow on
the ground. The machine and its silhouette are sampled 2 x 2 per pixel: marker corners must be
sub-pixel true, and single samples would put every edge on the pixel grid. Then what a camera adds:
vignetting, an exposure that varies a little, sensor noise, JPEG.

A rendered flight is cached on disk under a hash of everything that reaches the pixels, so the
demo and the tests render each flight once per machine.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from slopemap.core.errors import SlopemapError

from .camera import CameraIntrinsics
from .flight import Shot
from .frames import compass_to_world_xy
from .machine import MachinePose, face_textures, machine_faces
from .raycast import BOX_FACES, box_overlap, intersect_box, intersect_terrain
from .scenario import MachineSpec, RenderSpec, canonical_json
from .terrain import Terrain
from .texture import TEXTURE_VERSION, GroundInputs, GroundTexture, MipTexture

log = logging.getLogger(__name__)

RENDER_VERSION = 2
"""Bump when the renderer's output changes: it is part of the cache key."""

FACE_TEXEL_M = 0.002
SKY_BGR = np.array([235.0, 205.0, 170.0], np.float32)


def default_cache_dir() -> Path:
    """``$SLOPEMAP_CACHE_DIR`` or ``$XDG_CACHE_HOME/slopemap/sim`` (``~/.cache/slopemap/sim``)."""
    if os.environ.get("SLOPEMAP_CACHE_DIR"):
        return Path(os.environ["SLOPEMAP_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "slopemap" / "sim"


def sun_direction(spec: RenderSpec) -> np.ndarray:
    """Unit world vector towards the sun."""
    el = math.radians(spec.sun_elevation_deg)
    h = compass_to_world_xy(spec.sun_azimuth_deg) * math.cos(el)
    return np.array([h[0], h[1], math.sin(el)])


@dataclass(frozen=True)
class SceneModel:
    """Everything the renderer draws, apart from the textures."""

    terrain: Terrain
    machine_spec: MachineSpec
    machine_pose: MachinePose
    render: RenderSpec
    seed: int


@dataclass(frozen=True, eq=False)
class RayGrid:
    """Undistorted normalised coordinates of every pixel centre (row-major) and their derivatives.

    The derivatives give sub-pixel rays (supersampling) by a first-order step from the pixel centre,
    exact to ~1e-9 over a quarter pixel, instead of undistorting every sub-sample again.
    """

    x: np.ndarray
    y: np.ndarray
    dx_du: np.ndarray
    dx_dv: np.ndarray
    dy_du: np.ndarray
    dy_dv: np.ndarray

    def at(self, idx: np.ndarray, du: float, dv: float) -> tuple[np.ndarray, np.ndarray]:
        return (self.x[idx] + du * self.dx_du[idx] + dv * self.dx_dv[idx],
                self.y[idx] + du * self.dy_du[idx] + dv * self.dy_dv[idx])


_RAY_CACHE: dict[CameraIntrinsics, RayGrid] = {}


def pixel_rays(intr: CameraIntrinsics) -> RayGrid:
    """The camera's `RayGrid`, computed once per process and camera."""
    grid = _RAY_CACHE.get(intr)
    if grid is None:
        v, u = np.mgrid[0:intr.height, 0:intr.width]
        x, y = intr.pixel_to_normalized(u.ravel().astype(np.float64), v.ravel().astype(np.float64))
        x2, y2 = x.reshape(intr.height, intr.width), y.reshape(intr.height, intr.width)
        dxv, dxu = np.gradient(x2)
        dyv, dyu = np.gradient(y2)
        grid = RayGrid(x, y, *(a.ravel().astype(np.float32) for a in (dxu, dxv, dyu, dyv)))
        if len(_RAY_CACHE) > 4:
            _RAY_CACHE.clear()
        _RAY_CACHE[intr] = grid
    return grid


def rows_times(v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``v @ m`` for (N, 3) rows and a 3 x 3 matrix, element-wise in float32.

    Big-array matmuls with a tiny inner dimension go to BLAS, which on a busy two-core machine
    spends more time spinning threads than multiplying; nine fused multiply-adds do not.
    """
    m = np.asarray(m, np.float32)
    v = np.asarray(v, np.float32)
    out = np.empty((v.shape[0], 3), np.float32)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    for j in range(3):
        out[:, j] = x * m[0, j] + y * m[1, j] + z * m[2, j]
    return out


def rows_dot(v: np.ndarray, w) -> np.ndarray:
    """``v @ w`` for (N, 3) rows and a 3-vector, in float32."""
    w = np.asarray(w, np.float32)
    return v[:, 0] * w[0] + v[:, 1] * w[1] + v[:, 2] * w[2]


class Renderer:
    """Renders photos of one scene for one camera model; build once per process."""

    def __init__(self, scene: SceneModel, intr: CameraIntrinsics, ground: GroundTexture,
                 faces: dict[str, MipTexture]):
        self.scene = scene
        self.intr = intr
        self.ground = ground
        self.face_tex = faces
        self.faces = {f.name: f for f in machine_faces(scene.machine_spec)}
        ms = scene.machine_spec
        self.box_lo = np.array([-ms.length_m / 2, -ms.width_m / 2, 0.0])
        self.box_hi = np.array([ms.length_m / 2, ms.width_m / 2, ms.height_m])
        self.R_m = scene.machine_pose.rotation
        self.t_m = np.asarray(scene.machine_pose.position, float)
        self.sun = sun_direction(scene.render)
        rs = scene.render
        self._shade_norm = rs.ambient + (1 - rs.ambient) * max(0.05, float(self.sun[2]))

    # -- geometry ---------------------------------------------------------------------------------
    def _world_rays(self, shot: Shot, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = np.asarray(shot.rotation, np.float32)
        x = np.asarray(x, np.float32)
        y = np.asarray(y, np.float32)
        d = np.empty((x.shape[0], 3), np.float32)
        for i in range(3):
            d[:, i] = x * r[i, 0] + y * r[i, 1] + r[i, 2]
        return d

    def _box_candidates(self, shot: Shot, xn: np.ndarray, yn: np.ndarray, margin_px: float) -> np.ndarray:
        """Pixels whose ray may meet the machine: inside the box corners' bounding rectangle (normalised)."""
        corners = np.array([[x, y, z] for x in (self.box_lo[0], self.box_hi[0]) for y in (self.box_lo[1], self.box_hi[1])
                            for z in (self.box_lo[2], self.box_hi[2])])
        world = corners @ self.R_m.T + self.t_m
        pc = (world - np.asarray(shot.centre)) @ np.asarray(shot.rotation)
        if (pc[:, 2] < 0.05).any():
            return np.arange(xn.size)
        px, py = pc[:, 0] / pc[:, 2], pc[:, 1] / pc[:, 2]
        m = margin_px / self.intr.fx
        sel = (xn >= px.min() - m) & (xn <= px.max() + m) & (yn >= py.min() - m) & (yn <= py.max() + m)
        return np.nonzero(sel)[0]

    def trace(self, shot: Shot, u, v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(world points (N, 3), what was hit: −1 ground / face index / −2 sky, t) for pixel positions."""
        x, y = self.intr.pixel_to_normalized(np.asarray(u, float).ravel(), np.asarray(v, float).ravel())
        d = (np.stack([x, y, np.ones_like(x)], axis=1) @ np.asarray(shot.rotation).T)
        o = np.asarray(shot.centre, float)
        t_g, hit_g, _, _ = intersect_terrain(self.scene.terrain, o, d, tol_m=1e-7)
        t_g = np.where(hit_g, t_g, np.inf)
        o_m = (o - self.t_m) @ self.R_m
        d_m = d @ self.R_m
        t_b, face, hit_b = intersect_box(o_m, d_m, self.box_lo, self.box_hi)
        box_first = hit_b & (t_b < t_g)
        t = np.where(box_first, t_b, t_g)
        what = np.where(box_first, face, np.where(hit_g, -1, -2))
        return o + t[:, None] * d, what, t

    # -- shading ----------------------------------------------------------------------------------
    def _ground_colour(self, o: np.ndarray, d: np.ndarray, t: np.ndarray, hx: np.ndarray, hy: np.ndarray,
                       pix_angle: float) -> np.ndarray:
        """Albedo × sunlight (with the machine's shadow) at the ground hits of rays o + t·d."""
        px = o[0] + t * d[:, 0]
        py = o[1] + t * d[:, 1]
        inv = 1.0 / np.sqrt(hx * hx + hy * hy + 1.0)
        dn = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
        cos_i = np.abs(-hx * d[:, 0] - hy * d[:, 1] + d[:, 2]) * inv / dn
        foot = t * dn * pix_angle / np.sqrt(np.maximum(cos_i, 0.1))
        albedo = self.ground.sample(px, py, foot)
        sx, sy, sz = (np.float32(v) for v in self.sun)
        lam = np.maximum((-hx * sx - hy * sy + sz) * inv, 0.0)
        shadow = self._shadow(px, py, o[2] + t * d[:, 2])
        if shadow is not None:
            lam *= 1.0 - shadow
        rs = self.scene.render
        return albedo * ((rs.ambient + (1 - rs.ambient) * lam) / self._shade_norm)[:, None]

    def _shadow(self, px: np.ndarray, py: np.ndarray, pz: np.ndarray) -> np.ndarray | None:
        """The machine's shadow on ground points (0 lit … 1 dark), soft over ~5 cm of penumbra.

        Only points inside the bounding rectangle of the box's shadow (its corners slid along the
        sun's rays down to the ground under the machine, with margin for the slope) are tested.
        """
        corners = np.array([[x, y, z] for x in (self.box_lo[0], self.box_hi[0])
                            for y in (self.box_lo[1], self.box_hi[1]) for z in (self.box_lo[2], self.box_hi[2])])
        cw = corners @ self.R_m.T + self.t_m
        s = self.sun
        drop = (cw[:, 2] - self.t_m[2] + 1.0) / max(s[2], 0.05)  # a metre lower than the base, for the slope
        shadow_xy = np.concatenate([cw[:, :2], cw[:, :2] - drop[:, None] * s[:2]])
        (x0, y0), (x1, y1) = shadow_xy.min(axis=0) - 0.1, shadow_xy.max(axis=0) + 0.1
        near = np.nonzero((px > x0) & (px < x1) & (py > y0) & (py < y1))[0]
        if near.size == 0:
            return None
        out = np.zeros(px.shape[0], np.float32)
        q = np.stack([px[near], py[near], pz[near]], axis=1).astype(np.float32)
        q = rows_times(q - self.t_m, self.R_m)
        s_m = (self.sun @ self.R_m).astype(np.float32)
        overlap = box_overlap(q, np.broadcast_to(s_m, q.shape), self.box_lo - 1e-4, self.box_hi)
        u = np.clip(overlap / 0.05, 0, 1)
        out[near] = u * u * (3 - 2 * u)
        return out

    def _face_colour(self, o_m: np.ndarray, d_m: np.ndarray, t: np.ndarray, face: np.ndarray,
                     pix_angle: float) -> np.ndarray:
        out = np.empty((t.shape[0], 3), np.float32)
        rs = self.scene.render
        dn = np.linalg.norm(d_m, axis=1)
        for k, name in enumerate(BOX_FACES):
            idx = np.nonzero(face == k)[0]
            if idx.size == 0:
                continue
            if name == "bottom":
                out[idx] = 20.0
                continue
            f = self.faces[name]
            p = o_m[idx] + t[idx, None] * d_m[idx]
            rel = p - np.asarray(f.origin)
            uu = rows_dot(rel, f.u_dir)
            vv = rows_dot(rel, f.v_dir)
            n_m = f.normal
            cos_i = np.abs(rows_dot(d_m[idx], n_m)) / dn[idx]
            foot = t[idx] * dn[idx] * pix_angle / np.sqrt(np.maximum(cos_i, 0.1))
            albedo = self.face_tex[name].sample(uu.astype(np.float32), vv.astype(np.float32), foot)
            lam = max(float((self.R_m @ n_m) @ self.sun), 0.0)
            out[idx] = albedo * ((rs.ambient + (1 - rs.ambient) * lam) / self._shade_norm)
        return out

    # -- the photo --------------------------------------------------------------------------------
    def render_linear(self, shot: Shot) -> np.ndarray:
        """The noiseless image (H, W, 3) float32 BGR, before the camera's effects."""
        intr = self.intr
        grid = pixel_rays(intr)
        xn, yn = grid.x, grid.y
        o = np.asarray(shot.centre, np.float32)
        d = self._world_rays(shot, xn, yn)
        n_pix = xn.size
        pix = 1.0 / intr.fx
        col = np.empty((n_pix, 3), np.float32)
        t_g, hit_g, hx, hy = intersect_terrain(self.scene.terrain, o, d)
        t_g = np.where(hit_g, t_g, np.inf).astype(np.float32)
        g = np.nonzero(hit_g)[0]
        col[g] = self._ground_colour(o, d[g], t_g[g], hx[g], hy[g], pix)
        sky = np.nonzero(~hit_g)[0]
        col[sky] = SKY_BGR

        cand = self._box_candidates(shot, xn, yn, 3.0)
        if cand.size:
            o_m = ((o - self.t_m) @ self.R_m).astype(np.float32)
            R_m = self.R_m.astype(np.float32)
            d_m = rows_times(d[cand], R_m)
            t_b, face, hit_b = intersect_box(o_m, d_m, self.box_lo, self.box_hi)
            first = hit_b & (t_b < t_g[cand])
            idx = np.nonzero(first)[0]
            if idx.size:
                col[cand[idx]] = self._face_colour(np.broadcast_to(o_m, (idx.size, 3)), d_m[idx], t_b[idx],
                                                   face[idx], pix)
            if self.scene.render.supersample > 1 and idx.size:
                self._supersample(shot, col, cand, first, t_g, o, o_m)
        return col.reshape(intr.height, intr.width, 3)

    def _supersample(self, shot: Shot, col: np.ndarray, cand: np.ndarray, first: np.ndarray, t_g: np.ndarray,
                     o: np.ndarray, o_m: np.ndarray) -> None:
        """Re-render the machine and a one-pixel ring around it with 2 x 2 samples per pixel."""
        intr = self.intr
        mask = np.zeros(intr.height * intr.width, np.uint8)
        mask[cand[first]] = 1
        mask = cv2.dilate(mask.reshape(intr.height, intr.width), np.ones((3, 3), np.uint8)).ravel()
        sel = np.nonzero(mask)[0]
        offs = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))
        acc = np.zeros((sel.size, 3), np.float32)
        pix = 0.5 / intr.fx
        R_m = self.R_m.astype(np.float32)
        grid = pixel_rays(intr)
        for du, dv in offs:
            x, y = grid.at(sel, du, dv)
            d = self._world_rays(shot, x, y)
            d_m = rows_times(d, R_m)
            t_b, face, hit_b = intersect_box(o_m, d_m, self.box_lo, self.box_hi)
            # The parent pixel's ground depth decides occlusion: it differs by a fraction of a pixel.
            first = hit_b & (t_b < t_g[sel])
            c = np.empty((sel.size, 3), np.float32)
            bi = np.nonzero(first)[0]
            if bi.size:
                c[bi] = self._face_colour(np.broadcast_to(o_m, (bi.size, 3)), d_m[bi], t_b[bi], face[bi], pix)
            gi = np.nonzero(~first)[0]
            if gi.size:
                tg, hg, ghx, ghy = intersect_terrain(self.scene.terrain, o, d[gi])
                c[gi] = SKY_BGR
                gh = gi[hg]
                if gh.size:
                    c[gh] = self._ground_colour(o, d[gh], tg[hg], ghx[hg], ghy[hg], pix)
            acc += c
        col[sel] = acc / len(offs)

    def render(self, shot: Shot) -> np.ndarray:
        """The photo as the camera records it: (H, W, 3) uint8 BGR."""
        img = self.render_linear(shot)
        return apply_camera_effects(img, self.scene.render, rng=np.random.default_rng([self.scene.seed, 0xC4A3,
                                                                                        shot.index]))


def apply_camera_effects(img: np.ndarray, spec: RenderSpec, rng: np.random.Generator) -> np.ndarray:
    """Vignetting, a per-photo exposure, sensor noise (shot + read), 8 bits."""
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    gain = 1.0 + spec.exposure_jitter * float(np.clip(rng.normal(), -2.5, 2.5))
    vig = (1.0 - spec.vignetting * r2 * (0.7 + 0.3 * r2)) * gain
    out = img * vig[..., None]
    if spec.noise_sigma > 0:
        sigma = spec.noise_sigma * np.sqrt(0.3 + 0.7 * np.clip(out, 0, 255) / 128.0)
        out = out + rng.standard_normal(out.shape, dtype=np.float32) * sigma
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return buf.tobytes()


# -- the cached, parallel flight -------------------------------------------------------------------

def texture_key(scene: SceneModel, ground: GroundInputs) -> str:
    """Hash of what the textures depend on."""
    d = {"v": TEXTURE_VERSION, "terrain": asdict(scene.terrain.spec), "ground": asdict(ground),
         "machine": asdict(scene.machine_spec), "seed": scene.seed, "face_texel": FACE_TEXEL_M}
    return hashlib.sha256(canonical_json(d).encode()).hexdigest()


def flight_key(scene: SceneModel, tex_key: str, intr: CameraIntrinsics, shots: Sequence[Shot]) -> str:
    """Hash of everything that reaches a flight's pixels."""
    d = {"v": RENDER_VERSION, "texture": tex_key, "render": asdict(scene.render), "intr": asdict(intr),
         "machine_pose": asdict(scene.machine_pose),
         "shots": [[s.name, s.index, [round(float(v), 9) for v in np.ravel(s.centre)],
                    [round(float(v), 12) for v in np.ravel(s.rotation)]] for s in shots]}
    return hashlib.sha256(canonical_json(d).encode()).hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_textures(folder: Path, ground: GroundTexture, faces: dict[str, MipTexture]) -> None:
    """Write textures as .npy files (memory-mapped by the render workers) and a manifest, last."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = {"ground": ground.meta(), "faces": {}}
    for name, arr in ground.arrays().items():
        _save_npy(folder / f"ground_{name}.npy", arr)
    for fname, tex in faces.items():
        meta["faces"][fname] = {"texel_m": tex.texel_m, "levels": len(tex.levels)}
        for k, arr in enumerate(tex.levels):
            _save_npy(folder / f"face_{fname}{k}.npy", arr)
    _atomic_write(folder / "textures.json", json.dumps(meta, indent=1).encode())


def _save_npy(path: Path, arr: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp.npy")
    np.save(tmp, np.ascontiguousarray(arr))
    os.replace(tmp, path)


def load_textures(folder: Path) -> tuple[GroundTexture, dict[str, MipTexture]] | None:
    meta_path = folder / "textures.json"
    if not meta_path.is_file():
        return None
    meta = json.loads(meta_path.read_text())

    class _Lazy(dict):
        def __missing__(self, k):
            return np.load(folder / f"ground_{k}.npy", mmap_mode="r")

    ground = GroundTexture.from_arrays(meta["ground"], _Lazy())
    faces = {}
    for fname, fm in meta["faces"].items():
        faces[fname] = MipTexture([np.load(folder / f"face_{fname}{k}.npy") for k in range(fm["levels"])],
                                  fm["texel_m"])
    return ground, faces


def ensure_textures(scene: SceneModel, ground_inputs: GroundInputs, cache: Path) -> tuple[Path, float]:
    """The cache folder holding this scene's textures, made first if missing; (folder, seconds spent)."""
    from .texture import generate_ground

    tdir = cache / f"texture-{texture_key(scene, ground_inputs)[:20]}"
    if load_textures(tdir) is not None:
        return tdir, 0.0
    t0 = time.perf_counter()
    ground = generate_ground(scene.terrain, ground_inputs)
    faces = face_textures(scene.machine_spec, FACE_TEXEL_M, scene.seed)
    save_textures(tdir, ground, faces)
    seconds = time.perf_counter() - t0
    log.info("textures made in %.1f s: %s", seconds, tdir)
    return tdir, seconds


@dataclass(frozen=True)
class RenderJob:
    """What a worker process needs to build its renderer (pickled into a file for it)."""

    scene: SceneModel
    intr: CameraIntrinsics
    texture_dir: str
    out_dir: str
    jpeg_quality: int
    shots: tuple[Shot, ...]


class RenderError(SlopemapError):
    """A render worker failed; the message carries its error output."""


def renderer_for(job: RenderJob) -> Renderer:
    loaded = load_textures(Path(job.texture_dir))
    if loaded is None:
        raise RenderError(f"textures missing from the cache: {job.texture_dir}")
    return Renderer(job.scene, job.intr, *loaded)


def render_to_file(renderer: Renderer, job: RenderJob, shot: Shot) -> tuple[float, float, int]:
    """Render one photo into the job's folder (atomically); (wall seconds, CPU seconds, bytes)."""
    t0, c0 = time.perf_counter(), time.process_time()
    data = encode_jpeg(renderer.render(shot), job.jpeg_quality)
    _atomic_write(Path(job.out_dir) / shot.name, data)
    return time.perf_counter() - t0, time.process_time() - c0, len(data)


RENDER_MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(2**40), "MALLOC_TOP_PAD_": str(2**29)}
"""glibc for the render workers: every array from the heap, freed memory kept for the next one.

A photo's ray caster allocates and frees hundreds of pixel-sized temporaries (48 MB each at 12 MP);
by default each is a fresh mmap whose pages the kernel zeroes on first touch and unmaps again:
a 4000 x 3000 photo took 21 s, 9 s of it in the kernel, and 11 s with this (the same pixels)."""


def _run_workers(job: RenderJob, workers: int, on_done: Callable[[str, float, float], None]) -> None:
    """Render `job.shots` in `workers` child processes (``python -m …site._worker``), interleaved.

    Plain child processes rather than a multiprocessing pool: a spawned pool re-imports the caller's
    main script (which breaks any script without a ``__main__`` guard) and a forked one can deadlock a
    caller that has threads running. Each child reports ``name<TAB>wall s<TAB>CPU s`` per photo on stdout.
    """
    import pickle
    import subprocess
    import sys
    import threading

    folder = Path(job.out_dir)
    jobfile = folder / f".job-{os.getpid()}-{threading.get_ident()}.pkl"
    _atomic_write(jobfile, pickle.dumps(job))
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1", **RENDER_MALLOC_ENV)
    logs = [tempfile.TemporaryFile(mode="w+") for _ in range(workers)]
    procs = [subprocess.Popen([sys.executable, "-m", "slopemap.drivers.sim.site._worker", str(jobfile), str(k),
                               str(workers)], stdout=subprocess.PIPE, stderr=log_, text=True, env=env)
             for k, log_ in enumerate(logs)]
    errors: list[str] = []
    lock = threading.Lock()

    def pump(p: subprocess.Popen) -> None:
        assert p.stdout is not None
        for line in p.stdout:
            name, wall, cpu = (line.strip().split("\t") + ["0", "0"])[:3]
            if name:
                with lock:
                    on_done(name, float(wall), float(cpu))

    threads = [threading.Thread(target=pump, args=(p,), daemon=True) for p in procs]
    for th in threads:
        th.start()
    try:
        for p, th, log_ in zip(procs, threads, logs):
            p.wait()
            th.join()
            if p.returncode != 0:
                log_.seek(0)
                errors.append(log_.read().strip()[-4000:] or f"exit status {p.returncode}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for log_ in logs:
            log_.close()
        jobfile.unlink(missing_ok=True)
    if errors:
        raise RenderError("render worker failed:\n" + "\n---\n".join(errors))


@dataclass(frozen=True)
class RenderReport:
    folder: Path
    rendered: int
    reused: int
    seconds: float
    seconds_per_photo: float
    """Mean wall time one worker spent per rendered photo (0 when all were cached)."""
    texture_seconds: float
    cpu_seconds_per_photo: float = 0.0
    """Mean CPU time per rendered photo (what it costs on one core, whatever else the machine runs)."""


def render_flight(scene: SceneModel, intr: CameraIntrinsics, shots: Sequence[Shot], *, ground: GroundInputs,
                  cache_dir: Path | None = None, workers: int = 2,
                  progress: Callable[[int, int, str], None] | None = None) -> RenderReport:
    """Render (or reuse) every photo of a flight into the cache; photos are ``folder/<shot.name>``.

    Workers are separate processes, each single-threaded; textures are made once, saved, and
    memory-mapped by every worker. A photo is written atomically, so an interrupted render resumes.
    """
    t_start = time.perf_counter()
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    tdir, tex_seconds = ensure_textures(scene, ground, cache)
    tkey = tdir.name.removeprefix("texture-")
    fkey = flight_key(scene, tkey, intr, shots)
    folder = cache / f"flight-{fkey[:20]}"
    folder.mkdir(parents=True, exist_ok=True)
    todo = tuple(s for s in shots if not (folder / s.name).is_file())
    reused = len(shots) - len(todo)
    done = reused
    if progress:
        progress(done, len(shots), "")
    times: list[float] = []
    cpu: list[float] = []
    job = RenderJob(scene, intr, str(tdir), str(folder), scene.render.jpeg_quality, todo)

    def on_done(name: str, sec: float, cpu_sec: float) -> None:
        nonlocal done
        times.append(sec)
        cpu.append(cpu_sec)
        done += 1
        if progress:
            progress(done, len(shots), name)

    if todo and (workers <= 1 or len(todo) == 1):
        renderer = renderer_for(job)
        for s in todo:
            wall, cpu_sec, _ = render_to_file(renderer, job, s)
            on_done(s.name, wall, cpu_sec)
    elif todo:
        _run_workers(job, min(workers, len(todo)), on_done)
    manifest = {"key": fkey, "photos": [s.name for s in shots], "texture": tdir.name}
    _atomic_write(folder / "manifest.json", json.dumps(manifest, indent=1).encode())
    return RenderReport(folder, len(todo), reused, time.perf_counter() - t_start,
                        float(np.mean(times)) if times else 0.0, tex_seconds, float(np.mean(cpu)) if cpu else 0.0)
