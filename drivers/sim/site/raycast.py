"""Ray intersections with the scene: the heightfield and the machine's box. Pure numpy, vectorised.

Rays are ``o + t·d`` with `d` not normalised: the renderer uses d = R·(x, y, 1) so that `t` is the
depth along the camera's optical axis.
"""

from __future__ import annotations

import numpy as np

from .terrain import Terrain


def intersect_terrain(terrain: Terrain, o, d: np.ndarray, *, tol_m: float = 2e-5, max_iter: int = 40):
    """(t, hit, hx, hy): the first crossing of each ray with z = h(x, y) and the surface gradient there.

    The terrain lies between two planes parallel to its base plane (`above_plane_m` over it and
    `below_plane_m` under it), which bracket the crossing: the ray is above the surface where it
    meets the upper plane and below it at the lower one. Newton's method on
    f(t) = o_z + t d_z − h(o_xy + t d_xy), started where the ray meets the base plane and falling
    back to bisection whenever a step would leave the bracket, converges in 2–4 steps for survey
    views and never diverges. Rays that never come down to the ground (the sky) get hit = False.
    """
    d = np.asarray(d)
    dt = d.dtype
    o = np.broadcast_to(np.asarray(o, dt), d.shape)
    a, b = terrain.plane_ab
    a, b = dt.type(a), dt.type(b)
    denom = d[:, 2] - a * d[:, 0] - b * d[:, 1]
    base = a * o[:, 0] + b * o[:, 1] - o[:, 2]
    going_down = denom < -1e-9
    safe = np.where(going_down, denom, dt.type(-1.0))
    t_hi = np.maximum((base + dt.type(terrain.above_plane_m)) / safe, 0)
    t_lo = (base - dt.type(terrain.below_plane_m)) / safe
    hit = going_down & (t_lo > 0)
    lo = np.where(hit, t_hi, 0).astype(dt)
    hi = np.where(hit, t_lo, 0).astype(dt)
    t = np.clip(base / safe, lo, hi).astype(dt)
    gx = np.zeros_like(t)
    gy = np.zeros_like(t)
    active = np.nonzero(hit)[0]
    for _ in range(max_iter):
        if active.size == 0:
            break
        ta = t[active]
        ox, oy, oz = o[active, 0], o[active, 1], o[active, 2]
        dx, dy, dz = d[active, 0], d[active, 1], d[active, 2]
        h, hx, hy = terrain.height_and_gradient(ox + ta * dx, oy + ta * dy)
        f = oz + ta * dz - h
        fp = dz - hx * dx - hy * dy
        above = f > 0
        la = np.where(above, ta, lo[active])
        ha = np.where(above, hi[active], ta)
        lo[active] = la
        hi[active] = ha
        done = np.abs(f) < tol_m * np.maximum(1.0, -fp)
        with np.errstate(divide="ignore", invalid="ignore"):
            tn = ta - f / fp
        bad = ~((tn > la) & (tn < ha)) | (fp >= 0) | ~np.isfinite(tn)
        tn = np.where(bad, (la + ha) / 2, tn)
        fin = active[done]
        gx[fin] = hx[done]
        gy[fin] = hy[done]
        t[active] = np.where(done, ta, tn)
        active = active[~done]
    if active.size:  # not converged (should not happen): take the gradient where it stopped
        _, hx, hy = terrain.height_and_gradient(o[active, 0] + t[active] * d[active, 0],
                                                o[active, 1] + t[active] * d[active, 1])
        gx[active], gy[active] = hx, hy
    return t, hit, gx, gy


# Face order of `intersect_box`: the machine's faces by outward normal in the box's frame.
BOX_FACES = ("front", "back", "left", "right", "top", "bottom")


def intersect_box(o, d: np.ndarray, lo, hi):
    """(t_enter, face index into BOX_FACES, hit) of rays with the axis-aligned box [lo, hi].

    The slab method; a ray starting inside the box (never the case for a camera) does not hit.
    """
    d = np.asarray(d)
    dt = d.dtype
    o = np.broadcast_to(np.asarray(o, dt), d.shape)
    lo = np.asarray(lo, dt)
    hi = np.asarray(hi, dt)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = dt.type(1.0) / d
        t1 = (lo - o) * inv
        t2 = (hi - o) * inv
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    tmin = np.minimum(t1, t2)
    tmax = np.maximum(t1, t2)
    axis = np.argmax(tmin, axis=1)
    t_enter = np.take_along_axis(tmin, axis[:, None], axis=1)[:, 0]
    t_exit = tmax.min(axis=1)
    hit = (t_exit >= t_enter) & (t_enter > 0)
    d_axis = np.take_along_axis(d, axis[:, None], axis=1)[:, 0]
    # Entering through the face whose outward normal opposes the ray.
    face = np.where(axis == 0, np.where(d_axis < 0, 0, 1),
                    np.where(axis == 1, np.where(d_axis < 0, 2, 3), np.where(d_axis < 0, 4, 5)))
    return t_enter, face, hit


def box_overlap(o, d: np.ndarray, lo, hi) -> np.ndarray:
    """Length (in t) of each ray's path through the box for t > 0; 0 where it misses (for soft shadows)."""
    d = np.asarray(d)
    dt = d.dtype
    o = np.asarray(o, dt)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = dt.type(1.0) / d
        t1 = (np.asarray(lo, dt) - o) * inv
        t2 = (np.asarray(hi, dt) - o) * inv
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    t_enter = np.maximum(np.minimum(t1, t2).max(axis=1), 0)
    t_exit = np.maximum(t1, t2).min(axis=1)
    return np.maximum(t_exit - t_enter, 0)
