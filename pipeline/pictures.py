"""The pictures of a map: the coloured cloud seen from above, slope and traversability, north up.

OpenCV is imported by the functions that draw: the daemon reads reports (`report`) and has no use for it.
"""

from __future__ import annotations

import math

import numpy as np

from . import terrain as T

__all__ = ["DOD_STOPS", "MACHINE_RGB", "SLOPE_STOPS", "TRAV_COLOURS", "colourise", "dod_picture", "dod_scale_m", "draw_machine", "pictures", "png_bytes",
           "render_map_picture", "upscale"]


SLOPE_STOPS = [(0.0, (46, 125, 50)), (0.5, (139, 195, 74)), (0.75, (255, 235, 59)), (1.0, (244, 67, 54)),
               (1.5, (120, 20, 20))]
"""Slope colours at fractions of the climb limit (`colourise`'s `vmax`); steeper than the last is its colour."""
TRAV_COLOURS = {T.UNKNOWN: (200, 200, 200), T.TRAVERSABLE: (76, 175, 80), T.CAUTION: (255, 167, 38),
                T.TOO_STEEP: (229, 57, 53)}
MACHINE_RGB = (30, 30, 220)
"""The colour `draw_machine` outlines the markers in (the report's key names it)."""


def colourise(values: np.ndarray, vmax: float, stops=SLOPE_STOPS, nan_rgb=(220, 220, 220)) -> np.ndarray:
    v = np.asarray(values, dtype=float) / max(vmax, 1e-9)
    xs = np.array([s[0] for s in stops])
    cs = np.array([s[1] for s in stops], dtype=float)
    out = np.empty(v.shape + (3,), dtype=np.uint8)
    for k in range(3):
        out[..., k] = np.clip(np.interp(np.nan_to_num(v, nan=0.0), xs, cs[:, k]), 0, 255)
    out[~np.isfinite(v)] = nan_rgb
    return out


def upscale(img: np.ndarray, max_px: int) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    f = max(1, int(max_px // max(h, w)))
    if f > 1:
        img = cv2.resize(img, (w * f, h * f), interpolation=cv2.INTER_NEAREST)
    return img


def render_map_picture(xyz: np.ndarray, rgb: np.ndarray, max_px: int = 1200, bounds=None) -> tuple[np.ndarray, dict]:
    """Orthographic top view of the coloured cloud, north up: the highest point wins each pixel."""
    import cv2

    if bounds is None:
        x_min, x_max = float(xyz[:, 0].min()), float(xyz[:, 0].max())
        y_min, y_max = float(xyz[:, 1].min()), float(xyz[:, 1].max())
    else:
        x_min, x_max, y_min, y_max = bounds
    span = max(x_max - x_min, y_max - y_min, 1e-6)
    px = span / max_px
    rows = max(1, int(math.ceil((y_max - y_min) / px)))
    cols = max(1, int(math.ceil((x_max - x_min) / px)))
    r = np.clip(((y_max - xyz[:, 1]) / px).astype(int), 0, rows - 1)
    c = np.clip(((xyz[:, 0] - x_min) / px).astype(int), 0, cols - 1)
    order = np.argsort(xyz[:, 2])
    img = np.zeros((rows, cols, 3), dtype=np.uint8)
    have = np.zeros((rows, cols), dtype=np.uint8)
    img[r[order], c[order]] = rgb[order]
    have[r[order], c[order]] = 255
    # Sparse clouds leave holes between points: fill them from the neighbours, a few pixels at most.
    for _ in range(4):
        if have.all():
            break
        grown = cv2.dilate(img, np.ones((3, 3), np.uint8))
        grown_have = cv2.dilate(have, np.ones((3, 3), np.uint8))
        hole = (have == 0) & (grown_have > 0)
        img[hole] = grown[hole]
        have[hole] = 255
    img[have == 0] = (235, 235, 235)
    return img, {"metres_per_pixel": px, "x_min": x_min, "y_max": y_max}


def draw_machine(img: np.ndarray, corners_w_xy: np.ndarray, x_min: float, y_max: float, px: float) -> np.ndarray:
    import cv2

    out = img.copy()
    for quad in corners_w_xy:
        pts = np.column_stack([(quad[:, 0] - x_min) / px, (y_max - quad[:, 1]) / px]).astype(np.int32)
        cv2.polylines(out, [pts.reshape(-1, 1, 2)], True, MACHINE_RGB, max(1, img.shape[0] // 300))
    return out


def png_bytes(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()



def pictures(terrain, marker_quads_w: np.ndarray, max_px: int) -> dict[str, np.ndarray]:
    """The map (machine drawn on it), slope and traversability pictures, north up."""
    mp, minfo = render_map_picture(terrain.xyz, terrain.rgb, max_px, terrain.bounds)
    if len(marker_quads_w):
        mp = draw_machine(mp, marker_quads_w[:, :, :2], minfo["x_min"], minfo["y_max"], minfo["metres_per_pixel"])
    slope_img = upscale(colourise(terrain.slope.slope_deg, terrain.climb_limit_deg), max_px)
    trav_img = np.zeros(terrain.traversability.shape + (3,), np.uint8)
    for k, c in TRAV_COLOURS.items():
        trav_img[terrain.traversability == k] = c
    return {"map": mp, "slope": slope_img, "traversability": upscale(trav_img, max_px)}


DOD_STOPS = [(-1.0, (178, 24, 43)), (-0.5, (239, 138, 98)), (0.0, (247, 247, 247)), (0.5, (103, 169, 207)),
             (1.0, (33, 102, 172))]
"""The change picture's diverging colours at fractions of its scale (`dod_scale_m`): red where the ground
went down (cut, dug, eroded), blue where it went up (fill, dumped, deposited), white unchanged: the
usual convention of DEM-of-difference maps in geomorphology (erosion red, deposition blue)."""
DOD_NO_DATA_RGB = (200, 200, 200)
DOD_BELOW_THRESHOLD_FADE = 0.75
"""Cells whose change is under their detection threshold are drawn this much closer to white: the
picture shows the measured difference everywhere, and the changes that count stand out."""


def dod_scale_m(dod: np.ndarray) -> float:
    """The picture's full scale [m]: the 99th percentile of |Δh| rounded up to 1, 2 or 5 × 10^k, 0.2 m at least."""
    v = np.abs(dod[np.isfinite(dod)])
    top = max(float(np.percentile(v, 99)) if v.size else 0.0, 0.2)
    k = 10 ** math.floor(math.log10(top))
    return float(next(m * k for m in (1, 2, 5, 10) if m * k >= top - 1e-12))


def dod_picture(dod: np.ndarray, changed: np.ndarray, scale_m: float, max_px: int) -> np.ndarray:
    """The DEM of difference as a north-up picture (`DOD_STOPS` over ±`scale_m`), grey where not compared."""
    xs = np.array([f for f, _ in DOD_STOPS])
    cs = np.array([c for _, c in DOD_STOPS], float)
    v = np.clip(np.nan_to_num(dod / scale_m), -1, 1)
    img = np.stack([np.interp(v, xs, cs[:, k]) for k in range(3)], axis=-1)
    fade = ~np.asarray(changed, bool) & np.isfinite(dod)
    img[fade] = img[fade] + DOD_BELOW_THRESHOLD_FADE * (255 - img[fade])
    img = np.clip(img, 0, 255).astype(np.uint8)
    img[~np.isfinite(dod)] = DOD_NO_DATA_RGB
    return upscale(img, max_px)
