"""The simulated UAV, seen from a plain pymavlink ground station over real UDP on 127.0.0.1."""

from __future__ import annotations

import socket
import struct
import threading
import time
from contextlib import contextmanager
from typing import Iterator

import pytest

from slopemap.drivers.mavlink.mav import mavlink, mavutil
from slopemap.drivers.sim.faults import LinkFaults
from slopemap.drivers.sim.uav import (
    PlannedCapture,
    SimulatedUav,
    UavMission,
    Waypoint,
    euler_to_quaternion,
    survey_mission,
)

from harness.net import free_udp_port
from harness.timing import wait_for

HOME = (47.3977, 8.5456, 488.0)
FAST = {"HEARTBEAT": 20.0, "EXTENDED_SYS_STATE": 20.0}


def wp(t: float, rel: float, north_m: float = 0.0, yaw: float = 0.0) -> Waypoint:
    lat, lon, alt = HOME
    return Waypoint(t, lat + north_m / 111_195.0, lon, alt + rel, rel, yaw)


def hop_mission() -> UavMission:
    """Arm at 0.5 s, climb 1–2 s, fly north 2–4 s taking 3 photos, descend 4–5 s, disarm 0.5 s later."""
    path = [wp(0, 0), wp(1, 0), wp(2, 5), wp(4, 5, 20), wp(5, 0, 20)]
    caps = [PlannedCapture(t, f"IMG_{i + 1:04d}.JPG", bytes([i]) * 300) for i, t in enumerate((2.5, 3.0, 3.5))]
    return UavMission(path, caps, arm_t_s=0.5, disarm_delay_s=0.5)


def parked_mission(captures: list[PlannedCapture] = (), disarm_t_s: float = 1000.0) -> UavMission:
    """On the ground, armed from t=0, for tests that need a steady vehicle rather than a flight."""
    return UavMission([wp(0, 0)], captures, arm_t_s=0.0, disarm_t_s=disarm_t_s)


@contextmanager
def flying(mission: UavMission, **kwargs) -> Iterator[tuple[SimulatedUav, object]]:
    """A started vehicle sending to a pymavlink ``udpin`` ground station, which has heard it once."""
    port = free_udp_port()
    ground = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    uav = SimulatedUav(f"udpout:127.0.0.1:{port}", mission, **kwargs)
    uav.start()
    try:
        assert ground.recv_match(type="HEARTBEAT", blocking=True, timeout=2.0) is not None
        yield uav, ground
    finally:
        uav.stop()
        ground.close()


def collect(ground, seconds: float, types=None, until=None) -> list[tuple[float, object]]:
    """(arrival monotonic time, message) for `seconds`, or until `until(msg)` is true."""
    out: list[tuple[float, object]] = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = ground.recv_match(type=types, blocking=True, timeout=min(0.05, left))
        if msg is None or msg.get_type() == "BAD_DATA":
            continue
        out.append((time.monotonic(), msg))
        if until is not None and until(msg):
            break
    return out


def command(ground, component: int, cmd: int, p1: float = 0.0, p2: float = 0.0):
    """Send COMMAND_LONG to system 1 and return its COMMAND_ACK."""
    ground.mav.command_long_send(1, component, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
    got = collect(ground, 2.0, "COMMAND_ACK", until=lambda m: m.command == cmd)
    assert got and got[-1][1].command == cmd, "no COMMAND_ACK"
    return got[-1][1]


def dedup(values: list) -> list:
    return [v for i, v in enumerate(values) if i == 0 or v != values[i - 1]]


# -- a whole (short) flight -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def hop_flight():
    """Everything a ground station hears during the hop flight at 4× speed, until after disarm."""
    with flying(hop_mission(), time_scale=4.0, stream_rates_hz=FAST) as (uav, ground):
        got = collect(ground, 5.0, until=lambda m: not uav.armed and uav.wait_until_disarmed(0))
        got += collect(ground, 0.3)
    return uav, [m for _, m in got]


def test_heartbeat_armed_flag_goes_disarmed_armed_disarmed(hop_flight):
    uav, msgs = hop_flight
    beats = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert all(b.type == mavlink.MAV_TYPE_QUADROTOR and b.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
               for b in beats)
    assert dedup([bool(b.base_mode & 128) for b in beats]) == [False, True, False]
    assert dedup([b.system_status for b in beats]) == [mavlink.MAV_STATE_STANDBY, mavlink.MAV_STATE_ACTIVE,
                                                       mavlink.MAV_STATE_STANDBY]
    assert uav.wait_until_disarmed(0) and not uav.armed


def test_landed_state_follows_takeoff_and_landing(hop_flight):
    _, msgs = hop_flight
    states = [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    assert dedup(states) == [mavlink.MAV_LANDED_STATE_ON_GROUND, mavlink.MAV_LANDED_STATE_TAKEOFF,
                             mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_LANDING,
                             mavlink.MAV_LANDED_STATE_ON_GROUND]


def test_camera_broadcasts_one_capture_per_planned_photo(hop_flight):
    uav, msgs = hop_flight
    mission = uav.mission
    caps = [m for m in msgs if m.get_type() == "CAMERA_IMAGE_CAPTURED"]
    assert [c.image_index for c in caps] == [0, 1, 2]
    assert all(c.get_srcComponent() == 100 and c.capture_result == 1 for c in caps)
    assert [c.file_url for c in caps] == [f"mftp://[;comp=100]/DCIM/IMG_{i:04d}.JPG" for i in (1, 2, 3)]
    for c, planned in zip(caps, mission.captures):
        pose = mission.pose_at(planned.t_s)
        assert c.lat == round(pose.lat_deg * 1e7) and c.lon == round(pose.lon_deg * 1e7)
        assert c.alt == round(pose.alt_amsl_m * 1000) and c.relative_alt == 5000
        assert c.q == pytest.approx(list(euler_to_quaternion(0, -90, 0)), abs=1e-6)
        assert abs(c.time_utc / 1e6 - time.time()) < 10
    assert [c.time_boot_ms for c in caps] == sorted(c.time_boot_ms for c in caps)
    status = [m for m in msgs if m.get_type() == "CAMERA_CAPTURE_STATUS"]
    assert status and status[-1].image_count == 3
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 100 and m.type == mavlink.MAV_TYPE_CAMERA
               for m in msgs)
    assert uav.captures_taken == 3 and uav.captures_sent == 3


def test_autopilot_streams_telemetry(hop_flight):
    _, msgs = hop_flight
    kinds = {m.get_type() for m in msgs if m.get_srcComponent() == 1}
    assert {"SYS_STATUS", "SYSTEM_TIME", "BATTERY_STATUS", "GLOBAL_POSITION_INT", "GPS_RAW_INT",
            "ATTITUDE"} <= kinds
    rel = [m.relative_alt for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
    assert max(rel) == pytest.approx(5000, abs=300) and rel[0] == 0 and rel[-1] == 0


# -- variants ---------------------------------------------------------------------------------------

def test_no_extended_sys_state_when_the_autopilot_does_not_stream_it():
    with flying(parked_mission(), stream_extended_sys_state=False, autopilot=mavlink.MAV_AUTOPILOT_GENERIC,
                stream_rates_hz={"HEARTBEAT": 20.0}) as (_, ground):
        ack = command(ground, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                      mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 100_000)
        assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
        msgs = [m for _, m in collect(ground, 0.5)]
    assert not [m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
    beats = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]
    assert len(beats) >= 5 and all(b.autopilot == mavlink.MAV_AUTOPILOT_GENERIC for b in beats)


def test_missed_capture_is_resent_on_request_message():
    caps = [PlannedCapture(t, f"IMG_{i + 1:04d}.JPG", b"x" * 10) for i, t in enumerate((0.2, 0.4, 0.6))]
    with flying(parked_mission(caps), time_scale=2.0, miss_capture_messages={1}) as (uav, ground):
        got = collect(ground, 2.0, "CAMERA_IMAGE_CAPTURED", until=lambda m: m.image_index == 2)
        assert [m.image_index for _, m in got] == [0, 2]
        assert uav.captures_taken == 3
        ack = command(ground, 100, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED, 1)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.get_srcComponent() == 100
        again = collect(ground, 1.0, "CAMERA_IMAGE_CAPTURED", until=lambda m: True)
        assert again and again[0][1].image_index == 1
        assert again[0][1].file_url == "mftp://[;comp=100]/DCIM/IMG_0002.JPG"
        ack = command(ground, 100, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_IMAGE_CAPTURED, 7)
        assert ack.result == mavlink.MAV_RESULT_FAILED
        ack = command(ground, 100, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_CAMERA_INFORMATION)
        info = collect(ground, 1.0, "CAMERA_INFORMATION", until=lambda m: True)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and info and info[0][1].resolution_h == 5472


def test_set_message_interval_changes_global_position_rate():
    def rate(ground, seconds: float) -> float:
        return len(collect(ground, seconds, "GLOBAL_POSITION_INT")) / seconds

    with flying(parked_mission()) as (_, ground):
        collect(ground, 0.1)
        assert 3.5 <= rate(ground, 1.0) <= 6.5  # the default 5 Hz
        ack = command(ground, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                      mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert 17 <= rate(ground, 1.0) <= 23
        command(ground, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1)
        collect(ground, 0.1)
        assert rate(ground, 0.5) == 0


def test_timesync_reply_reflects_the_uav_clock_offset():
    offset_s = -3600.25
    with flying(parked_mission(), clock_offset_s=offset_s) as (_, ground):
        ts1 = time.time_ns()
        ground.mav.timesync_send(0, ts1)
        got = collect(ground, 2.0, "TIMESYNC", until=lambda m: m.ts1 == ts1)
        now = time.time_ns()
        assert got and got[-1][1].ts1 == ts1
        estimate_ns = got[-1][1].tc1 - (ts1 + now) // 2
        assert abs(estimate_ns - offset_s * 1e9) < 20e6
        st = collect(ground, 2.0, "SYSTEM_TIME", until=lambda m: True)
        assert abs(st[0][1].time_unix_usec / 1e6 - time.time() - offset_s) < 0.1


def test_link_drop_silences_the_vehicle_for_its_duration():
    # Mission seconds 1..3 at 2× speed: a 1 s silence from 0.5 s after start.
    with flying(parked_mission(), time_scale=2.0, stream_rates_hz={"HEARTBEAT": 20.0}) as (uav, ground):
        uav.link_drop(1.0, 2.0)
        times = [t for t, _ in collect(ground, 2.0)]
        ack = command(ground, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED  # the link is back both ways
    gap = max(b - a for a, b in zip(times, times[1:]))
    assert 0.9 <= gap <= 1.15
    assert uav.stats.dropped_out > 0


def test_packet_loss_applies_to_outgoing_datagrams():
    faults = LinkFaults(loss=0.5, seed=3)
    with flying(parked_mission(), faults=faults, stream_rates_hz={"HEARTBEAT": 50.0}) as (uav, ground):
        got = collect(ground, 1.0)
    stats = uav.stats
    assert 0.3 < stats.dropped_out / (stats.dropped_out + stats.sent) < 0.7
    assert 0.3 * stats.sent < len(got) <= stats.sent


def test_garbage_datagrams_are_counted_and_ignored():
    with flying(parked_mission()) as (uav, ground):
        collect(ground, 0.05)
        junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for data in (b"\xfd\x09\x00\x00garbage", bytes(range(256)), b"\xfe"):
            junk.sendto(data, ("127.0.0.1", uav.local_address[1]))
        junk.close()
        ts1 = time.time_ns()
        ground.mav.timesync_send(0, ts1)
        assert collect(ground, 2.0, "TIMESYNC", until=lambda m: m.ts1 == ts1)
    assert uav.stats.bad_data > 0


# -- FTP --------------------------------------------------------------------------------------------

FTP_HEADER = struct.Struct("<HBBBBBxI")
OP_TERMINATE, OP_OPEN_RO, OP_READ, OP_BURST, ACK, NAK = 1, 4, 5, 15, 128, 129
NAK_EOF, NAK_NOT_FOUND = 6, 10


class FtpProbe:
    """Bare FILE_TRANSFER_PROTOCOL requests to the camera, one at a time (no client library)."""

    def __init__(self, ground):
        self.ground = ground
        self.seq = 0

    def send(self, opcode: int, session: int = 0, size: int = 0, offset: int = 0, data: bytes = b"") -> None:
        self.seq += 1
        payload = FTP_HEADER.pack(self.seq, session, opcode, size, 0, 0, offset) + data
        self.ground.mav.file_transfer_protocol_send(0, 1, 100, list(payload.ljust(251, b"\0")))

    def replies(self, whole_burst: bool = False, seconds: float = 2.0):
        """Decoded replies (seq, session, opcode, size, req_opcode, burst_complete, offset, data) up to
        the last of a reply or burst (with `whole_burst`, up to the NAK that ends the file)."""
        def decode(m):
            raw = bytes(m.payload)
            seq, sess, op, size, req, bc, off = FTP_HEADER.unpack_from(raw)
            return seq, sess, op, size, req, bc, off, raw[12:12 + size]

        def last(m) -> bool:
            _, _, op, _, req, bc, _, _ = decode(m)
            return op == NAK or (not whole_burst and (bool(bc) or req != OP_BURST))

        got = collect(self.ground, seconds, "FILE_TRANSFER_PROTOCOL", until=last)
        return [decode(m) for _, m in got]

    def request(self, opcode: int, **kw):
        self.send(opcode, **kw)
        got = self.replies()
        assert got, f"no reply to opcode {opcode}"
        return got[-1]


def test_ftp_open_and_read_returns_the_photo_bytes():
    photo = bytes(range(256)) * 4 + b"tail"  # 1028 bytes: four full reads and a short one
    caps = [PlannedCapture(0.05, "IMG_0001.JPG", photo), PlannedCapture(500.0, "IMG_0002.JPG", b"later")]
    with flying(parked_mission(caps)) as (uav, ground):
        collect(ground, 0.1)
        ftp = FtpProbe(ground)
        path = b"/DCIM/IMG_0001.JPG"
        _, session, op, _, _, _, _, data = ftp.request(OP_OPEN_RO, size=len(path), data=path)
        assert op == ACK and struct.unpack("<I", data[:4])[0] == len(photo)
        got = bytearray()
        while True:
            _, _, op, _, _, _, offset, data = ftp.request(OP_READ, session=session, size=239, offset=len(got))
            if op == NAK:
                assert data[0] == NAK_EOF
                break
            assert offset == len(got)
            got += data
        assert bytes(got) == photo
        assert ftp.request(OP_TERMINATE, session=session)[2] == ACK
        # A photo not yet taken is not on the card.
        later = b"/DCIM/IMG_0002.JPG"
        _, _, op, _, _, _, _, data = ftp.request(OP_OPEN_RO, size=len(later), data=later)
        assert op == NAK and data[0] == NAK_NOT_FOUND
    assert uav.stats.ftp_requests >= 8


def test_ftp_burst_read_streams_the_whole_photo():
    photo = survey_mission(1, photo_size_range=(20_000, 20_000), seed=5).captures[0].data
    with flying(parked_mission([PlannedCapture(0.0, "IMG_0001.JPG", photo)])) as (_, ground):
        collect(ground, 0.1)
        ftp = FtpProbe(ground)
        path = b"/DCIM/IMG_0001.JPG"
        session = ftp.request(OP_OPEN_RO, size=len(path), data=path)[1]
        ftp.send(OP_BURST, session=session, size=239, offset=0)
        got = bytearray()
        for _, _, op, _, req, _, offset, data in ftp.replies(whole_burst=True):
            if op == NAK:
                assert data[0] == NAK_EOF
                break
            assert req == OP_BURST and offset == len(got)
            got += data
    assert bytes(got) == photo


# -- the mission and the vehicle itself -------------------------------------------------------------

def test_survey_mission_is_a_deterministic_short_flight_of_jpeg_like_photos():
    m = survey_mission(20, seed=1)
    assert len(m.captures) == 20 and 15.0 <= m.end_t_s <= 25.0
    assert all(50_000 <= len(c.data) <= 200_000 for c in m.captures)
    assert all(c.data[:2] == b"\xff\xd8" and c.data[-2:] == b"\xff\xd9" for c in m.captures)
    assert [c.data for c in survey_mission(20, seed=1).captures] == [c.data for c in m.captures]
    assert m.captures[0].data != survey_mission(20, seed=2).captures[0].data
    assert all(m.landed_state_at(c.t_s) == mavlink.MAV_LANDED_STATE_IN_AIR for c in m.captures)
    assert m.arm_t_s < m.takeoff_t_s < m.captures[0].t_s and m.captures[-1].t_s < m.touchdown_t_s < m.end_t_s


def test_mission_rejects_a_path_that_takes_off_before_arming():
    with pytest.raises(ValueError, match="before arming"):
        UavMission([wp(0, 0), wp(1, 5), wp(2, 0)], arm_t_s=1.5)


def test_stop_ends_every_thread():
    before = set(threading.enumerate())
    uav = SimulatedUav(free_udp_port(), parked_mission())
    uav.start()
    wait_for(lambda: len(set(threading.enumerate()) - before) >= 3, 1.0, "the simulated UAV's threads")
    assert len(set(threading.enumerate()) - before) == 3
    uav.stop()
    assert set(threading.enumerate()) <= before
