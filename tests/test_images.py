"""Photo validity by decoding (core/images.py): trailers after EOI are fine, truncation is not, and
oversized headers are refused before anything is decoded."""

from __future__ import annotations

import io
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from harness.shared_data import shared_file

from slopemap.core import flight_record as fr
from slopemap.core.images import DEFAULT_MAX_PIXELS, image_problem, image_size
from slopemap.pipeline.errors import InputError
from slopemap.pipeline.source import _check_image_file, _image_size, check_jpeg, photos_in_folder, read_flight_record

LAYOUT = """dictionary = "DICT_4X4_50"
[[markers]]
id = 0
corners = [[0.1, 0.1, 1.0], [0.1, -0.1, 1.0], [-0.1, -0.1, 1.0], [-0.1, 0.1, 1.0]]
"""


def _jpeg(w: int = 320, h: int = 240, seed: int = 0, progressive: bool = False) -> bytes:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (5, 5), 0)
    params = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_PROGRESSIVE, int(progressive)]
    return cv2.imencode(".jpg", img, params)[1].tobytes()


def _png_header(w: int, h: int) -> bytes:
    """A PNG whose IHDR claims w × h grey pixels, with one tiny IDAT: bytes, not gigabytes."""
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + chunk(b"IEND", b""))


def _with_sof_size(data: bytes, w: int, h: int) -> bytes:
    i = data.index(b"\xff\xc0")  # baseline frame header: FF C0, length, precision, height, width
    return data[:i + 5] + struct.pack(">HH", h, w) + data[i + 9:]


def _mpo(seed: int = 0) -> bytes:
    """A real MPF file (as stereo and DJI cameras write): the primary JPEG, then a preview after its EOI."""
    a = Image.fromarray(cv2.cvtColor(cv2.imdecode(np.frombuffer(_jpeg(seed=seed), np.uint8), 1), cv2.COLOR_BGR2RGB))
    buf = io.BytesIO()
    a.save(buf, "MPO", save_all=True, append_images=[a.resize((80, 60))])
    return buf.getvalue()


def test_a_whole_jpeg_decodes():
    data = _jpeg()
    assert image_problem(data) is None and check_jpeg(data) is None
    assert image_size(data) == (320, 240)


@pytest.mark.parametrize("trailer", ["zeros", "random", "second_jpeg"])
def test_data_after_the_end_marker_is_accepted(trailer):
    data = _jpeg()
    extra = {"zeros": b"\0" * 4096, "random": np.random.default_rng(1).bytes(4096),
             "second_jpeg": _jpeg(80, 60, seed=2)}[trailer]
    assert not (data + extra).endswith(b"\xff\xd9") or trailer == "second_jpeg"
    assert check_jpeg(data + extra) is None


def test_an_mpf_trailer_is_accepted():
    data = _mpo()
    assert b"MPF\0" in data[:4096] and data.count(b"\xff\xd8") >= 2
    assert check_jpeg(data) is None
    assert image_size(data) == (320, 240)


@pytest.mark.parametrize("progressive", [False, True])
@pytest.mark.parametrize("keep", [0.99, 0.5, 0.1])
def test_a_truncated_jpeg_is_refused(keep, progressive):
    data = _jpeg(progressive=progressive)
    cut = data[: int(len(data) * keep)]
    why = check_jpeg(cut)
    assert why is not None and "truncated" in why, why


def test_a_jpeg_missing_only_its_end_marker_is_refused():
    assert "truncated" in check_jpeg(_jpeg()[:-2])


def test_a_huge_jpeg_header_is_refused_before_decoding():
    data = _with_sof_size(_jpeg(), 65_500, 65_500)
    t0 = time.perf_counter()
    why = check_jpeg(data)
    assert why is not None and "too large" in why and "4,290 MP" in why, why
    assert time.perf_counter() - t0 < 1.0


def test_a_30000_squared_png_is_refused_quickly(tmp_path):
    p = tmp_path / "huge.png"
    p.write_bytes(_png_header(30_000, 30_000))
    assert p.stat().st_size < 10_000
    t0 = time.perf_counter()
    why = _check_image_file(p)
    assert why is not None and "too large" in why and "900 MP" in why, why
    assert time.perf_counter() - t0 < 1.0
    with pytest.raises(InputError, match="too large"):
        _image_size(p)


def test_the_pixel_limit_is_a_parameter():
    data = _jpeg(320, 240)
    assert image_problem(data, max_pixels=320 * 240) is None
    assert "320 × 240" in image_problem(data, max_pixels=320 * 240 - 1)
    assert DEFAULT_MAX_PIXELS >= 151_000_000  # the largest survey cameras' photos pass


def test_not_an_image_and_a_missing_file_say_so(tmp_path):
    assert "not an image" in image_problem(b"hello, world" * 10)
    assert check_jpeg(b"\x89PNG\r\n") == "not a JPEG (no start-of-image marker)"
    assert "unreadable" in _check_image_file(tmp_path / "nope.jpg")


def test_a_folder_keeps_padded_photos_and_skips_broken_ones(tmp_path):
    d = tmp_path / "photos"
    d.mkdir()
    (d / "a.jpg").write_bytes(_jpeg(seed=1) + b"\0" * 999)
    (d / "b.jpg").write_bytes(_mpo(seed=2))
    (d / "c.jpg").write_bytes(_jpeg(seed=3)[:5000])
    (d / "d.png").write_bytes(_png_header(30_000, 30_000))
    records, camera, skipped = photos_in_folder(d)
    assert [r.name for r in records] == ["a.jpg", "b.jpg"]
    assert {s["name"]: s["reason"].split(" ")[0] for s in skipped} == {"c.jpg": "truncated", "d.png": "image"}
    assert (camera.width, camera.height) == (320, 240)


def test_trailers_are_kept_byte_identical_in_the_record(tmp_path):
    photos = {"IMG_0001.JPG": _jpeg(seed=1) + b"\0" * 3000,
              "IMG_0002.JPG": _mpo(seed=2),
              "IMG_0003.JPG": _jpeg(seed=3) + np.random.default_rng(3).bytes(777),
              "IMG_0004.JPG": _jpeg(seed=4)[:4000]}
    path = tmp_path / "flight.mcap"
    with open(path, "wb") as f:
        w = fr.FlightRecordWriter(f)
        for i, (name, data) in enumerate(photos.items()):
            t = 1_000_000_000 * (i + 1)
            w.add_photo(t, data, {"image_index": i, "file": name, "bytes": len(data), "crc32": zlib.crc32(data)})
        w.finish()
    (tmp_path / "markers.toml").write_text(LAYOUT)
    flight = read_flight_record(path, tmp_path / "work", markers_file=tmp_path / "markers.toml",
                                attitude_rpy_deg=(0.0, 0.0, 0.0))
    assert [im.name for im in flight.images] == ["IMG_0001.JPG", "IMG_0002.JPG", "IMG_0003.JPG"]
    for im in flight.images:
        assert (Path(flight.images_dir) / im.name).read_bytes() == photos[im.name]
    assert [s["name"] for s in flight.skipped_images] == ["IMG_0004.JPG"]
    assert "truncated" in flight.skipped_images[0]["reason"]


def test_the_feature_worker_refuses_a_huge_header_and_goes_on(tmp_path):
    """The daemon describes photos in flight with this worker: one bad photo is a line, not its death."""
    import json
    import subprocess
    import sys

    from harness.timing import deadline

    huge, good = tmp_path / "huge.jpg", tmp_path / "good.jpg"
    huge.write_bytes(_with_sof_size(_jpeg(), 65_500, 65_500))
    good.write_bytes(_jpeg(seed=5))
    r = subprocess.run([sys.executable, "-m", "slopemap.pipeline.features", str(tmp_path / "cache"), "fast"],
                       input=f"{huge}\n{good}\n", capture_output=True, text=True, timeout=deadline(120))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    out = [json.loads(line) for line in r.stdout.splitlines()]
    assert [o["photo"] for o in out] == ["huge.jpg", "good.jpg"]
    assert "too large" in out[0]["error"] and out[1]["features"] > 0


BRIGHTON = shared_file("brighton-beach") or Path("/nonexistent")


@pytest.mark.skipif(not BRIGHTON.is_dir(), reason="the real photos (../shared/data/brighton-beach) are not here")
def test_real_dji_photos_with_mpf_previews_are_accepted():
    files = sorted(BRIGHTON.glob("*.JPG"))
    assert len(files) == 18
    assert [image_problem(f) for f in files] == [None] * 18
    assert {image_size(f) for f in files} == {(4000, 2250)}


@pytest.mark.skipif(not BRIGHTON.is_dir(), reason="the real photos (../shared/data/brighton-beach) are not here")
def test_a_truncated_dji_photo_is_called_a_truncated_jpeg(tmp_path):
    """Pillow names a JPEG with MPF previews "MPO"; the user knows it as a JPEG (`slopemap process`)."""
    data = sorted(BRIGHTON.glob("*.JPG"))[0].read_bytes()
    assert image_problem(data[: len(data) // 3]).startswith("truncated JPEG")
    d = tmp_path / "cut"
    d.mkdir()
    (d / "DJI_CUT.JPG").write_bytes(data[: len(data) // 3])
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "slopemap.daemon.cli", "process", "--images", d, "--out", tmp_path / "o"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "DJI_CUT.JPG: truncated JPEG" in r.stderr and "MPO" not in r.stderr, r.stderr


def test_photos_the_daemon_downloaded_are_linked_not_written_again(tmp_path):
    """Beside the daemon's flight record lies its photos/ folder with the same bytes: the pipeline's
    images/ links those files (a 12 MP flight is hundreds of MB) and writes only what differs."""
    photos = {f"IMG_000{i}.JPG": _jpeg(seed=i) for i in range(1, 5)}
    flight_dir = tmp_path / "flights" / "f1"
    (flight_dir / "photos").mkdir(parents=True)
    path = flight_dir / "flight.mcap"
    with open(path, "wb") as f:
        w = fr.FlightRecordWriter(f)
        for i, (name, data) in enumerate(photos.items()):
            w.add_photo(1_000_000_000 * (i + 1), data, {"image_index": i, "file": name, "bytes": len(data),
                                                        "crc32": zlib.crc32(data)})
        w.finish()
    for name in ("IMG_0001.JPG", "IMG_0002.JPG"):
        (flight_dir / "photos" / name).write_bytes(photos[name])
    same_size = bytearray(photos["IMG_0003.JPG"])
    same_size[-10] ^= 0xFF  # changed on disk after the record was written: the record's bytes win
    (flight_dir / "photos" / "IMG_0003.JPG").write_bytes(bytes(same_size))
    (tmp_path / "markers.toml").write_text(LAYOUT)
    flight = read_flight_record(path, flight_dir / "work", markers_file=tmp_path / "markers.toml",
                                attitude_rpy_deg=(0.0, 0.0, 0.0))
    images = Path(flight.images_dir)
    for name, data in photos.items():
        assert (images / name).read_bytes() == data
    linked = {n for n in photos if (flight_dir / "photos" / n).exists()
              and (images / n).stat().st_ino == (flight_dir / "photos" / n).stat().st_ino}
    assert linked == {"IMG_0001.JPG", "IMG_0002.JPG"}
    again = read_flight_record(path, flight_dir / "work", markers_file=tmp_path / "markers.toml",
                               attitude_rpy_deg=(0.0, 0.0, 0.0))  # a rerun finds them in place
    assert [im.name for im in again.images] == list(photos)
    assert (images / "IMG_0003.JPG").read_bytes() == photos["IMG_0003.JPG"]
