"""Every place an IMU frame can be lost is counted under one name in the daemon's health.

- ``imu.dropped``: frames the sensor sent that never reached the parser (its counter jumped: the
  line, or the OS's serial buffer overrun while the reader was starved);
- ``imu.bad_frames``: frames that arrived corrupt and were resynchronised past;
- ``imu.recorder_dropped``: IMU messages (``/imu``, ``/imu/raw``) the recorder refused (its queue
  full while the disk stalled, or it stopped); ``recorder.dropped`` counts every topic and
  ``recorder.dropped_by_topic`` says which.

A real recorder with a stalled disk (its queue fills), and the real daemon with its simulated IMU
(the health it publishes over zenoh), read back as the bench reads them.
"""

from __future__ import annotations

import threading
from pathlib import Path

from slopemap.core.schemas import encode_json, health_channel, imu_sample_channel, raw_bytes_channel
from slopemap.daemon import recorder as recorder_module
from slopemap.daemon.recorder import McapRecorder
from slopemap.daemon.monitor import ClientSettings, Monitor
from slopemap.daemon.publisher import KeySpace
from slopemap.daemon.service import imu_recorder_dropped
from slopemap.drivers.sim.imu import SimImuSettings, SimulatedImu

from harness.config import zenoh_site_config
from harness.daemon import Daemon
from harness.net import free_tcp_port, free_udp_port
from harness.timing import wait_for


def test_a_full_recorder_queue_counts_the_imu_frames_it_lost_by_topic(tmp_path: Path, monkeypatch) -> None:
    gate = threading.Event()
    original = recorder_module.Writer.add_message

    def stalled(self, *args, **kwargs):
        gate.wait(10)  # a disk that hangs: the queue fills
        return original(self, *args, **kwargs)

    monkeypatch.setattr(recorder_module.Writer, "add_message", stalled)
    rec = McapRecorder(tmp_path, prefix="drops", queue_size=50)
    imu = rec.add_channel(imu_sample_channel("/imu"))
    raw = rec.add_channel(raw_bytes_channel("/imu/raw"))
    health = rec.add_channel(health_channel())
    rec.start()
    try:
        lost = {"/imu": 0, "/imu/raw": 0, "/daemon/health": 0}
        for i in range(300):
            for ch, topic, data in ((imu, "/imu", encode_json({"counter": i})), (raw, "/imu/raw", b"\x00" * 8),
                                    (health, "/daemon/health", encode_json({"i": i}))):
                if not rec.write(ch, i + 1, data):
                    lost[topic] += 1
        snap = rec.snapshot()
    finally:
        gate.set()
        rec.stop()
    assert lost["/imu"] > 0 and lost["/imu/raw"] > 0
    assert snap.dropped == sum(lost.values())
    assert {t: n for t, n in snap.dropped_by_topic.items()} == {t: n for t, n in lost.items() if n}
    assert imu_recorder_dropped(snap) == lost["/imu"] + lost["/imu/raw"]


def test_the_daemon_publishes_its_imu_loss_counters_in_its_health(tmp_path: Path) -> None:
    link = tmp_path / "imu.pty"
    tcp = free_tcp_port()
    cfg = zenoh_site_config(tmp_path, "drops", free_udp_port(), tcp, link)
    imu = SimulatedImu(link, SimImuSettings()).start()
    daemon = Daemon(cfg)
    mon = None
    try:
        assert daemon.wait_for("event=daemon.ready"), daemon.log()
        mon = Monitor(KeySpace.for_site_or_prefix("drops"), ClientSettings((f"tcp/127.0.0.1:{tcp}",))).open()
        wait_for(lambda: mon.state.health and (mon.state.health.get("imu") or {}).get("imu_samples"), 30,
                 "a health message with IMU samples")
        h = mon.state.health
        assert h["imu"]["dropped"] == 0 and h["imu"]["bad_frames"] == 0 and h["imu"]["recorder_dropped"] == 0
        assert h["recorder"]["dropped"] == 0 and h["recorder"]["dropped_by_topic"] == {}
        assert "0 drops" in mon.state.render()
    finally:
        if mon is not None:
            mon.close()
        imu.stop()
        if daemon.proc.poll() is None:
            daemon.terminate()
        if daemon.proc.poll() is None:
            daemon.kill()
