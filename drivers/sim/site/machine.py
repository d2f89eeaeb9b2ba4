"""The construction machine: a box standing on the slope, with ArUco markers on its faces.

The machine frame {R} is the one the pipeline measures in: x forward, y left, z up, origin at the
centre of the footprint on the ground. The body is the box ``|x| <= L/2, |y| <= W/2, 0 <= z <= H``.
Its attitude follows the ground: the least-squares plane under the footprint gives the normal, the
configured heading gives the yaw, and ``R_world_machine = Rz(yaw) Ry(pitch) Rx(roll)``.

Markers are printed tags (cv2.aruco DICT_4X4_50, 6 cells wide with the black border) on white
plates. Their corners are listed in OpenCV's order for the printed tag (top-left, top-right,
bottom-right, bottom-left as the tag image is drawn), which is the order cv2.aruco reports them in,
whatever way round the tag is stuck on the machine.

Each face has its own 2D coordinates (u, v) in metres, u to the right and v downwards as seen from
outside, so a face's texture image is drawn exactly as one would see the face.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from slopemap.core.rotations import euler_to_matrix

from .frames import attitude_on_surface
from .scenario import ARUCO_DICTIONARY, MachineSpec
from .terrain import Terrain
from .texture import MipTexture, fractal_noise

TAG_CELLS = 6
"""A 4x4 tag is 6 cells wide: 4 data cells and a one-cell black border."""


@dataclass(frozen=True)
class MachinePose:
    position: tuple[float, float, float]
    """World position of {R}'s origin (the footprint centre, on the ground)."""
    roll_deg: float
    pitch_deg: float
    yaw_deg: float

    @property
    def rotation(self) -> np.ndarray:
        """R_world_machine."""
        return euler_to_matrix(self.roll_deg, self.pitch_deg, self.yaw_deg)

    def to_world(self, p_machine) -> np.ndarray:
        return np.asarray(p_machine, float) @ self.rotation.T + np.asarray(self.position)

    def to_machine(self, p_world) -> np.ndarray:
        return (np.asarray(p_world, float) - np.asarray(self.position)) @ self.rotation


def place_machine(terrain: Terrain, spec: MachineSpec) -> MachinePose:
    """The pose of a machine standing on the terrain: the plane fitted under its footprint."""
    mx, my = spec.position_m
    g = math.radians(spec.yaw_deg)
    fx = np.linspace(-spec.length_m / 2, spec.length_m / 2, 9)
    fy = np.linspace(-spec.width_m / 2, spec.width_m / 2, 9)
    a, b = np.meshgrid(fx, fy, indexing="ij")
    xs = mx + math.cos(g) * a - math.sin(g) * b
    ys = my + math.sin(g) * a + math.cos(g) * b
    zs = terrain.height(xs.ravel(), ys.ravel())
    design = np.stack([xs.ravel() - mx, ys.ravel() - my, np.ones(xs.size)], axis=1)
    (pa, pb, pc), *_ = np.linalg.lstsq(design, zs, rcond=None)
    roll, pitch = attitude_on_surface((-pa, -pb, 1.0), spec.yaw_deg)
    return MachinePose((float(mx), float(my), float(pc)), roll, pitch, float(spec.yaw_deg))


@dataclass(frozen=True)
class Face:
    """One face of the box: points ``origin + u·u_dir + v·v_dir`` for 0 <= u <= size_u, 0 <= v <= size_v."""

    name: str
    origin: tuple[float, float, float]
    u_dir: tuple[float, float, float]
    v_dir: tuple[float, float, float]
    size_u: float
    size_v: float

    @property
    def normal(self) -> np.ndarray:
        """Outward normal, in {R}: the viewer sees u to the right and v down."""
        return -np.cross(self.u_dir, self.v_dir)

    def point(self, u: float, v: float) -> np.ndarray:
        return np.asarray(self.origin) + u * np.asarray(self.u_dir) + v * np.asarray(self.v_dir)


def machine_faces(spec: MachineSpec) -> tuple[Face, ...]:
    """The five visible faces (the bottom lies on the ground)."""
    L, W, H = spec.length_m / 2, spec.width_m / 2, spec.height_m
    return (
        Face("top", (L, W, H), (0, -1, 0), (-1, 0, 0), spec.width_m, spec.length_m),
        Face("front", (L, -W, H), (0, 1, 0), (0, 0, -1), spec.width_m, spec.height_m),
        Face("left", (L, W, H), (-1, 0, 0), (0, 0, -1), spec.length_m, spec.height_m),
        Face("back", (-L, W, H), (0, -1, 0), (0, 0, -1), spec.width_m, spec.height_m),
        Face("right", (-L, -W, H), (1, 0, 0), (0, 0, -1), spec.length_m, spec.height_m),
    )


@dataclass(frozen=True)
class Marker:
    """One printed tag: its centre on a face, a quarter-turn rotation, the black square's side."""

    id: int
    face: str
    centre_uv: tuple[float, float]
    rotation_deg: int
    size_m: float
    quiet_zone_cells: float

    def axes_uv(self) -> tuple[np.ndarray, np.ndarray]:
        """The printed tag's right and down directions in face coordinates."""
        k = (self.rotation_deg // 90) % 4
        right = [(1, 0), (0, 1), (-1, 0), (0, -1)][k]  # a turn clockwise as seen, v pointing down
        down = (-right[1], right[0])
        return np.array(right, float), np.array(down, float)

    def corners_uv(self) -> np.ndarray:
        """(4, 2): top-left, top-right, bottom-right, bottom-left of the printed tag."""
        r, d = self.axes_uv()
        c = np.asarray(self.centre_uv)
        h = self.size_m / 2
        return np.array([c - h * r - h * d, c + h * r - h * d, c + h * r + h * d, c - h * r + h * d])

    @property
    def plate_m(self) -> float:
        return self.size_m * (TAG_CELLS + 2 * self.quiet_zone_cells) / TAG_CELLS


def machine_markers(spec: MachineSpec) -> tuple[Marker, ...]:
    """Four tags in a rectangle on the top, and one in the middle of each side when enabled."""
    sx, sy = spec.marker_spacing_m
    ox, oy = spec.marker_offset_m
    # Front-left, front-right, rear-right, rear-left, in {R} x (forward), y (left).
    xy = [(ox + sx / 2, oy + sy / 2), (ox + sx / 2, oy - sy / 2), (ox - sx / 2, oy - sy / 2), (ox - sx / 2, oy + sy / 2)]
    out = []
    for mid, (x, y), rot in zip(spec.marker_ids, xy, spec.marker_rotations_deg):
        # Top face: u runs along −y from y = W/2, v along −x from x = L/2.
        out.append(Marker(mid, "top", (spec.width_m / 2 - y, spec.length_m / 2 - x), rot % 360, spec.marker_size_m,
                          spec.quiet_zone_cells))
    if spec.side_markers:
        faces = {f.name: f for f in machine_faces(spec)}
        for mid, name in zip(spec.side_marker_ids, ("front", "left", "back", "right")):
            f = faces[name]
            out.append(Marker(mid, name, (f.size_u / 2, f.size_v * 0.45), 0, spec.marker_size_m, spec.quiet_zone_cells))
    return tuple(out)


def marker_corners_machine(marker: Marker, faces: Sequence[Face]) -> np.ndarray:
    """(4, 3) corners in {R}, OpenCV order."""
    face = next(f for f in faces if f.name == marker.face)
    return np.array([face.point(u, v) for u, v in marker.corners_uv()])


def aruco_bits(marker_id: int) -> np.ndarray:
    """The tag's 6 x 6 cells (border included), 1 = white, as cv2.aruco draws it."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICTIONARY))
    img = cv2.aruco.generateImageMarker(d, marker_id, TAG_CELLS)
    return (img > 127).astype(np.uint8)


# -- the layout file the pipeline reads ------------------------------------------------------------

def marker_layout_toml(corners_by_id: dict[int, np.ndarray], comment: str = "") -> str:
    """The marker layout file: ``dictionary`` and ``[[markers]]`` with ``id`` and ``corners`` in {R}."""
    lines = []
    for c in comment.splitlines():
        lines.append(f"# {c}".rstrip())
    lines.append("# Corners in the machine frame (x forward, y left, z up; metres; origin at the footprint")
    lines.append("# centre on the ground), in OpenCV order: the printed tag's top-left, top-right,")
    lines.append("# bottom-right, bottom-left.")
    lines.append(f'dictionary = "{ARUCO_DICTIONARY}"')
    for mid in sorted(corners_by_id):
        lines.append("")
        lines.append("[[markers]]")
        lines.append(f"id = {int(mid)}")
        pts = ", ".join("[" + ", ".join(repr(round(float(v), 9) + 0.0) for v in p) + "]" for p in corners_by_id[mid])
        lines.append(f"corners = [{pts}]")
    return "\n".join(lines) + "\n"


def read_marker_layout(path: str | Path) -> tuple[str, dict[int, np.ndarray]]:
    """(dictionary, {id: (4, 3) corners}) from a layout file; for round-trip checks."""
    data = tomllib.loads(Path(path).read_text())
    return data["dictionary"], {int(m["id"]): np.asarray(m["corners"], float) for m in data["markers"]}


# -- appearance -----------------------------------------------------------------------------------

PAINT_BGR = np.array([18, 170, 228], np.float32)
"""Construction-machine yellow."""


def face_textures(spec: MachineSpec, texel_m: float, seed: int) -> dict[str, MipTexture]:
    """Mip-mapped textures of the five faces: worn yellow paint, panels, bolts, grime, the tags.

    Tags are drawn with 4 x 4 samples per texel (area coverage), so that the texture's edges lie
    where the tag's edges are to a small fraction of a texel, not at the nearest texel boundary.
    """
    rng = np.random.default_rng([seed, 0x3AC4])
    faces = machine_faces(spec)
    markers = machine_markers(spec)
    out = {}
    for face in faces:
        w = int(math.ceil(face.size_u / texel_m / 8)) * 8
        h = int(math.ceil(face.size_v / texel_m / 8)) * 8
        img = _paint(face, w, h, texel_m, rng)
        for m in markers:
            if m.face == face.name:
                _stick_tag(img, m, texel_m)
        out[face.name] = MipTexture.build(np.clip(img, 0, 255).astype(np.uint8), texel_m, (0.0, 0.0), max_levels=8)
    return out


def _paint(face: Face, w: int, h: int, texel_m: float, rng: np.random.Generator) -> np.ndarray:
    grime = fractal_noise((h, w), texel_m, [1.5, 0.6, 0.25, 0.1, 0.04, 0.016, 0.008], rng, 0.5)
    wear = fractal_noise((h, w), texel_m, [0.4, 0.15, 0.05], rng, 0.6)
    img = PAINT_BGR[None, None, :] * (1.0 + 0.07 * grime)[..., None]
    dirt = np.clip(0.25 + 0.25 * wear, 0, 1)[..., None]
    if face.name != "top":
        # Mud splashed up from the tracks, heavier near the ground.
        rows = (np.arange(h) * texel_m / max(face.size_v, 1e-6))[:, None, None]
        dirt = np.clip(dirt + 0.9 * np.clip(rows - 0.55, 0, 1) * (1 + 0.5 * wear[..., None]), 0, 1)
    img = img * (1 - dirt * 0.55) + np.array([55, 75, 95], np.float32) * dirt * 0.55
    img = np.ascontiguousarray(img.astype(np.float32))
    px = 1 / texel_m
    # Panel seams and bolts.
    for _ in range(int(rng.integers(3, 7))):
        if rng.random() < 0.5:
            x = int(rng.uniform(0.1, 0.9) * w)
            cv2.line(img, (x, 0), (x, h - 1), (30, 60, 80), max(1, int(0.006 * px)), cv2.LINE_AA)
        else:
            y = int(rng.uniform(0.1, 0.9) * h)
            cv2.line(img, (0, y), (w - 1, y), (30, 60, 80), max(1, int(0.006 * px)), cv2.LINE_AA)
    for _ in range(int(face.size_u * face.size_v * 12)):
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        cv2.circle(img, c, max(1, int(0.012 * px)), (40, 70, 90), -1, cv2.LINE_AA)
        cv2.circle(img, c, max(1, int(0.005 * px)), (120, 170, 200), -1, cv2.LINE_AA)
    # Scratches and scuffs.
    for _ in range(int(face.size_u * face.size_v * 40)):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        a, ln = rng.uniform(0, math.pi), rng.uniform(0.02, 0.25) * px
        col = (90, 100, 110) if rng.random() < 0.5 else (60, 120, 160)
        cv2.line(img, (int(x), int(y)), (int(x + ln * math.cos(a)), int(y + ln * math.sin(a))), col,
                 max(1, int(0.003 * px)), cv2.LINE_AA)
    if face.name in ("left", "right", "front"):
        # A dark window or grille in the upper part of the long sides and the front.
        x0, x1 = int(w * rng.uniform(0.08, 0.2)), int(w * rng.uniform(0.35, 0.5))
        y0, y1 = int(h * 0.08), int(h * 0.32)
        win = img[y0:y1, x0:x1]
        win[:] = win * 0.25 + np.array([60, 50, 40], np.float32) * 0.75
        for _ in range(3):
            yy = int(rng.uniform(y0, y1))
            cv2.line(img, (x0, yy), (x1, yy + int(rng.uniform(-5, 5))), (150, 140, 130), 1, cv2.LINE_AA)
    if face.name == "top":
        # A hatch and an exhaust stack outline, something for SIFT between the markers.
        cx, cy = int(w * rng.uniform(0.3, 0.7)), int(h * rng.uniform(0.4, 0.6))
        cv2.rectangle(img, (cx - int(0.25 * px), cy - int(0.18 * px)), (cx + int(0.25 * px), cy + int(0.18 * px)),
                      (25, 55, 75), max(1, int(0.01 * px)), cv2.LINE_AA)
        cv2.circle(img, (int(w * 0.85), int(h * 0.5)), int(0.09 * px), (35, 35, 40), -1, cv2.LINE_AA)
    return img


def _stick_tag(img: np.ndarray, m: Marker, texel_m: float) -> None:
    """Draw a white plate with the tag, area-sampled 4 x 4 per texel."""
    bits = aruco_bits(m.id)
    right, down = m.axes_uv()
    half_plate = m.plate_m / 2
    cu, cv_ = m.centre_uv
    c0 = max(0, int((cu - half_plate) / texel_m) - 1)
    c1 = min(img.shape[1], int((cu + half_plate) / texel_m) + 2)
    r0 = max(0, int((cv_ - half_plate) / texel_m) - 1)
    r1 = min(img.shape[0], int((cv_ + half_plate) / texel_m) + 2)
    ss = 4
    offs = (np.arange(ss) + 0.5) / ss
    cols = (np.arange(c0, c1)[:, None] + offs[None, :]).ravel() * texel_m
    rows = (np.arange(r0, r1)[:, None] + offs[None, :]).ravel() * texel_m
    U, V = np.meshgrid(cols - cu, rows - cv_)
    # Tag coordinates: along its right and down axes from its top-left corner.
    tu = U * right[0] + V * right[1] + m.size_m / 2
    tv = U * down[0] + V * down[1] + m.size_m / 2
    cell = m.size_m / TAG_CELLS
    in_tag = (tu >= 0) & (tu < m.size_m) & (tv >= 0) & (tv < m.size_m)
    in_plate = (np.abs(tu - m.size_m / 2) < half_plate) & (np.abs(tv - m.size_m / 2) < half_plate)
    ci = np.clip((tv / cell).astype(int), 0, TAG_CELLS - 1)
    cj = np.clip((tu / cell).astype(int), 0, TAG_CELLS - 1)
    white = np.where(in_tag, bits[ci, cj], 1).astype(np.float32)
    ink_white, ink_black = 232.0, 28.0
    val = ink_black + (ink_white - ink_black) * white
    hgt, wid = r1 - r0, c1 - c0
    val = val.reshape(hgt, ss, wid, ss).mean(axis=(1, 3))
    cover = in_plate.astype(np.float32).reshape(hgt, ss, wid, ss).mean(axis=(1, 3))[..., None]
    region = img[r0:r1, c0:c1]
    tag = np.repeat(val[..., None], 3, axis=2) * np.array([0.98, 1.0, 1.0], np.float32)
    region[:] = region * (1 - cover) + tag * cover
