"""The camera's focal length from what the photos say about themselves (EXIF, DJI XMP).

Used when there is no camera file, no calibration in the record and no CAMERA_INFORMATION; the
first source that gives a plausible focal length wins:

1. ``xmp``: DJI's ``drone-dji:CalibratedFocalLength`` and ``CalibratedOpticalCenterX/Y`` (pixels,
   the factory calibration of newer DJI cameras).
2. ``exif_sensor_table``: EXIF FocalLength [mm] / sensor width [mm] × the image's long side [px],
   the sensor width looked up by Make/Model in `SENSOR_WIDTH_MM` (what COLMAP and OpenDroneMap do).
   The long side spans the sensor's width in the usual crops (a 16:9 photo from a 4:3 sensor cuts
   the height, not the width).
3. ``exif_focal_plane``: EXIF FocalLength × FocalPlaneXResolution (pixels per mm of the focal
   plane, at the EXIF image width, rescaled to the photo's real width). Behind the table because
   consumer cameras often write it for a different image size than the one stored.
4. ``exif_35mm``: FocalLengthIn35mmFilm. CIPA DC-008 defines the 35 mm equivalent by the diagonal
   (43.27 mm on a 36 × 24 mm frame), so ``f_px = f35 / 43.27 × d_px`` with ``d_px`` the sensor's
   diagonal in pixels: ``W × sqrt(1 + a²)`` for aspect ``a = H/W`` of the sensor. The sensor's aspect
   is the photo's when the photo is 3:2 or squarer; a wider photo (16:9) is taken as a crop of a 4:3
   sensor (``a = 3/4``), which is what small drone cameras are. For a 3:2 sensor this is exactly
   ``f35 / 36 × W``. Brighton's FC300S (f35 = 20, 4000 × 2250) gives 2,311 px against 2,340 px from
   the lens and sensor: the integer rounding of f35 alone is up to ±2.5 %.

Every value is a prior: bundle adjustment refines it unless the camera is marked known.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..core.exif import PhotoMeta

__all__ = ["FocalEstimate", "SENSOR_WIDTH_MM", "focal_from_photo", "sensor_width_mm"]

SENSOR_WIDTH_MM: dict[str, float] = {
    # DJI 1/2.3" (6.17 × 4.55 mm): Phantom 3, Phantom 4, Mavic Pro, Mavic Air, Mini 2
    "dji fc300s": 6.17, "dji fc300x": 6.17, "dji fc300c": 6.17, "dji fc330": 6.17, "dji fc220": 6.17,
    "dji fc2103": 6.17, "dji fc7303": 6.17,
    # DJI 1" (13.2 × 8.8 mm): Phantom 4 Pro / Advanced, Inspire 2 X4S, Mavic 2 Pro
    "dji fc6310": 13.2, "dji fc6310s": 13.2, "dji fc6510": 13.2, "hasselblad l1d-20c": 13.2,
    # DJI Zenmuse P1 (full frame)
    "dji zenmusep1": 35.9,
    # Sony APS-C and 1" survey payloads
    "sony ilce-6000": 23.5, "sony ilce-5100": 23.5, "sony ilce-6100": 23.5, "sony dsc-rx100m3": 13.2,
    "sony dsc-rx100m4": 13.2, "sony ilce-7rm2": 35.9, "sony ilce-7rm4": 35.7,
    # Parrot and GoPro
    "parrot anafi": 6.17, "parrot bebop 2": 6.17, "gopro hero4 black": 6.17,
}
"""Sensor width [mm] by ``"make model"`` in lower case (the EXIF Make and Model tags)."""

_MIN_F_RATIO, _MAX_F_RATIO = 0.2, 5.0
"""A focal length outside [0.2, 5] × the long side is a broken tag (fisheye to long telephoto)."""


@dataclass(frozen=True)
class FocalEstimate:
    focal_px: float
    cx: float
    cy: float
    source: str
    """"xmp", "exif_sensor_table", "exif_focal_plane" or "exif_35mm"."""
    known: bool
    """True for a calibration (XMP); nominal lens values are refined by bundle adjustment."""
    note: str


def sensor_width_mm(make: str | None, model: str | None) -> float | None:
    """The table's sensor width for this camera (Make and Model as EXIF writes them), or None."""
    mk = " ".join((make or "").lower().split())
    md = " ".join((model or "").lower().split())
    if not md:
        return None
    return SENSOR_WIDTH_MM.get(f"{mk} {md}") or SENSOR_WIDTH_MM.get(md) or next(
        (w for k, w in SENSOR_WIDTH_MM.items() if k.split(" ", 1)[-1] == md), None)


def _plausible(f: float | None, long_side: int) -> bool:
    return f is not None and math.isfinite(f) and _MIN_F_RATIO * long_side <= f <= _MAX_F_RATIO * long_side


def _from_xmp(meta: PhotoMeta, w: int, h: int) -> FocalEstimate | None:
    f = meta.xmp_float("CalibratedFocalLength")
    if not _plausible(f, max(w, h)):
        return None
    cx, cy = meta.xmp_float("CalibratedOpticalCenterX"), meta.xmp_float("CalibratedOpticalCenterY")
    if cx is None or cy is None or not (0 < cx < w and 0 < cy < h):
        cx, cy = w / 2.0, h / 2.0
    return FocalEstimate(f, cx, cy, "xmp", True, f"DJI XMP CalibratedFocalLength {f:.1f} px")


def _from_table(meta: PhotoMeta, w: int, h: int) -> FocalEstimate | None:
    sw = sensor_width_mm(meta.make, meta.model)
    if meta.focal_mm is None or sw is None:
        return None
    f = meta.focal_mm / sw * max(w, h)
    if not _plausible(f, max(w, h)):
        return None
    return FocalEstimate(f, w / 2.0, h / 2.0, "exif_sensor_table", False,
                         f"EXIF FocalLength {meta.focal_mm:g} mm on a {sw:g} mm wide sensor "
                         f"({meta.make} {meta.model}): {f:.0f} px")


def _from_focal_plane(meta: PhotoMeta, w: int, h: int) -> FocalEstimate | None:
    if meta.focal_mm is None or meta.focal_plane_px_per_mm is None:
        return None
    ref_w = meta.exif_width or max(w, h)
    f = meta.focal_mm * meta.focal_plane_px_per_mm * max(w, h) / ref_w
    if not _plausible(f, max(w, h)):
        return None
    return FocalEstimate(f, w / 2.0, h / 2.0, "exif_focal_plane", False,
                         f"EXIF FocalLength {meta.focal_mm:g} mm × FocalPlaneXResolution: {f:.0f} px")


def focal_35mm_px(f35_mm: float, w: int, h: int) -> float:
    """Pixels from a 35 mm-equivalent focal length (CIPA diagonal definition; see the module docstring)."""
    long_side, short_side = max(w, h), min(w, h)
    a = short_side / long_side
    if a < 2.0 / 3.0 - 1e-6:
        a = 0.75  # a 16:9 (or wider) photo: a crop of a 4:3 sensor
    return f35_mm / math.hypot(36.0, 24.0) * long_side * math.sqrt(1.0 + a * a)


def _from_35mm(meta: PhotoMeta, w: int, h: int) -> FocalEstimate | None:
    if meta.focal_35mm is None:
        return None
    f = focal_35mm_px(meta.focal_35mm, w, h)
    if not _plausible(f, max(w, h)):
        return None
    return FocalEstimate(f, w / 2.0, h / 2.0, "exif_35mm", False,
                         f"EXIF FocalLengthIn35mmFilm {meta.focal_35mm:g} mm: {f:.0f} px")


def focal_from_photo(meta: PhotoMeta, width: int, height: int) -> FocalEstimate | None:
    """The best focal length the photo's own metadata gives (the order of the module docstring), or None."""
    for source in (_from_xmp, _from_table, _from_focal_plane, _from_35mm):
        est = source(meta, width, height)
        if est is not None:
            return est
    return None
