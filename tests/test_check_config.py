"""`slopemap check-config` (and `slopemap run`, which validates the same way): the files a config names
are parsed as the daemon will use them, the MAVLink URL is one the connection opens, numbers are in
range, and every problem is listed at once."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from harness.timing import deadline
from slopemap.daemon.config import ConfigError, load_config

GOOD_LAYOUT = """dictionary = "DICT_4X4_50"
[[markers]]
id = 0
corners = [[0.1, 0.1, 1.0], [0.1, -0.1, 1.0], [-0.1, -0.1, 1.0], [-0.1, 0.1, 1.0]]
"""
GOOD_CAMERA = {"width": 640, "height": 480, "opencv": {"fx": 500, "fy": 500, "cx": 319.5, "cy": 239.5}}


def slopemap(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=deadline(60))


def config(tmp_path: Path, **sections: str) -> Path:
    """A valid config (IMU on /dev/null, MAVLink on, a good layout and camera file) with `sections`
    appended to (or replacing) its tables: TOML text per section name."""
    (tmp_path / "markers.toml").write_text(GOOD_LAYOUT)
    (tmp_path / "camera.json").write_text(json.dumps(GOOD_CAMERA))
    base = {"site": 'name = "t"', "storage": f'data_dir = "{tmp_path / "data"}"', "imu": 'port = "/dev/null"',
            "mavlink": 'enabled = true\nurl = "udpin:127.0.0.1:14550"', "images": 'camera_calibration = "camera.json"',
            "machine": 'marker_layout = "markers.toml"'}
    base.update(sections)
    p = tmp_path / "slopemap.toml"
    p.write_text("".join(f"[{name}]\n{text}\n" for name, text in base.items()))
    return p


def problems(path: Path) -> list[str]:
    r = slopemap("check-config", path)
    assert r.returncode == 2 and "Traceback" not in r.stderr, (r.returncode, r.stderr)
    lines = r.stderr.splitlines()
    assert lines[0].endswith(f"{len(lines) - 1} problem(s):"), r.stderr
    return [line.strip() for line in lines[1:]]


def test_the_valid_config_passes(tmp_path):
    r = slopemap("check-config", config(tmp_path))
    assert r.returncode == 0 and ": OK" in r.stdout, r.stderr


@pytest.mark.parametrize("text, words", [
    ("garbage, not TOML [[", ["not valid TOML"]),
    ('dictionary = "DICT_4X4_50"\n', ["at least one [[markers]]"]),
    ('dictionary = "DICT_NOPE"\n[[markers]]\nid = 0\ncorners = [[0, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 1]]\n',
     ["dictionary"]),
])
def test_a_garbage_marker_layout_is_refused(tmp_path, text, words):
    p = config(tmp_path)
    (tmp_path / "markers.toml").write_text(text)
    [line] = problems(p)
    assert line.startswith("machine.marker_layout:") and all(w in line for w in words), line


@pytest.mark.parametrize("content, words", [
    ("[1, 2]", ["expected a JSON object"]),
    ('{"width": 640}', ["width/height"]),
    ('{"width": 640, "height": 480, "opencv": {"fx": "x"}}', ["opencv"]),
])
def test_a_camera_file_the_pipeline_cannot_use_is_refused(tmp_path, content, words):
    p = config(tmp_path)
    (tmp_path / "camera.json").write_text(content)
    [line] = problems(p)
    assert line.startswith("images.camera_calibration:") and all(w in line for w in words), line


@pytest.mark.parametrize("url, words", [
    ("nonsense://x", ["expected udpin"]),
    ("udpin:127.0.0.1:99999", ["port", "1..65535"]),
    ("udpin:14550", ["HOST:PORT"]),
    ("tcp:localhost:http", ["port 'http'"]),
    ("/dev/ttyACM0,100000000000000000000", ["serial rate"]),
])
def test_a_mavlink_url_the_connection_cannot_open_is_refused(tmp_path, url, words):
    [line] = problems(config(tmp_path, mavlink=f'enabled = true\nurl = "{url}"'))
    assert line.startswith("mavlink.url:") and all(w in line for w in words), line


@pytest.mark.parametrize("url", ["udpin:0.0.0.0:14550", "udpout:10.0.0.2:14550", "tcp:127.0.0.1:5760",
                                 "/dev/ttyACM0,921600", "/dev/serial/by-id/usb-ArduPilot"])
def test_the_mavlink_urls_the_connection_opens_pass(tmp_path, url):
    assert load_config(config(tmp_path, mavlink=f'enabled = true\nurl = "{url}"')).mavlink.url == url


@pytest.mark.parametrize("section, text, key", [
    ("machine", 'marker_layout = "markers.toml"\nclimb_limit_deg = -45', "machine.climb_limit_deg"),
    ("machine", 'marker_layout = "markers.toml"\nclimb_limit_deg = 90', "machine.climb_limit_deg"),
    ("mavlink", "component_id = -7", "mavlink.component_id"),
    ("mavlink", "component_id = 0", "mavlink.component_id"),
    ("mavlink", "system_id = 300", "mavlink.system_id"),
    ("mavlink", "camera_component = 256", "mavlink.camera_component"),
    ("imu", 'port = "/dev/null"\nbaud = 100000000000000000000', "imu.baud"),
    ("imu", 'port = "/dev/null"\nbaud = 1e20', "imu.baud"),
    ("imu", 'port = "/dev/null"\nbaud = 0', "imu.baud"),
    ("imu", 'port = "/dev/null"\nrate_hz = 1e9', "imu.rate_hz"),
    ("imu", 'port = "/dev/null"\nreconnect_interval_s = 1e12', "imu.reconnect_interval_s"),
    ("imu", 'port = "/dev/null"\nreconnect_interval_s = 0', "imu.reconnect_interval_s"),
    ("storage", 'split_seconds = 1e300', "storage.split_seconds"),
    ("pipeline", "preview_min_period_s = inf", "pipeline.preview_min_period_s"),
    ("pipeline", "preview_min_period_s = nan", "pipeline.preview_min_period_s"),
    ("pipeline", "preview_min_period_s = 3601", "pipeline.preview_min_period_s"),
    ("pipeline", "preview_min_period_s = -1", "pipeline.preview_min_period_s"),
    ("zenoh", 'listen = ["tcp/127.0.0.1:70000"]', "zenoh.listen"),
    ("zenoh", 'connect = ["tcp/127.0.0.1:0"]', "zenoh.connect"),
])
def test_numbers_out_of_range_are_refused(tmp_path, section, text, key):
    extra = {"storage": f'data_dir = "{tmp_path / "data"}"\n'} if section == "storage" else {}
    p = config(tmp_path, **{section: extra.get(section, "") + text})
    found = problems(p)
    assert len(found) == 1 and found[0].startswith(f"{key}:"), found


def test_every_problem_is_listed_missing_files_each_named(tmp_path):
    p = config(tmp_path, images='camera_calibration = "no-camera.json"',
               machine='marker_layout = "no-markers.toml"\nclimb_limit_deg = -45',
               mavlink='enabled = true\nurl = "nonsense://x"\ncomponent_id = -7',
               zenoh='enabled = true\ncommand_token_file = "no-token"\ntls_certificate = "no-cert.pem"\n'
                     'tls_private_key = "no-key.pem"\nlisten = ["tls/127.0.0.1:7447"]',
               imu='port = "/dev/null"\nbaud = 100000000000000000000')
    found = problems(p)
    keys = [line.split(":")[0] for line in found]
    for key in ("machine.marker_layout", "images.camera_calibration", "machine.climb_limit_deg", "mavlink.url",
                "mavlink.component_id", "imu.baud", "zenoh.tls_certificate", "zenoh.tls_private_key"):
        assert key in keys, found
    text = "\n".join(found)
    for name in ("no-markers.toml", "no-camera.json", "no-cert.pem", "no-key.pem"):
        assert name in text, found


def test_run_refuses_the_same_config_before_starting_anything(tmp_path):
    p = config(tmp_path, mavlink='enabled = true\nurl = "nonsense://x"')
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "run", "--config", str(p), "--duration", "30"],
                       capture_output=True, text=True, timeout=deadline(60))
    assert r.returncode == 2 and "mavlink.url" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "data").exists()


def test_load_config_raises_with_every_problem(tmp_path):
    p = config(tmp_path, machine='marker_layout = "gone.toml"\nclimb_limit_deg = 0',
               images='camera_calibration = "gone.json"')
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert len(e.value.problems) == 3, e.value.problems


def test_a_bad_zenoh_mode_is_reported_once(tmp_path):
    found = problems(config(tmp_path, zenoh='enabled = true\nmode = "mesh"'))
    assert [p for p in found if p.startswith("zenoh.mode")] == [found[0]] and len(found) == 1, found


def test_missing_files_of_a_config_named_relatively_are_shown_resolved(tmp_path):
    config(tmp_path, machine='marker_layout = "no-markers.toml"', images='camera_calibration = "no-camera.json"')
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "check-config", "slopemap.toml"],
                       capture_output=True, text=True, timeout=deadline(60), cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert str(tmp_path / "no-markers.toml") in r.stderr and str(tmp_path / "no-camera.json") in r.stderr, r.stderr


def test_camera_component_zero_is_refused_as_the_readme_says(tmp_path):
    found = problems(config(tmp_path, mavlink='enabled = true\nurl = "udpin:127.0.0.1:14550"\ncamera_component = 0'))
    assert len(found) == 1 and found[0].startswith("mavlink.camera_component:") and "1..255" in found[0], found


# -- zenoh exposure, secrets and certificates ------------------------------------------------------------
def _secret(path: Path, text: str, mode: int = 0o600) -> Path:
    path.write_text(text)
    path.chmod(mode)
    return path


def _pki(tmp_path: Path):
    from harness.certs import make_pki

    return make_pki(tmp_path / "pki", ["slopemap-t"])


def test_listening_beyond_loopback_in_clear_with_a_token_is_refused_for_each_reason(tmp_path):
    _secret(tmp_path / "token", "0123456789abcdef0123\n")
    found = problems(config(tmp_path, zenoh='enabled = true\nlisten = ["tcp/0.0.0.0:7447"]\n'
                                            'command_token_file = "token"'))
    text = "\n".join(found)
    assert "zenoh.listen: tcp/0.0.0.0:7447 listens beyond loopback without TLS" in text, found
    assert "with no authentication" in text and "zenoh.access_control:" in text, found
    assert "zenoh.command_token_file: the command token would travel in clear over tcp/0.0.0.0:7447" in text, found


def test_allow_insecure_lets_a_clear_listener_through_but_never_a_token_in_clear(tmp_path):
    r = slopemap("check-config", config(tmp_path, zenoh='enabled = true\nlisten = ["tcp/0.0.0.0:7447"]\n'
                                                        'allow_insecure = true'))
    assert r.returncode == 0, r.stderr
    # Valid, but said loudly: not a plain "OK".
    assert ": OK, INSECURE (" in r.stdout and "warning: zenoh.allow_insecure: anyone who reaches tcp/0.0.0.0:7447" \
        in r.stderr, (r.stdout, r.stderr)
    _secret(tmp_path / "token", "0123456789abcdef0123\n")
    found = problems(config(tmp_path, zenoh='enabled = true\nconnect = ["tcp/10.0.0.1:7447"]\nmode = "client"\n'
                                            'listen = []\nallow_insecure = true\ncommand_token_file = "token"'))
    assert len(found) == 1 and "travel in clear over tcp/10.0.0.1:7447" in found[0], found


def test_allow_insecure_is_said_loudly_when_the_session_is_built(caplog):
    from slopemap.daemon.publisher import PublisherSettings

    s = PublisherSettings("slopemap/t", listen=("tcp/0.0.0.0:0",), allow_insecure=True)
    with caplog.at_level("WARNING"):
        s.session_config()
    assert [r for r in caplog.records if r.levelname == "WARNING" and getattr(r, "event", "") == "zenoh.insecure"], \
        caplog.text
    caplog.clear()
    PublisherSettings("slopemap/t", allow_insecure=True).session_config()  # loopback only: nothing to say
    assert not [r for r in caplog.records if getattr(r, "event", "") == "zenoh.insecure"]


def test_a_tls_listener_with_mtls_and_access_control_passes(tmp_path):
    pki = _pki(tmp_path)
    r = slopemap("check-config", config(tmp_path, zenoh=(
        f'enabled = true\nlisten = ["tls/0.0.0.0:7447"]\ntls_root_ca_certificate = "{pki.ca}"\n'
        f'tls_certificate = "{pki.cert("slopemap-t")}"\ntls_private_key = "{pki.key("slopemap-t")}"\n'
        'tls_mtls = true\naccess_control = true\nidentity = "slopemap-t"\noperators = ["alice"]')))
    assert r.returncode == 0, r.stderr


def test_mtls_without_a_tls_listener_is_refused(tmp_path):
    pki = _pki(tmp_path)
    found = problems(config(tmp_path, zenoh=f'enabled = true\ntls_mtls = true\ntls_root_ca_certificate = "{pki.ca}"'))
    assert len(found) == 1 and found[0].startswith("zenoh.tls_mtls: true without a tls/ listener"), found


@pytest.mark.parametrize("content, words", [(b"", "is empty"), (b"not a certificate\n", "is not a PEM file")])
def test_an_empty_or_non_pem_ca_is_refused(tmp_path, content, words):
    (tmp_path / "ca.pem").write_bytes(content)
    found = problems(config(tmp_path, zenoh='enabled = true\nmode = "client"\nlisten = []\n'
                                            'connect = ["tls/127.0.0.1:7447"]\ntls_root_ca_certificate = "ca.pem"'))
    assert len(found) == 1 and found[0].startswith("zenoh.tls_root_ca_certificate:") and words in found[0], found


@pytest.mark.parametrize("key, mode", [("command_token_file", 0o644), ("tls_private_key", 0o640),
                                       ("usrpwd_file", 0o604), ("usrpwd_dictionary_file", 0o660)])
def test_secret_files_readable_by_group_or_others_are_refused(tmp_path, key, mode):
    pki = _pki(tmp_path)
    text = pki.key("slopemap-t").read_text() if key == "tls_private_key" else \
        "0123456789abcdef0123\n" if key == "command_token_file" else "slopemap-t:secret-secret\n"
    _secret(tmp_path / "secret", text, mode)
    found = problems(config(tmp_path, zenoh=f'enabled = true\n{key} = "secret"'))
    assert any(p.startswith(f"zenoh.{key}:") and "readable by group or others" in p and "chmod 600" in p
               for p in found), found


def test_every_missing_zenoh_file_is_listed(tmp_path):
    found = problems(config(tmp_path, zenoh=(
        'enabled = true\nlisten = ["tls/127.0.0.1:7447"]\ntls_root_ca_certificate = "no-ca.pem"\n'
        'tls_certificate = "no-cert.pem"\ntls_private_key = "no-key.pem"\ncommand_token_file = "no-token"\n'
        'usrpwd_file = "no-usrpwd"\nusrpwd_dictionary_file = "no-dict"\nconfig_file = "no-zenoh.json5"\n'
        'tls_mtls = true')))
    text = "\n".join(found)
    for name in ("no-ca.pem", "no-cert.pem", "no-key.pem", "no-token", "no-usrpwd", "no-dict", "no-zenoh.json5"):
        assert name in text, found
    assert len(found) == 7, found  # each once, nothing hidden by the first
