"""products.mcap: the processed map as a Foxglove scene, beside the other products.

One MCAP file that Foxglove's 3D panel opens as it is (well-known ``foxglove.*`` protobuf schemas, each
channel carrying its FileDescriptorSet): the corrected cloud (`/map/cloud`), the DEM and the slope as
grids (`/map/dem`, `/map/slope`), the machine box, the markers and the cameras' frusta as scene entities
(`/map/scene`), the transform tree (`/tf`: world → machine, world → camera_<photo>) and each registered
photo as a small JPEG (`/camera_<photo>/image`, at most THUMBNAIL_PX on its long side) with its
calibration scaled to that thumbnail (`/camera_<photo>/calibration`), so Foxglove's image panel shows
the photo with the map projected into it. Every message is stamped with one time (the first photo's,
else 0): the map is one static picture of the site.

The machine box spans the markers' 3D extent in {R}, down to the ground: the layout's ``ground_z_m``
where it gives one, else the ground the map itself shows around the machine (the median height in {R}
of the cloud's points in a ring around the markers' footprint, `GROUND_RING_M`).

Frames are taken as given — the corrected pycolmap model's poses in {W}, the correction's M ({R} → {W})
— so nothing here depends on which way {W}'s x axis points; only `_grid_origin` knows the DEM's layout.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import atomic, rotations, schemas
from .dense import opencv_intrinsics

__all__ = ["SCENE_TOPICS", "camera_frame", "write_scene"]

WORLD, MACHINE = "world", "machine"
SCENE_TOPICS = {"cloud": "/map/cloud", "dem": "/map/dem", "slope": "/map/slope", "scene": "/map/scene",
                "tf": "/tf"}
FRUSTUM_M = 1.0
"""Depth of the drawn camera frusta [m]: visible from a survey height, small beside the map."""
THUMBNAIL_PX = 640
THUMBNAIL_THREADS = max(1, min(4, os.cpu_count() or 1))
"""Long side of the photos in products.mcap [px]: enough to see the site in the image panel (about 80 kB
each at JPEG quality 85: 1.3 MB for the tiny site's 16 photos)."""
GROUND_RING_M = (0.4, 3.0)
"""Inner and outer margin around the markers' footprint of the ground ring the box reaches down to
(the correction's ground check uses the same, `confs` ``ground_ring_m``)."""


@dataclass(frozen=True)
class _Camera:
    frame: str
    name: str
    quaternion: tuple[float, float, float, float]
    """(w, x, y, z) of the camera frame (COLMAP's: x right, y down, z forward, Foxglove's too) in {W}."""
    centre: np.ndarray
    K: np.ndarray | None
    D: np.ndarray | None
    width: int
    height: int


def camera_frame(image_name: str) -> str:
    """The frame of one photo: ``camera_`` and its name with anything but letters, digits and _ as _."""
    return "camera_" + re.sub(r"[^A-Za-z0-9_]", "_", Path(image_name).stem)


def _grid_origin(dem) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Pose (translation, quaternion w x y z) in {W} of the grid's origin corner, for the DEM's rows
    written south to north (`np.flipud`: foxglove.Grid's rows run along the pose's +y, its columns
    along +x, and its frame must be right-handed).

    The Dem is east-north-up (row 0 the north edge at y_max, column 0 the west edge at x_min): flipped,
    the first row is the south edge, so the origin is the south-west corner (x_min, y_max − rows·cell)
    and the grid's axes are {W}'s, with no turn."""
    return (dem.x_min, dem.y_max - dem.shape[0] * dem.cell_m, 0.0), (1.0, 0.0, 0.0, 0.0)


def _quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix: the one conversion the transform trees share (`core.rotations`)."""
    return rotations.matrix_to_quaternion(R)


def _cameras(rec) -> list[_Camera]:
    """Every registered photo's frame, pose in {W} and calibration (None for a lens model that has no
    OpenCV equivalent)."""
    out = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        R_w_c = np.asarray(pose.rotation.matrix()).T
        cam = rec.cameras[image.camera_id]
        cal = opencv_intrinsics(cam.model.name, cam.params, 1.0)
        K, D = (None, None) if cal is None else (cal[0], np.concatenate([cal[1], [0.0]]))
        out.append(_Camera(camera_frame(image.name), image.name, _quaternion(R_w_c),
                           np.asarray(image.projection_center(), float), K, D, int(cam.width), int(cam.height)))
    return out


def thumbnail(path: Path, width: int, height: int, max_px: int = THUMBNAIL_PX) -> tuple[bytes, int, int] | None:
    """(JPEG bytes, width, height) of the photo at `path` reduced to at most `max_px` on its long side, or
    None when it cannot be read or is not the `width` × `height` the model knows. EXIF orientation is
    ignored, as COLMAP ignores it: the pixels must be the ones the calibration describes."""
    import cv2

    s = min(1.0, max_px / max(width, height))
    # Decode at 1/2, 1/4 or 1/8 where that still leaves max_px (JPEG scales in the DCT): a 4000 × 2250
    # DJI photo decodes at 1/4 in 140 ms against 420 ms in full.
    reduced = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))
    reduce, flag = next(((f, fl) for f, fl in reduced if max(width, height) / f >= max_px), (1, cv2.IMREAD_COLOR))
    img = cv2.imread(str(path), flag | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None or abs(img.shape[1] * reduce - width) > reduce or abs(img.shape[0] * reduce - height) > reduce:
        return None
    tw, th = max(1, round(width * s)), max(1, round(height * s))
    img = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA) if (tw, th) != img.shape[1::-1] else img
    ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return (jpeg.tobytes(), tw, th) if ok else None


def scaled_calibration(c: _Camera, tw: int, th: int) -> tuple[np.ndarray, np.ndarray]:
    """(K, D) of camera `c` for its photo resized to `tw` × `th` (OpenCV's pixel centres at integers:
    a COLMAP coordinate u scales as u·tw/width, so cx' = (cx + 0.5)·tw/width − 0.5)."""
    sx, sy = tw / c.width, th / c.height
    K = np.array(c.K, float)
    K[0, 0], K[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return K, c.D


def _transforms(M: np.ndarray | None, cameras: list[_Camera]) -> list:
    tfs = [] if M is None else [(WORLD, MACHINE, _quaternion(M[:3, :3]), M[:3, 3])]
    return tfs + [(WORLD, c.frame, c.quaternion, c.centre) for c in cameras]


def write_scene(path: Path, flight, rec, terrain, marker_quads_w: np.ndarray, method: str = "markers",
                M: np.ndarray | None = None) -> dict:
    """Write products.mcap; returns what it holds (topics, counts) for the report.

    `M`: the correction's {R} → {W} (`CorrectionResult.M`); None on a map without the machine (GPS-only)."""
    from mcap.writer import CompressionType, Writer

    M = None if M is None or method != "markers" or flight.layout is None else np.asarray(M, float)
    cameras = _cameras(rec)
    t = next((im.time_ns for im in flight.images if im.time_ns), 0) or 0
    with atomic.atomic_path(path) as tmp, open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="slopemap")
        ids: dict[str, int] = {}

        def put(spec: schemas.ChannelSpec, data: bytes) -> None:
            if spec.topic not in ids:
                sid = w.register_schema(spec.schema_name, spec.schema_encoding, spec.schema_data)
                ids[spec.topic] = w.register_channel(spec.topic, spec.message_encoding, sid)
            w.add_message(ids[spec.topic], log_time=t, data=data, publish_time=t)

        put(schemas.foxglove_channel(SCENE_TOPICS["tf"], "FrameTransforms"),
            schemas.frame_transforms_message(t, _transforms(M, cameras)))
        put(schemas.foxglove_channel(SCENE_TOPICS["cloud"], "PointCloud"),
            schemas.point_cloud_message(t, WORLD, terrain.xyz, terrain.rgb))
        _put_grids(put, t, terrain)
        layout = flight.layout if M is not None else None
        box_ground = _box_ground(layout, M, terrain.xyz)
        put(schemas.foxglove_channel(SCENE_TOPICS["scene"], "SceneUpdate"),
            _scene_update(t, layout, box_ground, marker_quads_w, cameras))
        images = _put_photos(put, t, cameras, Path(flight.images_dir or "."))
        w.finish()
    return {"file": Path(path).name, "topics": sorted(ids), "points": int(len(terrain.xyz)),
            "cameras": len(cameras), "calibrations": sum(c.K is not None for c in cameras), "images": images,
            "machine": M is not None, "machine_ground": box_ground}


def _put_photos(put, t: int, cameras: list[_Camera], images_dir: Path) -> int:
    """Each calibrated camera's thumbnail (`thumbnail`) on its frame and its calibration scaled to it; a
    photo that cannot be read keeps its full-size calibration alone. Returns the images written."""
    from concurrent.futures import ThreadPoolExecutor

    calibrated = [c for c in cameras if c.K is not None]
    # Decoding is most of it (a 12 MP photo: ~35 ms at quarter scale) and releases the GIL: all cores.
    with ThreadPoolExecutor(THUMBNAIL_THREADS) as pool:
        thumbs = list(pool.map(lambda c: thumbnail(images_dir / c.name, c.width, c.height), calibrated))
    n = 0
    for c, thumb in zip(calibrated, thumbs):
        if thumb is None:
            K, D, w, h = c.K, c.D, c.width, c.height
        else:
            jpeg, w, h = thumb
            K, D = scaled_calibration(c, w, h)
            put(schemas.foxglove_channel(f"/{c.frame}/image", "CompressedImage"),
                schemas.compressed_image_message(t, jpeg, "jpeg", c.frame))
            n += 1
        put(schemas.foxglove_channel(f"/{c.frame}/calibration", "CameraCalibration"),
            schemas.camera_calibration_message(t, c.frame, w, h, K, D))
    return n


def _box_ground(layout, M: np.ndarray | None, xyz_w: np.ndarray) -> dict | None:
    """Where the machine box's bottom is, {"z_r": height in {R}, "source": "layout" | "map"}; None
    without a machine, or when the map holds too few ground points around it (the box then spans the
    markers alone)."""
    if layout is None or M is None or not layout.markers:
        return None
    if layout.ground_z_m is not None:
        return {"z_r": float(layout.ground_z_m), "source": "layout"}
    pts = np.concatenate([m.corners for m in layout.markers])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    p_r = (np.asarray(xyz_w, float).reshape(-1, 3) - M[:3, 3]) @ M[:3, :3]  # {W} → {R}
    centre, half = (lo[:2] + hi[:2]) / 2, (hi[:2] - lo[:2]) / 2
    d = np.abs(p_r[:, :2] - centre)
    outer = np.all(d <= half + GROUND_RING_M[1], axis=1)
    ring = outer & ~np.all(d <= half + GROUND_RING_M[0], axis=1)
    if ring.sum() < 50:
        return None
    z = float(np.median(p_r[ring, 2]))
    return {"z_r": z, "source": "map", "points": int(ring.sum())} if z < lo[2] else None


def _put_grids(put, t: int, terrain) -> None:
    """DEM and slope as foxglove.Grid, rows south to north (`_grid_origin`), the plane at the lowest
    height so it lies under the cloud."""
    dem = terrain.dem
    (x0, y0, _), q = _grid_origin(dem)
    heights = np.asarray(dem.heights, float)
    z = float(np.nanmin(heights)) if np.isfinite(heights).any() else 0.0
    for key, values, field in (("dem", heights, "height_m"), ("slope", terrain.slope.slope_deg, "slope_deg")):
        put(schemas.foxglove_channel(SCENE_TOPICS[key], "Grid"),
            schemas.grid_message(t, WORLD, np.flipud(np.asarray(values, float)), dem.cell_m, (x0, y0, z), q, field))


def _scene_update(t: int, layout, ground: dict | None, marker_quads_w: np.ndarray, cameras: list[_Camera]) -> bytes:
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    update = SceneUpdate()
    if layout is not None and layout.markers:
        _machine_box(update.entities.add(), t, layout, ground)
    for i, quad in enumerate(np.asarray(marker_quads_w, float).reshape(-1, 4, 3)):
        e = _entity(update.entities.add(), t, WORLD, f"marker_{i}")
        _line_loop(e, quad, (0.1, 0.4, 1.0, 1.0), 0.02)
    for c in cameras:
        if c.K is not None:
            _frustum(_entity(update.entities.add(), t, c.frame, f"frustum_{c.frame}"), c)
    return update.SerializeToString()


def _entity(e, t: int, frame: str, eid: str):
    e.timestamp.FromNanoseconds(int(t))
    e.frame_id, e.id, e.frame_locked = frame, eid, True
    return e


def _machine_box(e, t: int, layout, ground: dict | None) -> None:
    """The machine as the box its markers span in {R}, down to the ground (`_box_ground`)."""
    pts = np.concatenate([m.corners for m in layout.markers])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if ground is not None:
        lo[2] = min(lo[2], ground["z_r"])
    _entity(e, t, MACHINE, "machine")
    cube = e.cubes.add()
    schemas.set_pose(cube.pose, (lo + hi) / 2, (1.0, 0.0, 0.0, 0.0))
    cube.size.x, cube.size.y, cube.size.z = (float(v) for v in np.maximum(hi - lo, 0.05))
    cube.color.r, cube.color.g, cube.color.b, cube.color.a = 1.0, 0.75, 0.1, 0.4


def _line_loop(e, points: np.ndarray, rgba, thickness: float, closed: bool = True):
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive

    line = e.lines.add(type=LinePrimitive.LINE_LOOP if closed else LinePrimitive.LINE_LIST,
                       thickness=thickness, scale_invariant=False)
    line.pose.orientation.w = 1.0
    for p in points:
        pt = line.points.add()
        pt.x, pt.y, pt.z = (float(v) for v in p)
    line.color.r, line.color.g, line.color.b, line.color.a = rgba
    return line


def _frustum(e, c: _Camera) -> None:
    """The photo's field of view to FRUSTUM_M in its own frame: the image rectangle and the four rays."""
    fx, fy, cx, cy = c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]
    corners = np.array([[(u - cx) / fx * FRUSTUM_M, (v - cy) / fy * FRUSTUM_M, FRUSTUM_M]
                        for u, v in ((0, 0), (c.width, 0), (c.width, c.height), (0, c.height))])
    _line_loop(e, corners, (1.0, 1.0, 1.0, 0.8), 0.01)
    rays = np.concatenate([[np.zeros(3), k] for k in corners])
    _line_loop(e, rays, (1.0, 1.0, 1.0, 0.8), 0.01, closed=False)
