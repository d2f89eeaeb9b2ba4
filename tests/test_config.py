"""The config file: typed sections, and every problem reported with its key."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slopemap.daemon.config import ConfigError, load_config, parse_config, rotation_problem

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures"


def problems_of(data: dict) -> list[str]:
    with pytest.raises(ConfigError) as e:
        parse_config(data)
    return e.value.problems


def test_example_config_is_valid_and_typed():
    cfg = load_config(FIXTURES / "slopemap.toml")
    assert cfg.site.name == "site-a"
    assert cfg.imu.port == "/dev/slopemap-imu"
    assert cfg.imu.mounting_rotation_deg == (0.0, 0.0, 0.0)
    assert isinstance(cfg.storage.split_seconds, float)
    assert cfg.storage.data_dir == Path("/var/lib/slopemap")
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.key_prefix == "slopemap/site-a"
    assert len(cfg.digest) == 64


def test_every_problem_is_listed_with_its_key():
    probs = problems_of({
        "site": {"name": "bad name!"},
        "storage": {"split_seconds": "ten", "compresion": "zstd"},
        "imu": {"baud": 115200.5, "protocol": "nmea", "mounting_rotation_deg": [1, 2]},
        "zenoh": {"mode": "mesh"},
        "extra": {},
    })
    text = "\n".join(probs)
    for key in ("site.name", "storage.split_seconds", "storage.compresion: unknown key", "imu.baud",
                "imu.protocol", "imu.mounting_rotation_deg", "zenoh.mode", "extra: unknown section",
                "imu.port: missing"):
        assert key in text, f"{key!r} not reported in:\n{text}"
    assert "expected a number" in text and "'ten'" in text


def test_missing_port_is_an_error_only_when_imu_enabled():
    assert any(p.startswith("imu.port") for p in problems_of({"imu": {}}))
    cfg = parse_config({"imu": {"enabled": False}})
    assert cfg.imu.enabled is False


def test_bad_mounting_matrix_is_rejected():
    reflection = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    probs = problems_of({"imu": {"port": "/dev/x", "mounting_matrix": reflection}})
    assert any("imu.mounting_matrix" in p and "reflection" in p for p in probs)
    skew = [[1, 0.1, 0], [0, 1, 0], [0, 0, 1]]
    probs = problems_of({"imu": {"port": "/dev/x", "mounting_matrix": skew}})
    assert any("orthonormal" in p for p in probs)
    assert rotation_problem(np.eye(3)) is None


def test_relative_paths_resolve_against_the_config_file(tmp_path):
    f = tmp_path / "conf" / "a.toml"
    f.parent.mkdir()
    f.write_text('[storage]\ndata_dir = "data"\n[imu]\nport = "/dev/null"\n')
    assert load_config(f).storage.data_dir == tmp_path / "conf" / "data"


def test_invalid_toml_names_the_file_and_line(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[imu\nport = 1\n")
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert "broken.toml" in str(e.value) and "not valid TOML" in str(e.value)


def test_check_config_command_exits_nonzero_and_prints_keys(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('[imu]\nbaud = "fast"\nmounting_matrix = [[1,0,0],[0,1,0],[0,0,-1]]\n[storage]\nsplit_mib = 0\n')
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "check-config", str(f)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    for key in ("imu.baud", "imu.port", "imu.mounting_matrix", "storage.split_mib"):
        assert key in r.stderr
    ok = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "check-config",
                         str(FIXTURES / "slopemap.toml")], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "OK" in ok.stdout


def test_a_missing_marker_layout_file_is_named(tmp_path):
    f = tmp_path / "a.toml"
    f.write_text('[imu]\nport = "/dev/null"\n[machine]\nmarker_layout = "markers.toml"\n')
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert "machine.marker_layout" in str(e.value) and "markers.toml" in str(e.value)
    (tmp_path / "markers.toml").write_text('dictionary = "DICT_4X4_50"\n[[markers]]\nid = 0\n'
                                           'corners = [[0, 0, 1], [0, -0.2, 1], [-0.2, -0.2, 1], [-0.2, 0, 1]]\n')
    assert load_config(f).machine.marker_layout == tmp_path / "markers.toml"


def test_restart_timeouts_are_bounded_and_each_problem_said_once():
    data = {"imu": {"enabled": False},
            "pipeline": {"timeout_base_s": -5, "timeout_per_photo_s": 1e10, "max_attempts": 0},
            "mavlink": {"open_flight_timeout_s": 1e12}}
    with pytest.raises(ConfigError) as e:
        parse_config(data)
    text = str(e.value)
    assert text.count("pipeline.timeout_base_s") == 1, text
    for key in ("pipeline.timeout_per_photo_s: at most", "mavlink.open_flight_timeout_s: at most",
                "pipeline.max_attempts"):
        assert key in text, text
