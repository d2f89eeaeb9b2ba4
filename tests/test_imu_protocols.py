"""IMU protocol parsers and the simulated IMU's encoders: known answers, faults, and properties."""

from __future__ import annotations

import math
import struct
from functools import reduce
from operator import xor

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from slopemap.drivers.imu.autodetect import LOCK_AFTER, AutoDetectParser
from slopemap.drivers.imu.parser import ImuParser
from slopemap.drivers.imu.protocols import PROTOCOLS, make_parser
from slopemap.drivers.imu.rt_ascii import MAX_LINE_BYTES, RtAsciiParser
from slopemap.drivers.imu.rt_binary import RtBinaryParser
from slopemap.drivers.imu.vectornav import VectorNavParser
from slopemap.drivers.imu.witmotion import WitMotionParser
from slopemap.drivers.sim.imu_frames import ENCODER_NAMES, ImuTruth, make_encoder

PARSER_FOR = {"rt-usb": "rt-binary", "rt-bt": "rt-binary", "rt-ascii": "rt-ascii",
              "witmotion": "witmotion", "vectornav": "vectornav"}

KNOWN_USB_FRAME = bytes.fromhex("ff ff 52 54 39 41 12 00 00 00 00 00 00 08 38 05 a4 00 5c ff 00 00 c8 00 9c ff d4 fe")

LEVEL = ImuTruth(gyro_dps=(1.0, -2.0, 0.5), accel_g=(0.01, -0.02, 0.99), mag_ut=(30.0, -15.0, -45.0),
                 temperature_c=24.0, euler_deg=(1.5, -2.5, 170.0))


def truths(n: int) -> list[ImuTruth]:
    """A deterministic, varied sequence of measurements."""
    return [ImuTruth(gyro_dps=(10.0 * math.sin(k), -5.0 + k, 0.25 * k),
                     accel_g=(0.1 * math.cos(k), 0.05 * k, 1.0 - 0.01 * k),
                     mag_ut=(30.0 - k, -15.0 + 0.5 * k, -45.0),
                     temperature_c=20.0 + 0.1 * k,
                     euler_deg=(k - 5.0, 2.0 * k - 10.0, 10.0 * k - 170.0)) for k in range(n)]


def encode_frames(encoder_name: str, n: int, **kw) -> list[bytes]:
    enc = make_encoder(encoder_name, **kw)
    return [enc.encode(t) for t in truths(n)]


def parse(parser_name: str, data: bytes):
    p = make_parser(parser_name)
    return p.feed(data), p


def feed_pieces(parser: ImuParser, pieces):
    out = []
    for piece in pieces:
        out += parser.feed(piece)
    return out


def approx3(v, expected, tol):
    assert v is not None
    assert v == pytest.approx(expected, abs=tol)


def next_usb_frame_start(counter: int) -> bytes:
    """The first bytes of the frame that follows: what confirms an unlocked RT frame."""
    return bytes.fromhex("ff ff 52 54 39 41 12") + bytes([counter])


# --- RT binary -------------------------------------------------------------------------------------


def test_rt_binary_frame_decodes_known_values():
    p = RtBinaryParser()
    assert p.feed(KNOWN_USB_FRAME) == []  # alone and unlocked: not trusted yet
    [s] = p.feed(next_usb_frame_start(1))
    assert s.protocol == "rt-usb"
    assert s.accel_g == pytest.approx((0.0, 0.0, 1.0), abs=1e-12)
    assert s.gyro_dps == pytest.approx((10.0, -10.0, 0.0), abs=1e-12)
    assert s.mag_ut == pytest.approx((30.0, -15.0, -45.0), abs=1e-12)
    assert s.temperature_c == pytest.approx(25.0, abs=0.01)
    assert s.counter == 0
    assert s.battery_v is None
    assert s.raw == KNOWN_USB_FRAME
    assert p.stats.frames == 1 and p.stats.bad_frames == 0 and p.stats.discarded_bytes == 0


def _with_fields(frame: bytes, *, product_id: bytes | None = None, firmware: int | None = None,
                 counter: int | None = None, battery_raw: int | None = None) -> bytes:
    f = bytearray(frame)
    if product_id is not None:
        f[4:6] = product_id
    if firmware is not None:
        f[6] = firmware
    if counter is not None:
        f[7] = counter
    if battery_raw is not None:
        f += struct.pack("<H", battery_raw)
    return bytes(f)


def test_rt_bt_frame_scales_by_product_id():
    # Firmware byte 0x02 would mean the old scales on a USB unit; the BT id overrides it.
    bt = [_with_fields(KNOWN_USB_FRAME, product_id=b"\x39\x43", firmware=0x02, counter=c, battery_raw=4 * 13107)
          for c in (0, 1)]
    out, p = parse("rt-binary", b"".join(bt))
    assert len(out) == 2
    s = out[0]
    assert s.protocol == "rt-bt"
    assert len(s.raw) == 30
    assert s.mag_ut == pytest.approx((30.0, -15.0, -45.0))
    assert s.temperature_c == pytest.approx(25.0, abs=0.01)
    assert s.battery_v == pytest.approx(4.0)
    assert p.stats.bad_frames == 0


def test_rt_bt_frame_needs_firmware_byte_2():
    bt = [_with_fields(KNOWN_USB_FRAME, product_id=b"\x39\x43", firmware=0x12, counter=c, battery_raw=0)
          for c in range(3)]
    out, p = parse("rt-binary", b"".join(bt))
    assert out == []
    assert p.stats.bad_frames == 3


def test_rt_firmware5_uses_old_scales():
    frames = [_with_fields(KNOWN_USB_FRAME, firmware=5, counter=c) for c in (0, 1)]
    s = parse("rt-binary", b"".join(frames))[0][0]
    assert s.mag_ut == pytest.approx((60.0, -30.0, -90.0))
    assert s.temperature_c == pytest.approx(1336 / 340 + 35)
    frames6 = [_with_fields(KNOWN_USB_FRAME, firmware=6, counter=c) for c in (0, 1)]
    s6 = parse("rt-binary", b"".join(frames6))[0][0]
    assert s6.mag_ut == pytest.approx((30.0, -15.0, -45.0))
    assert s6.temperature_c == pytest.approx(1336 / 333.87 + 21)


def test_rt_counter_gap_counts_dropped_frames():
    enc = make_encoder("rt-usb", start_counter=253)
    t = truths(1)[0]
    data = enc.encode(t) + enc.encode(t)     # 253, 254
    enc.skip()                               # 255 lost
    data += enc.encode(t) + enc.encode(t)    # 0, 1: the gap spans the wrap
    enc.skip(), enc.skip()                   # 2, 3 lost
    data += enc.encode(t) + enc.encode(t)    # 4, 5
    out, p = parse("rt-binary", data)
    assert [s.counter for s in out] == [253, 254, 0, 1, 4, 5]
    assert p.stats.dropped == 3
    assert p.stats.frames == 6 and p.stats.bad_frames == 0


def test_rt_counter_wrap_without_gap_drops_nothing():
    out, p = parse("rt-binary", b"".join(encode_frames("rt-usb", 6, start_counter=253)))
    assert [s.counter for s in out] == [253, 254, 255, 0, 1, 2]
    assert p.stats.dropped == 0


def test_rt_random_header_in_garbage_is_not_emitted():
    # A header, a valid id and plausible firmware inside garbage: nothing confirms it.
    fake = b"\xff\xffRT\x39\x41\x12\x07" + bytes(range(20))
    out, p = parse("rt-binary", b"\x00" * 5 + fake + b"\x01\x02" * 20)
    assert out == []
    assert p.stats.frames == 0


def test_rt_unconfirmed_candidates_count_as_bad_frames():
    fake = [b"\xff\xffRT\x39\x41\x12" + bytes([c]) + bytes(20) for c in (7, 99)]
    real = encode_frames("rt-usb", 3)
    out, p = parse("rt-binary", fake[0] + b"\x01" * 9 + fake[1] + b"\x02" * 9 + b"".join(real))
    assert out == parse("rt-binary", b"".join(real))[0]
    assert p.stats.bad_frames == 2
    assert p.stats.discarded_bytes == 2 * 28 + 2 * 9


def test_rt_frame_with_other_firmware_byte_is_rejected_once_locked():
    frames = encode_frames("rt-usb", 5)
    frames[2] = _with_fields(frames[2], firmware=0x05)  # one corrupted firmware byte
    out, p = parse("rt-binary", b"".join(frames))
    assert [s.counter for s in out] == [0, 1, 3, 4]
    assert p.stats.bad_frames == 1
    assert p.stats.dropped == 1


def test_rt_frame_garbage_frame_recovers_both_frames():
    f = encode_frames("rt-usb", 2)
    out, p = parse("rt-binary", b"junk" + f[0] + b"\x00garbage\x13" + f[1])
    assert [s.counter for s in out] == [0, 1]
    assert p.stats.bad_frames == 0


def test_rt_reset_forgets_counter_history():
    f = encode_frames("rt-usb", 6)
    p = RtBinaryParser()
    assert len(p.feed(b"".join(f[:3]))) == 3
    p.reset()
    assert len(p.feed(b"".join(f[5:]) + next_usb_frame_start(6))) == 1
    assert p.stats.dropped == 0


# --- RT ASCII --------------------------------------------------------------------------------------


def test_rt_ascii_line_decodes_known_values():
    line = b"7,0.017453293,-0.034906585,0,0.0,-0.5,1.0,30,-15.5,-45,25.5\r\n"
    [s], p = parse("rt-ascii", line)
    assert s.protocol == "rt-ascii"
    assert s.counter == 7
    assert s.gyro_dps == pytest.approx((1.0, -2.0, 0.0), abs=1e-6)
    assert s.accel_g == (0.0, -0.5, 1.0)
    assert s.mag_ut == (30.0, -15.5, -45.0)
    assert s.temperature_c == 25.5
    assert s.raw == line.rstrip()


@pytest.mark.parametrize("eol", [b"\r\n", b"\n", b"\r", b"\n\r"])
def test_rt_ascii_tolerates_any_line_end(eol):
    lines = [f"{c},0,0,0,0,0,1,0,0,0,20".encode() for c in range(3)]
    out, p = parse("rt-ascii", eol.join(lines) + eol)
    assert [s.counter for s in out] == [0, 1, 2]
    assert p.stats.bad_frames == 0


@pytest.mark.parametrize("bad", [
    b"1,0,0,0,0,0,1,0,0,0",            # 10 fields
    b"1,0,0,0,0,0,1,0,0,0,20,5",       # 12 fields
    b"1,0,0,nan,0,0,1,0,0,0,20",       # float() would take it
    b"1,0,0,1e999,0,0,1,0,0,0,20",     # not finite
    b"x1,0,0,0,0,0,1,0,0,0,20",
    b"-1,0,0,0,0,0,1,0,0,0,20",        # the counter is unsigned
    b"\xff\xfe\x00",
])
def test_rt_ascii_bad_line_counts_bad_frame(bad):
    out, p = parse("rt-ascii", bad + b"\r\n" + b"2,0,0,0,0,0,1,0,0,0,20\r\n")
    assert [s.counter for s in out] == [2]
    assert p.stats.bad_frames == 1


def test_rt_ascii_counter_gap_counts_dropped_frames_with_uint8_wrap():
    lines = [f"{c},0,0,0,0,0,1,0,0,0,20\r\n".encode() for c in (253, 254, 0, 1, 4)]
    out, p = parse("rt-ascii", b"".join(lines))
    assert len(out) == 5
    assert p.stats.dropped == 1 + 2


def test_rt_ascii_binary_stream_cannot_grow_the_buffer():
    p = RtAsciiParser()
    for _ in range(50):
        assert p.feed(b"\xff\xffRT\x39\x41" * 50) == []
        assert len(p._buf) <= MAX_LINE_BYTES
    # What follows is still the over-long line, however much it looks like a line of its own.
    tail = b"9,0,0,0,0,0,1,0,0,0,20"
    [s] = p.feed(tail + b"\r\n3,0,0,0,0,0,1,0,0,0,20\r\n")
    assert s.counter == 3
    assert p.stats.bad_frames == 1  # the whole over-long "line" is one bad frame
    assert p.stats.discarded_bytes == 50 * 300 + len(tail)
    whole, p_whole = parse("rt-ascii", b"\xff\xffRT\x39\x41" * 50 * 50 + tail + b"\r\n3,0,0,0,0,0,1,0,0,0,20\r\n")
    assert whole == [s] and p_whole.stats == p.stats


# --- WitMotion -------------------------------------------------------------------------------------


def wit_packet(ptype: int, words) -> bytes:
    head = bytes([0x55, ptype]) + struct.pack("<4h", *words)
    return head + bytes([sum(head) & 0xFF])


def test_witmotion_packets_decode_known_values():
    group = (wit_packet(0x51, (0, 0, 2048, 2500))        # 1 g on z, 25.00 degC
             + wit_packet(0x52, (256, -256, 0, 0))       # 15.625 deg/s
             + wit_packet(0x53, (4096, -2048, 16384, 0))  # 22.5, -11.25, 90 deg
             + wit_packet(0x54, (300, -150, -450, 2500)))  # 30, -15, -45 uT (assumed 0.1 uT/LSB)
    assert group[:11] == bytes.fromhex("55 51 00 00 00 00 00 08 c4 09") + bytes([0x7b])
    [s], p = parse("witmotion", group + group[:2])
    assert s.protocol == "witmotion"
    assert s.accel_g == (0.0, 0.0, 1.0)
    assert s.temperature_c == 25.0
    assert s.gyro_dps == (15.625, -15.625, 0.0)
    assert s.device_euler_deg == (22.5, -11.25, 90.0)
    assert s.mag_ut == pytest.approx((30.0, -15.0, -45.0))
    assert s.counter is None
    assert s.raw == group
    assert p.stats.frames == 1


@pytest.mark.parametrize("packet", range(4))  # accel, gyro, angle, mag
def test_witmotion_checksum_rejected(packet):
    groups = encode_frames("witmotion", 4)
    corrupt = bytearray(groups[1])
    corrupt[11 * packet + 3] ^= 0x40  # a data byte; the packet's sum no longer matches
    out, p = parse("witmotion", groups[0] + bytes(corrupt) + groups[2] + groups[3])
    clean = parse("witmotion", b"".join(groups))[0]
    assert p.stats.bad_frames == 1
    if packet < 2:
        assert out == [clean[0], clean[2], clean[3]]  # no acceleration or no rate: no sample
    else:
        assert out[0] == clean[0] and out[2:] == clean[2:]
        assert out[1].accel_g == clean[1].accel_g and out[1].gyro_dps == clean[1].gyro_dps
        assert (out[1].device_euler_deg is None) == (packet == 2)
        assert (out[1].mag_ut is None) == (packet == 3)


def test_witmotion_group_of_accel_and_gyro_only_closes_on_restart():
    g = wit_packet(0x51, (0, 0, 2048, 2000)) + wit_packet(0x52, (1, 2, 3, 0))
    p = WitMotionParser()
    assert len(p.feed(g * 3)) == 2  # the third group may still get more packets
    [s] = p.feed(g[:11])
    assert s.mag_ut is None and s.device_euler_deg is None


def test_witmotion_learns_a_longer_group():
    quaternion = wit_packet(0x59, (32767, 0, 0, 0))
    groups = [g + quaternion for g in encode_frames("witmotion", 3)]
    out, p = parse("witmotion", b"".join(groups))
    assert len(out) == 3
    assert out[2].raw == groups[2]  # once learned, the group ends at its last type


def test_witmotion_value_0x55_inside_data_does_not_confuse_resync():
    t = ImuTruth(gyro_dps=(0x5555 * 2000 / 32768, 0.0, 0.0), accel_g=(0x5551 * 16 / 32768, 0.0, 1.0),
                 mag_ut=(0.0, 0.0, 0.0), temperature_c=20.0, euler_deg=(0.0, 0.0, 0.0))
    enc = make_encoder("witmotion")
    groups = [enc.encode(t) for _ in range(4)]
    out, p = parse("witmotion", b"\x55\x51" + groups[0][5:] + b"".join(groups[1:]))
    assert len(out) == 3


def test_witmotion_checksum_valid_packet_in_garbage_needs_the_next_packet_behind_it():
    groups = encode_frames("witmotion", 3)
    fake_gyro = wit_packet(0x52, (16000, 16000, 16000, 0))
    # Garbage inside a group, holding a well-formed angular-rate packet that nothing follows.
    hit = groups[1][:11] + b"\x00" + fake_gyro + b"\x00" + groups[1][11:]
    out, p = parse("witmotion", groups[0] + hit + groups[2])
    assert out == parse("witmotion", b"".join(groups))[0]


# --- VectorNav -------------------------------------------------------------------------------------


def vn_sentence(body: str, checksum: int | None = None) -> bytes:
    cs = reduce(xor, body.encode(), 0) if checksum is None else checksum
    return f"${body}*{cs:02X}\r\n".encode()


VN_BODY = ("VNYMR,+010.000,-005.000,+002.500,+0.3000,-0.1500,+0.4500,"
           "+00.000,+00.000,-09.807,+0.017453,-0.034907,+0.000000")


def test_vectornav_sentence_decodes_known_values_in_sensor_axes():
    [s], p = parse("vectornav", vn_sentence(VN_BODY))
    assert s.protocol == "vectornav"
    assert s.device_euler_deg == (2.5, -5.0, 10.0)  # roll, pitch, yaw
    assert s.mag_ut == pytest.approx((30.0, -15.0, 45.0))
    # z down: a level unit at rest reads -1 g, and it is kept as such.
    assert s.accel_g == pytest.approx((0.0, 0.0, -1.0), abs=1e-4)
    assert s.gyro_dps == pytest.approx((1.0, -2.0, 0.0), abs=1e-3)
    assert s.temperature_c is None and s.counter is None


def test_vectornav_checksum():
    good = vn_sentence(VN_BODY)
    wrong = vn_sentence(VN_BODY, checksum=reduce(xor, VN_BODY.encode(), 0) ^ 0x01)
    lower = good.replace(good[-4:-2], good[-4:-2].lower())
    out, p = parse("vectornav", wrong + good + lower)
    assert len(out) == 2
    assert p.stats.bad_frames == 1


def test_vectornav_other_sentences_are_discarded_not_bad():
    other = vn_sentence("VNRRG,05,115200")
    out, p = parse("vectornav", other + vn_sentence(VN_BODY) + other)
    assert len(out) == 1
    assert p.stats.bad_frames == 0
    assert p.stats.discarded_bytes == 2 * len(other.rstrip())


def test_vectornav_sentence_with_missing_field_is_bad():
    body = VN_BODY.rsplit(",", 1)[0]
    out, p = parse("vectornav", vn_sentence(body) + vn_sentence(VN_BODY))
    assert len(out) == 1
    assert p.stats.bad_frames == 1


def test_vectornav_over_long_sentence_is_not_waited_for():
    data = b"$VNYMR," + b"1" * 300 + vn_sentence(VN_BODY)
    out, p = parse("vectornav", data)
    assert len(out) == 1
    assert p.stats.bad_frames == 1
    p2 = VectorNavParser()
    assert feed_pieces(p2, (data[i:i + 1] for i in range(len(data)))) == out
    assert p2.stats == p.stats


# --- all protocols ---------------------------------------------------------------------------------

GARBAGE = b"\x00\x13\xfe\xff\xffR noise \x55\x54\x00\x01 $GPGGA,1,2*00 \x39\x41"


@pytest.mark.parametrize("encoder_name", ENCODER_NAMES)
def test_encoder_round_trips_through_parser(encoder_name):
    frames = encode_frames(encoder_name, 10)
    out, p = parse(PARSER_FOR[encoder_name], b"".join(frames))
    assert len(out) == 10
    assert p.stats.bad_frames == 0 and p.stats.dropped == 0 and p.stats.discarded_bytes == 0
    assert [s.raw for s in out] == [f.rstrip(b"\r\n") for f in frames]


@pytest.mark.parametrize("encoder_name", ENCODER_NAMES)
def test_parser_resyncs_after_garbage(encoder_name):
    frames = encode_frames(encoder_name, 6)
    clean = parse(PARSER_FOR[encoder_name], b"".join(frames))[0]
    # A line protocol loses the line garbage runs into, so the garbage ends with a line end here.
    garbage = GARBAGE + b"\r\n"
    out, p = parse(PARSER_FOR[encoder_name], garbage + b"".join(frames[:3]) + garbage + b"".join(frames[3:]))
    assert out == clean
    assert p.stats.discarded_bytes > 0


@pytest.mark.parametrize("encoder_name", ENCODER_NAMES)
def test_frame_split_across_reads(encoder_name):
    data = b"".join(encode_frames(encoder_name, 5))
    whole, p_whole = parse(PARSER_FOR[encoder_name], data)
    p = make_parser(PARSER_FOR[encoder_name])
    assert feed_pieces(p, (data[i:i + 1] for i in range(len(data)))) == whole
    assert p.stats == p_whole.stats


@pytest.mark.parametrize("encoder_name", ENCODER_NAMES)
def test_truncated_frame_is_dropped_and_the_next_kept(encoder_name):
    frames = encode_frames(encoder_name, 5)
    clean = parse(PARSER_FOR[encoder_name], b"".join(frames))[0]
    cut = frames[2][:7]  # the frame's start survives, the rest was lost on the link
    out, p = parse(PARSER_FOR[encoder_name], b"".join(frames[:2]) + cut + b"".join(frames[3:]))
    if encoder_name == "rt-ascii":
        # The cut line lost its line end and runs into the next one: both are one bad line.
        assert out == [clean[0], clean[1], clean[4]]
    else:
        assert out == [clean[0], clean[1], clean[3], clean[4]]
    assert p.stats.bad_frames >= 1
    if encoder_name in ("rt-usb", "rt-bt", "rt-ascii"):
        assert p.stats.dropped == len(clean) - len(out)


@pytest.mark.parametrize("encoder_name", ENCODER_NAMES)
def test_incomplete_frame_at_the_end_waits_for_the_rest(encoder_name):
    frames = encode_frames(encoder_name, 4)
    data = b"".join(frames)
    whole = parse(PARSER_FOR[encoder_name], data)[0]
    p = make_parser(PARSER_FOR[encoder_name])
    first = p.feed(data[:-5])
    assert first == whole[:len(first)]
    assert first + p.feed(data[-5:]) == whole


# --- auto-detection and the registry ---------------------------------------------------------------


@pytest.mark.parametrize("encoder_name", ENCODER_NAMES)
def test_autodetect_locks_on_each_protocol(encoder_name):
    data = GARBAGE * 3 + b"".join(encode_frames(encoder_name, 20))
    direct = parse(PARSER_FOR[encoder_name], data)[0]
    auto = AutoDetectParser()
    assert auto.detected is None
    out = auto.feed(data)
    assert auto.detected == PARSER_FOR[encoder_name]
    assert out == direct  # nothing lost to detection
    assert auto.stats.frames == len(direct)
    assert auto.nominal_rate_hz == PROTOCOLS[PARSER_FOR[encoder_name]].nominal_rate_hz


@pytest.mark.parametrize("encoder_name", ENCODER_NAMES)
def test_autodetect_in_small_reads_loses_nothing(encoder_name):
    data = GARBAGE + b"".join(encode_frames(encoder_name, 12))
    direct = parse(PARSER_FOR[encoder_name], data)[0]
    auto = AutoDetectParser()
    assert feed_pieces(auto, (data[i:i + 3] for i in range(0, len(data), 3))) == direct
    assert auto.detected == PARSER_FOR[encoder_name]


def test_autodetect_needs_consecutive_good_frames():
    frames = encode_frames("rt-usb", LOCK_AFTER)
    auto = AutoDetectParser()
    assert auto.feed(b"".join(frames[:LOCK_AFTER - 1])) == []  # the last one is unconfirmed, too few
    assert auto.detected is None
    assert len(auto.feed(frames[-1] + next_usb_frame_start(LOCK_AFTER))) == LOCK_AFTER
    assert auto.detected == "rt-binary"


def test_autodetect_does_not_lock_while_bad_frames_interleave():
    good = [f"{c},0,0,0,0,0,1,0,0,0,20\r\n".encode() for c in range(40)]
    auto = AutoDetectParser()
    assert auto.feed(b"".join(g + b"1,2,3\r\n" for g in good)) == []
    assert auto.detected is None
    assert len(auto.feed(b"".join(good))) >= len(good)  # clean lines lock it
    assert auto.detected == "rt-ascii"


def test_autodetect_reset_keeps_the_detected_protocol():
    frames = encode_frames("vectornav", 8)
    auto = AutoDetectParser()
    assert len(auto.feed(b"".join(frames[:6]))) == 6
    auto.feed(frames[6][:20])
    auto.reset()  # the partial sentence is forgotten
    assert auto.feed(frames[6][20:] + frames[7]) == parse("vectornav", frames[7])[0]
    assert auto.detected == "vectornav"
    assert auto.stats.frames == 7


def test_autodetect_stays_undecided_on_garbage():
    auto = AutoDetectParser()
    assert auto.feed(GARBAGE * 100 + bytes(range(256)) * 10) == []
    assert auto.detected is None
    assert auto.stats.frames == 0


def test_make_parser_knows_every_protocol():
    assert set(PROTOCOLS) == {"auto", "rt-binary", "rt-ascii", "witmotion", "vectornav"}
    for name, cls in PROTOCOLS.items():
        p = make_parser(name)
        assert isinstance(p, cls) and p.name == name
    assert isinstance(make_parser("rt-ascii"), RtAsciiParser)
    assert isinstance(make_parser("vectornav"), VectorNavParser)


def test_make_parser_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="rt-binary.*rt-ascii.*witmotion.*vectornav"):
        make_parser("xsens")


def test_make_encoder_unknown_name_raises():
    with pytest.raises(ValueError, match="rt-usb"):
        make_encoder("xsens")


# --- properties ------------------------------------------------------------------------------------

PROPS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

finite = dict(allow_nan=False, allow_infinity=False)
vec = lambda lim: st.tuples(*[st.floats(-lim, lim, **finite)] * 3)  # noqa: E731
truth_st = st.builds(
    ImuTruth, gyro_dps=vec(250.0), accel_g=vec(3.0), mag_ut=vec(90.0), temperature_c=st.floats(-20.0, 60.0, **finite),
    euler_deg=st.tuples(st.floats(-179.9, 179.9, **finite), st.floats(-89.9, 89.9, **finite),
                        st.floats(-179.9, 179.9, **finite)))

# Pieces that look like the start of a frame of some protocol, so that garbage exercises resync.
protocolish = st.sampled_from([b"\xff\xffRT", b"\x39\x41\x12", b"\x39\x43\x02", b"\x55", b"\x55\x51", b"\x55\x53",
                               b"$VNYMR,", b"$VN", b",", b"*4F", b"\r\n", b"\n", b"12", b".5", b"-"])
garbage_st = st.lists(protocolish | st.binary(max_size=40), max_size=30).map(b"".join)

TOLERANCE = {  # half an LSB of each encoding
    "rt-usb": dict(gyro=0.5 / 16.4, accel=0.5 / 2048, mag=0.075, temp=0.5 / 333.87),
    "rt-bt": dict(gyro=0.5 / 16.4, accel=0.5 / 2048, mag=0.075, temp=0.5 / 333.87),
    "rt-ascii": dict(gyro=math.degrees(5e-7), accel=5e-7, mag=5e-4, temp=5e-3),
    "witmotion": dict(gyro=1000 / 32768, accel=8 / 32768, mag=0.05, temp=5e-3, euler=90 / 32768),
    "vectornav": dict(gyro=math.degrees(5e-7), accel=5e-4 / 9.80665, mag=5e-3, euler=5e-4),
}


@PROPS
@given(encoder_name=st.sampled_from(ENCODER_NAMES), ts=st.lists(truth_st, min_size=2, max_size=6))
def test_property_encoded_truth_decodes_within_quantisation(encoder_name, ts):
    enc = make_encoder(encoder_name)
    out, p = parse(PARSER_FOR[encoder_name], b"".join(enc.encode(t) for t in ts))
    assert len(out) == len(ts)
    tol = {k: v + 1e-9 for k, v in TOLERANCE[encoder_name].items()}
    for s, t in zip(out, ts):
        approx3(s.gyro_dps, t.gyro_dps, tol["gyro"])
        approx3(s.accel_g, t.accel_g, tol["accel"])
        approx3(s.mag_ut, t.mag_ut, tol["mag"])
        if "temp" in tol:
            assert s.temperature_c == pytest.approx(t.temperature_c, abs=tol["temp"])
        if "euler" in tol:
            approx3(s.device_euler_deg, t.euler_deg, tol["euler"])


@PROPS
@given(parser_name=st.sampled_from(sorted(PROTOCOLS)), data=garbage_st, cut=st.integers(1, 64))
def test_property_arbitrary_garbage_never_raises(parser_name, data, cut):
    p = make_parser(parser_name)
    feed_pieces(p, (data[i:i + cut] for i in range(0, len(data), cut)))
    s = p.stats
    assert min(s.frames, s.dropped, s.bad_frames, s.discarded_bytes) >= 0
    assert s.discarded_bytes <= len(data)


def _cannot_start_a_frame(encoder_name: str, garbage: bytes) -> bool:
    """Garbage with no sync pattern of the protocol (no full RT header, no 0x55, no '$', no line end)."""
    return {"rt-usb": b"\xff\xffRT" not in garbage, "rt-bt": b"\xff\xffRT" not in garbage,
            "witmotion": 0x55 not in garbage, "vectornav": b"$" not in garbage,
            "rt-ascii": b"\r" not in garbage and b"\n" not in garbage}[encoder_name]


@PROPS
@given(encoder_name=st.sampled_from(ENCODER_NAMES), n=st.integers(2, 8), data=st.data())
def test_property_garbage_between_frames_loses_no_frame(encoder_name, n, data):
    frames = encode_frames(encoder_name, n)
    gaps = data.draw(st.lists(garbage_st, min_size=n + 1, max_size=n + 1))
    if encoder_name == "rt-ascii":
        gaps = [g + b"\n" if g else g for g in gaps]  # see test_parser_resyncs_after_garbage
        assume(all(_cannot_start_a_frame(encoder_name, g[:-1]) for g in gaps))
    else:
        assume(all(_cannot_start_a_frame(encoder_name, g) for g in gaps))
    parser_name = PARSER_FOR[encoder_name]
    assume(all(parse(parser_name, g)[0] == [] for g in gaps))
    clean = parse(parser_name, b"".join(frames))[0]
    assert len(clean) == n
    stream = gaps[0] + b"".join(f + g for f, g in zip(frames, gaps[1:]))
    assert parse(parser_name, stream)[0] == clean


@PROPS
@given(encoder_name=st.sampled_from(ENCODER_NAMES), data=st.data())
def test_property_chunking_does_not_change_samples(encoder_name, data):
    enc = make_encoder(encoder_name, start_counter=data.draw(st.integers(0, 255)))
    stream = b""
    for t in truths(data.draw(st.integers(1, 10))):
        if data.draw(st.booleans()):
            enc.skip()
        stream += data.draw(garbage_st) if data.draw(st.booleans()) else b""
        stream += enc.encode(t)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=20)))
    pieces = [stream[a:b] for a, b in zip([0, *cuts], [*cuts, len(stream)])]
    whole, p_whole = parse(PARSER_FOR[encoder_name], stream)
    p = make_parser(PARSER_FOR[encoder_name])
    assert feed_pieces(p, pieces) == whole
    assert p.stats == p_whole.stats


def test_rt_ascii_line_with_absurd_numbers_is_rejected():
    from slopemap.drivers.imu.rt_ascii import RtAsciiParser

    p = RtAsciiParser()
    out = p.feed(b"1,1e308,0,0,0,0,1,30,-15,-45,25.0\r\n2,0.1,0,0,0,0,1,30,-15,-45,25.0\r\n")
    assert len(out) == 1 and out[0].counter == 2
    assert p.stats.bad_frames == 1


def test_the_simulator_emulates_every_known_device():
    from slopemap.drivers.imu.protocols import DEVICES

    assert ENCODER_NAMES == DEVICES
