"""The live recording's transform tree: world → machine (the IMU's attitude) and world → uav_home → uav share
one east-north-up `world`, and the one matrix → quaternion conversion agrees with pycolmap's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slopemap.core.rotations import euler_to_matrix, matrix_to_quaternion, quaternion_to_matrix


def _ahrs_quaternion_nwu(yaw_deg: float) -> tuple[float, float, float, float]:
    """What imufusion's NWU AHRS reports for a level machine at this yaw (counter-clockwise from magnetic north)."""
    h = math.radians(yaw_deg) / 2
    return math.cos(h), 0.0, 0.0, math.sin(h)


def test_a_machine_facing_magnetic_east_points_along_world_x_like_a_uav_facing_east():
    from slopemap.daemon.uav_frames import enu_from_ned, machine_in_world

    q = machine_in_world(_ahrs_quaternion_nwu(-90.0))  # NWU yaw −90°: facing east
    forward = quaternion_to_matrix(*q) @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(forward, [1.0, 0.0, 0.0], atol=1e-9)
    uav_forward = enu_from_ned(0.0, 0.0, math.radians(90.0)) @ [1.0, 0.0, 0.0]  # MAVLink yaw 90°: east
    np.testing.assert_allclose(uav_forward, forward, atol=1e-9)
    north = quaternion_to_matrix(*machine_in_world(_ahrs_quaternion_nwu(0.0))) @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(north, [0.0, 1.0, 0.0], atol=1e-9)
    up = quaternion_to_matrix(*q) @ [0.0, 0.0, 1.0]
    np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=1e-9)


def test_the_daemon_writes_world_to_machine_through_the_enu_conversion():
    """service.py's /tf line goes through `machine_in_world` (not the AHRS's NWU quaternion as it is)."""
    import inspect

    from slopemap.daemon import service

    src = inspect.getsource(service)
    assert "machine_in_world(att.quaternion)" in src  # the recorded tree: tests/test_daemon_e2e.py


@pytest.mark.parametrize("seed", range(6))
def test_matrix_to_quaternion_agrees_with_pycolmap_and_inverts(seed):
    pycolmap = pytest.importorskip("pycolmap")
    rng = np.random.default_rng(seed)
    angles = rng.uniform(-180, 180, 3) if seed < 4 else [180.0, 0.0, 179.9999 * (seed - 4)]
    r = euler_to_matrix(*angles)
    w, x, y, z = matrix_to_quaternion(r)
    px, py, pz, pw = pycolmap.Rotation3d(np.ascontiguousarray(r)).quat
    assert abs(abs(np.dot([w, x, y, z], [pw, px, py, pz])) - 1.0) < 1e-9
    np.testing.assert_allclose(quaternion_to_matrix(w, x, y, z), r, atol=1e-9)


def test_one_matrix_to_quaternion_in_the_code():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    hits = [p for d in ("core", "drivers", "pipeline", "daemon") for p in (root / d).rglob("*.py")
            if ").quat" in p.read_text() or "Shepperd" in p.read_text()]
    assert [p.relative_to(root).as_posix() for p in hits] == ["core/rotations.py"]
