"""The marker layout file: where each ArUco tag's corners sit in the machine frame {R}.

TOML::

    dictionary = "DICT_4X4_50"
    ground_z_m = 0.0          # optional: the ground under the machine in {R}
    [[markers]]
    id = 0
    corners = [[x, y, z], [x, y, z], [x, y, z], [x, y, z]]   # metres in {R}: TL, TR, BR, BL

{R} is x forward, y left, z up; the corners are in OpenCV's order (the printed tag's top-left,
top-right, bottom-right, bottom-left), which is the order `cv2.aruco` returns detected corners in.
Every error names the key and says what was expected.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import LayoutError

__all__ = ["MarkerLayout", "MarkerSpec", "load_marker_layout", "parse_marker_layout"]


@dataclass(frozen=True)
class MarkerSpec:
    id: int
    corners: np.ndarray
    """(4, 3) corner positions in {R} [m], OpenCV order TL, TR, BR, BL."""

    @property
    def centre(self) -> np.ndarray:
        return self.corners.mean(axis=0)

    @property
    def side_m(self) -> float:
        c = self.corners
        return float(np.mean([np.linalg.norm(c[(i + 1) % 4] - c[i]) for i in range(4)]))


@dataclass(frozen=True)
class MarkerLayout:
    dictionary: str
    markers: tuple[MarkerSpec, ...]
    source_text: str = ""
    ground_z_m: float | None = None
    """Height of the ground the machine stands on, in {R} (e.g. 0.0 when {R}'s origin is the footprint
    centre on the ground). Optional; when given, the markers' height above the surrounding ground is a
    vertical reference that exposes a focal-length error (see `correct.estimate_ground_stretch`)."""

    def by_id(self) -> dict[int, MarkerSpec]:
        return {m.id: m for m in self.markers}

    @property
    def ids(self) -> list[int]:
        return [m.id for m in self.markers]

    @property
    def span_m(self) -> float:
        """Largest distance between two corners: the baseline the scale is measured over."""
        pts = np.concatenate([m.corners for m in self.markers])
        d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
        return float(d.max())

    def to_json_dict(self) -> dict:
        return {"dictionary": self.dictionary, "ground_z_m": self.ground_z_m,
                "markers": [{"id": m.id, "corners": m.corners.tolist()} for m in self.markers]}


def _aruco_dictionaries() -> set[str]:
    import cv2

    return {n for n in dir(cv2.aruco) if n.startswith("DICT_")}


def parse_marker_layout(text: str, source: str = "marker layout") -> MarkerLayout:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise LayoutError(f"{source}: not valid TOML: {e}") from e
    dictionary = doc.get("dictionary")
    if not isinstance(dictionary, str):
        raise LayoutError(f"{source}: dictionary: expected a string such as \"DICT_4X4_50\"")
    if dictionary not in _aruco_dictionaries():
        raise LayoutError(f"{source}: dictionary: {dictionary!r} is not a cv2.aruco dictionary "
                          "(e.g. \"DICT_4X4_50\")")
    unknown = set(doc) - {"dictionary", "markers", "name", "description", "units", "ground_z_m"}
    if unknown:
        raise LayoutError(f"{source}: unknown key(s) {sorted(unknown)} (expected dictionary, markers)")
    markers = doc.get("markers")
    if not isinstance(markers, list) or not markers:
        raise LayoutError(f"{source}: markers: expected at least one [[markers]] table")
    if doc.get("units", "m") != "m":
        raise LayoutError(f"{source}: units: only \"m\" is supported")
    specs: list[MarkerSpec] = []
    seen: set[int] = set()
    for i, m in enumerate(markers):
        specs.append(_parse_marker(m, f"{source}: markers[{i}]", seen))
    pts = np.concatenate([s.corners for s in specs])
    if len(specs) >= 1 and np.linalg.matrix_rank(pts - pts.mean(axis=0), tol=1e-6) < 2:
        raise LayoutError(f"{source}: markers: all corners are collinear")
    for s in specs:
        if not math.isfinite(s.side_m):
            raise LayoutError(f"{source}: marker {s.id}: bad corners")
    ground = doc.get("ground_z_m")
    if ground is not None and (isinstance(ground, bool) or not isinstance(ground, (int, float))
                               or not math.isfinite(ground)):
        raise LayoutError(f"{source}: ground_z_m: expected a number (metres in the machine frame)")
    return MarkerLayout(dictionary, tuple(specs), text, None if ground is None else float(ground))


def _parse_marker(m, key: str, seen: set[int]) -> MarkerSpec:
    """One ``[[markers]]`` table (`key` names it in errors); adds its id to `seen`."""
    if not isinstance(m, dict):
        raise LayoutError(f"{key}: expected a table with id and corners")
    extra = set(m) - {"id", "corners", "name", "size_m"}
    if extra:
        raise LayoutError(f"{key}: unknown key(s) {sorted(extra)} (expected id, corners)")
    mid = m.get("id")
    if not isinstance(mid, int) or isinstance(mid, bool) or mid < 0:
        raise LayoutError(f"{key}.id: expected a non-negative integer, got {mid!r}")
    if mid in seen:
        raise LayoutError(f"{key}.id: marker id {mid} appears twice")
    seen.add(mid)
    return MarkerSpec(mid, _parse_corners(m.get("corners"), key))


def _parse_corners(corners, key: str) -> np.ndarray:
    if (not isinstance(corners, list) or len(corners) != 4
            or any(not isinstance(c, list) or len(c) != 3 for c in corners)):
        raise LayoutError(f"{key}.corners: expected four [x, y, z] points in metres (TL, TR, BR, BL)")
    try:
        arr = np.array([[float(v) for v in c] for c in corners], dtype=float)
    except (TypeError, ValueError):
        raise LayoutError(f"{key}.corners: coordinates must be numbers") from None
    if not np.isfinite(arr).all():
        raise LayoutError(f"{key}.corners: coordinates must be finite")
    sides = [np.linalg.norm(arr[(j + 1) % 4] - arr[j]) for j in range(4)]
    if min(sides) < 1e-3:
        raise LayoutError(f"{key}.corners: two corners coincide (side < 1 mm)")
    if max(sides) / min(sides) > 1.2:
        raise LayoutError(f"{key}.corners: the four sides differ by more than 20 % "
                          f"({', '.join(f'{s:.3f}' for s in sides)} m): not a square tag in TL, TR, BR, BL order")
    # A square's diagonals are equal and the corners coplanar; a swapped order breaks both.
    d1, d2 = np.linalg.norm(arr[2] - arr[0]), np.linalg.norm(arr[3] - arr[1])
    if abs(d1 - d2) > 0.2 * max(d1, d2):
        raise LayoutError(f"{key}.corners: diagonals {d1:.3f} and {d2:.3f} m differ: "
                          "corners are not in TL, TR, BR, BL order")
    return arr


def load_marker_layout(path: str | Path) -> MarkerLayout:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise LayoutError(f"marker layout {str(p)!r}: cannot read: {getattr(e, 'strerror', None) or e}") from e
    return parse_marker_layout(text, str(p))
