"""Every MAVLink message we record validates against the JSON schema recorded with it.

Checked three ways with `jsonschema` (a third-party validator): the message types whose field order
differs between the XML and the wire (where a schema built from mismatched lists fails), a daemon
flight of the simulated UAV (every JSON channel of every MCAP file it wrote), and every message of the
real ArduSub tlogs in ``shared/data`` decoded by pymavlink (skipped when that folder is absent).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from slopemap.core import schemas
from slopemap.drivers.mavlink.mav import mavlink

from harness.shared_data import shared_file

jsonschema = pytest.importorskip("jsonschema")


def _validator(schema: dict):
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


_VALIDATORS: dict = {}


def _errors(msg) -> list[str]:
    """What jsonschema finds wrong with `msg`'s JSON against its type's schema (one validator a type)."""
    cls = type(msg)
    if cls not in _VALIDATORS:
        _VALIDATORS[cls] = _validator(schemas.mavlink_message_schema(cls))
    data = json.loads(schemas.mavlink_message_json(msg))
    return [f"{msg.get_type()}.{'.'.join(map(str, e.absolute_path))}: {e.message}"
            for e in _VALIDATORS[cls].iter_errors(data)]


def _mav():
    return mavlink.MAVLink(None, srcSystem=1, srcComponent=100)


def _decoded(msg):
    """`msg` through the wire and back, as the link hands it to the recorder."""
    mav = _mav()
    return mav.decode(bytearray(msg.pack(mav)))


def test_battery_status_arrays_are_paired_with_their_own_fields():
    msg = _decoded(mavlink.MAVLink_battery_status_message(
        0, 1, 1, 2500, [3700] * 10, 120, 300, 4000, 80, 600, 1, [0, 0, 0, 0], 0, 0))
    assert _errors(msg) == []
    props = schemas.mavlink_message_schema(type(msg))["properties"]
    assert props["temperature"]["type"] == "integer"
    assert props["voltages"] == {"type": "array", "items": {"type": "integer"}, "minItems": 10, "maxItems": 10}
    assert props["voltages_ext"]["maxItems"] == 4


def test_camera_image_captured_q_is_four_numbers_and_the_url_a_string():
    msg = _decoded(mavlink.MAVLink_camera_image_captured_message(
        1000, 1_700_000_000_000_000, 0, 356_812_000, 1_397_671_000, 60_000, 20_000,
        [1.0, 0.0, 0.0, 0.0], 3, 1, b"/DCIM/IMG_0003.JPG"))
    assert _errors(msg) == []
    props = schemas.mavlink_message_schema(type(msg))["properties"]
    assert props["q"]["type"] == "array" and props["q"]["maxItems"] == 4
    assert props["relative_alt"]["type"] == "integer" and props["file_url"]["type"] == "string"
    assert json.loads(schemas.mavlink_message_json(msg))["file_url"] == "/DCIM/IMG_0003.JPG"


def test_camera_information_names_are_strings_and_nan_fields_may_be_left_out():
    msg = _decoded(mavlink.MAVLink_camera_information_message(
        10, b"SimCam".ljust(32, b"\0"), b"Survey 20MP".ljust(32, b"\0"), 1, float("nan"), 13.2, 8.8,
        5472, 3648, 0, 0, 1, b"", 0, 0))
    assert _errors(msg) == []
    data = json.loads(schemas.mavlink_message_json(msg))
    assert data["vendor_name"] == "SimCam" and data["model_name"] == "Survey 20MP"
    assert "focal_length" not in data
    schema = schemas.mavlink_message_schema(type(msg))
    assert schema["properties"]["vendor_name"]["type"] == "string"
    assert "focal_length" not in schema["required"] and "resolution_h" in schema["required"]


def test_every_uint8_array_the_xml_calls_text_is_a_string():
    """Not a hand list: each ``uint8_t[N]`` field whose XML description calls it a name, URI, path or
    string is recorded as a string (RESOURCE_REQUEST's uri and storage, CAMERA_INFORMATION's names);
    opaque bytes (a hardware UID, an OpenDroneID that may be a binary UUID, log data) stay numbers."""
    msg = _decoded(mavlink.MAVLink_resource_request_message(
        3, 0, b"mftp://camera.xml".ljust(120, b"\0"), 1, b"/APM/camera.xml".ljust(120, b"\0")))
    assert _errors(msg) == []
    data = json.loads(schemas.mavlink_message_json(msg))
    assert data["uri"] == "mftp://camera.xml" and data["storage"] == "/APM/camera.xml"
    props = schemas.mavlink_message_schema(type(msg))["properties"]
    assert props["uri"] == {"type": "string", "maxLength": 120} and props["request_id"]["type"] == "integer"
    text = {(m, f) for m, f in schemas.mavlink_text_byte_fields(type(msg))}
    assert {("RESOURCE_REQUEST", "uri"), ("RESOURCE_REQUEST", "storage"), ("CAMERA_INFORMATION", "vendor_name"),
            ("CAMERA_INFORMATION", "model_name")} <= text
    for opaque in (("AUTOPILOT_VERSION", "uid2"), ("OPEN_DRONE_ID_BASIC_ID", "uas_id"), ("LOG_DATA", "data"),
                   ("GPS_STATUS", "satellite_prn"), ("FILE_TRANSFER_PROTOCOL", "payload")):
        assert opaque not in text, opaque
    uid = schemas.mavlink_message_schema(mavlink.MAVLink_autopilot_version_message)["properties"]["uid2"]
    assert uid["type"] == "array" and uid["maxItems"] == 18


def _json_channel_errors(paths) -> tuple[int, dict[str, int], list[str]]:
    """(messages checked, per topic, failures) over every jsonschema channel of `paths`."""
    from mcap.reader import make_reader

    checked, per_topic, failures, validators = 0, {}, [], {}
    for p in paths:
        with open(p, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages():
                if schema is None or schema.encoding != "jsonschema":
                    continue
                if channel.topic not in validators:
                    validators[channel.topic] = _validator(json.loads(schema.data))
                for e in validators[channel.topic].iter_errors(json.loads(message.data)):
                    failures.append(f"{channel.topic}.{'.'.join(map(str, e.absolute_path))}: {e.message}")
                checked += 1
                per_topic[channel.topic] = per_topic.get(channel.topic, 0) + 1
    return checked, per_topic, failures


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """One daemon flight of the simulated UAV (4 photos): the MCAP files it wrote and the mission."""
    from slopemap.drivers.sim.uav import survey_mission

    from harness.flight import fly

    d = tmp_path_factory.mktemp("flight")
    mission = survey_mission(4, seed=7)
    fly(d, mission, time_scale=2.0)
    files = sorted((d / "data").rglob("*.mcap"))
    return files, next(p for p in files if p.name == "flight.mcap"), mission


@pytest.mark.slow
def test_every_message_of_a_daemon_flight_validates_against_its_schema(flown):
    from mcap.reader import make_reader

    files, record, _ = flown
    checked, per_topic, failures = _json_channel_errors(files)
    mavlink_topics = {t for t in per_topic if t.startswith("/mavlink/")}
    assert {"/mavlink/CAMERA_INFORMATION", "/mavlink/CAMERA_IMAGE_CAPTURED", "/mavlink/HEARTBEAT"} <= mavlink_topics
    assert checked > 100
    assert failures == [], f"{len(failures)} of {checked} messages fail their schema: {failures[:10]}"
    with open(record, "rb") as f:
        info = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/mavlink/CAMERA_INFORMATION"])]
    assert info and all(isinstance(i["vendor_name"], str) and i["vendor_name"] for i in info)


@pytest.mark.slow
def test_the_flight_records_images_and_fixes_hang_from_world_with_a_calibration(flown):
    """In the flight record, decoded from its own schemas: the images' `camera` frame and the fixes' `uav`
    frame reach `world` through /tf, and the images' calibration is CAMERA_INFORMATION's pinhole."""
    from harness import foxglove as fx

    _, record, mission = flown
    decoded = fx.read_decoded(record, topics=["/tf", "/camera/image", "/uav/position", "/uav/camera/calibration"])
    tree = fx.parents(decoded)
    frames = {m.frame_id for topic in ("/camera/image", "/uav/position", "/uav/camera/calibration")
              for _, m in decoded.get(topic, [])}
    assert frames == {"camera", "uav"}
    for frame in frames:
        assert fx.pose_in(frame, tree) is not None, (frame, sorted(tree))
    R, _ = fx.pose_in("camera", tree)
    assert R[:, 2] @ [0, 0, 1] < -0.99  # the camera looks down
    cam = mission.camera
    _, cal = decoded["/uav/camera/calibration"][-1]
    w, h = cam.resolution
    assert (cal.width, cal.height) == (w, h)
    assert np.allclose(np.asarray(cal.K).reshape(3, 3)[0], [cam.focal_length_mm * w / cam.sensor_width_mm, 0, (w - 1) / 2])


@pytest.mark.parametrize("name", ["ardusub-small.tlog", "ardusub-corrupt-bytes.tlog"])
def test_every_message_of_a_real_tlog_validates_against_its_schema(name):
    path = shared_file(name)
    if path is None:
        pytest.skip(f"shared/data/{name} is absent (real ArduSub telemetry)")
    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    checked, kinds, failures = 0, set(), []
    try:
        while (msg := conn.recv_match()) is not None:
            if msg.get_type() == "BAD_DATA":
                continue
            try:
                errors = _errors(msg)
            except schemas.EncodingError:
                continue  # not recordable as JSON: the recorder keeps its raw bytes instead
            failures += errors
            checked += 1
            kinds.add(msg.get_type())
    finally:
        conn.close()
    assert checked > 30_000 and len(kinds) > 20
    assert failures == [], f"{len(failures)} of {checked} messages fail: {sorted(set(failures))[:10]}"
