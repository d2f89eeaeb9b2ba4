"""A simulated UAV flown at the real daemon, and the checks that the flight came through whole:
one flight, every photo byte-identical, a complete flight record."""

import json
import sqlite3
from pathlib import Path

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader

from slopemap.drivers.sim.uav import SimulatedUav

from .config import uav_config
from .daemon import Daemon
from .net import free_udp_port


def fly(tmp_path: Path, mission, *, timeout: float = 120.0, config_extra: str = "", link_drop=None, **uav_kw):
    """Run the daemon, fly `mission` at it, wait for the flight record, stop the daemon cleanly."""
    port = free_udp_port()
    daemon = Daemon(uav_config(tmp_path, port, extra=config_extra))
    uav = None
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        uav = SimulatedUav(f"udpout:127.0.0.1:{port}", mission, **uav_kw)
        if link_drop is not None:
            uav.link_drop(*link_drop)
        uav.start()
        assert daemon.wait_for("event=flight.recorded", timeout=timeout), daemon.log()[-6000:]
        assert daemon.terminate() == 0, daemon.log()[-3000:]
    finally:
        if uav is not None:
            uav.stop()
        if daemon.proc.poll() is None:
            daemon.kill()
    return daemon


def check_flight(tmp_path: Path, mission) -> dict:
    """Assert the daemon in `tmp_path` recorded `mission` as one whole flight; its id, topics, metadata."""
    data = tmp_path / "data"
    db = sqlite3.connect(data / "slopemap.db")
    flights = db.execute("SELECT id, state, end_ns FROM flights").fetchall()
    assert len(flights) == 1, flights
    fid, state, end_ns = flights[0]
    assert state == "recorded" and end_ns
    rows = db.execute("SELECT image_index, status, local_path FROM captures WHERE flight_id = ? "
                      "ORDER BY image_index", (fid,)).fetchall()
    assert [r[1] for r in rows] == ["done"] * len(mission.captures), rows
    originals = {c.name: c.data for c in mission.captures}
    for idx, _, path in rows:
        name = Path(path).name.split("_", 1)[1]
        assert Path(path).read_bytes() == originals[name], f"photo {idx} differs from the original"
    record = data / "flights" / fid / "flight.mcap"
    with open(record, "rb") as f:
        reader = make_reader(f)
        images = [m.data for _, _, m in reader.iter_messages(topics=["/camera/image"])]
        captures = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/camera/capture"])]
        topics = {c.topic for c in reader.get_summary().channels.values()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    decoded = sorted(CompressedImage.FromString(b).data for b in images)
    assert decoded == sorted(originals.values())
    assert sorted(c["image_index"] for c in captures) == list(range(len(mission.captures)))
    assert {"/uav/position", "/mavlink/HEARTBEAT", "/mavlink/CAMERA_IMAGE_CAPTURED"} <= topics
    assert meta["flight"]["id"] == fid and meta["flight"]["photos"] == str(len(mission.captures))
    assert json.loads(meta["flight"]["photos_missing"]) == []
    return {"id": fid, "topics": topics, "meta": meta}

