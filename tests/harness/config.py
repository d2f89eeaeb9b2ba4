"""Daemon configs for tests: small, fast-flushing, and pointed at the test's own temporary folder."""

from pathlib import Path


def write_config(tmp_path: Path, link: Path, imu_extra: str = "", **storage) -> Path:
    """A config recording the IMU on `link`; `storage` overrides the `[storage]` settings."""
    st = {"flush_interval_s": 1.0, "min_free_mib": 1, **storage}
    lines = ["[site]", 'name = "test"', "[storage]", f'data_dir = "{tmp_path / "data"}"']
    lines += [f"{k} = {v}" for k, v in st.items()]
    lines += ["[imu]", f'port = "{link}"', 'protocol = "auto"', "reconnect_interval_s = 0.1", imu_extra]
    cfg = tmp_path / "slopemap.toml"
    cfg.write_text("\n".join(lines) + "\n")
    return cfg


def uav_config(tmp_path: Path, port: int, extra: str = "", *, pipeline: bool = False) -> Path:
    """A config listening for a UAV's MAVLink on UDP `port`, with the IMU off and the pipeline off
    unless `pipeline` (flights that must prove they are never processed need it on)."""
    cfg = tmp_path / "slopemap.toml"
    cfg.write_text(f"""
[site]
name = "uavtest"
[storage]
data_dir = "{tmp_path / 'data'}"
min_free_mib = 1
flush_interval_s = 0.5
[imu]
enabled = false
[mavlink]
enabled = true
url = "udpin:127.0.0.1:{port}"
[pipeline]
enabled = {"true" if pipeline else "false"}      # off: these photos are random bytes; the pipeline has its own tests
{extra}
""")
    return cfg


def tiny_site_config(d: Path, port: int, link: Path, files) -> Path:
    """A config for the simulated `tiny` site (its IMU on `link`, its UAV on UDP `port`, its camera and
    marker files) with the pipeline on, data in `d`/data."""
    cfg = d / "slopemap.toml"
    cfg.write_text(f"""
[site]
name = "tinysite"
[storage]
data_dir = "{d / 'data'}"
min_free_mib = 1
[imu]
port = "{link}"
[mavlink]
enabled = true
url = "udpin:127.0.0.1:{port}"
[images]
camera_calibration = "{files.camera}"
[machine]
marker_layout = "{files.markers}"
[pipeline]
enabled = true
""")
    return cfg


def zenoh_site_config(tmp: Path, name: str, udp: int, tcp: int, link: Path) -> Path:
    """A site `name` with its IMU on `link`, its UAV on UDP `udp`, the pipeline off, and zenoh listening
    on 127.0.0.1:`tcp` (what a monitor or the dashboard connects to)."""
    tmp.mkdir(parents=True, exist_ok=True)
    cfg = tmp / "slopemap.toml"
    cfg.write_text(f"""
[site]
name = "{name}"
[storage]
data_dir = "{tmp / 'data'}"
min_free_mib = 1
[imu]
port = "{link}"
[mavlink]
enabled = true
url = "udpin:127.0.0.1:{udp}"
[pipeline]
enabled = false
[zenoh]
enabled = true
listen = ["tcp/127.0.0.1:{tcp}"]
""")
    return cfg
