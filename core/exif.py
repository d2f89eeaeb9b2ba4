"""GPS position from a photo's EXIF (and DJI's XMP relative altitude), without a third-party parser.

Drone photos carry their position in the EXIF GPS IFD: latitude/longitude as three rationals
(degrees, minutes, seconds) with N/S, E/W references, and altitude as a rational with a
below-sea-level flag. DJI cameras add the height over the take-off point as XMP
(``drone-dji:RelativeAltitude="+30.10"``), which is what footprint pairing wants. Only these few
tags are read: a photo with anything odd in them simply has no GPS prior (never a failure).

`gps_exif_segment` builds the APP1 segment the simulated camera writes, so the folder-of-photos path
is exercised with the same bytes a real drone's photos have.
"""

from __future__ import annotations

import re
import struct
from fractions import Fraction
from pathlib import Path

__all__ = ["GpsTag", "gps_exif_segment", "jpeg_size", "parse_jpeg_gps", "read_gps", "with_gps_exif"]

_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8}
_GPS_IFD_POINTER = 0x8825
_XMP_REL_ALT = re.compile(rb'RelativeAltitude\s*=\s*"([+-]?[0-9.]+)"|<drone-dji:RelativeAltitude>([+-]?[0-9.]+)<')


class GpsTag(tuple):
    """(lat_deg, lon_deg, alt_amsl_m or None, rel_alt_m or None)."""

    __slots__ = ()

    def __new__(cls, lat, lon, alt=None, rel_alt=None):
        return super().__new__(cls, (lat, lon, alt, rel_alt))

    lat = property(lambda self: self[0])
    lon = property(lambda self: self[1])
    alt = property(lambda self: self[2])
    rel_alt = property(lambda self: self[3])


def _segments(data: bytes):
    """(marker, payload) of a JPEG's header segments, up to the start of scan."""
    if data[:2] != b"\xff\xd8":
        return
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return
        marker = data[i + 1]
        if marker in (0xD9, 0xDA):  # end of image, start of scan
            return
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        yield marker, data[i + 4:i + 2 + length]
        i += 2 + length


def _ifd(tiff: bytes, offset: int, endian: str) -> dict[int, tuple[int, int, bytes]]:
    """{tag: (type, count, value bytes)} of the IFD at `offset`."""
    (n,) = struct.unpack(endian + "H", tiff[offset:offset + 2])
    out = {}
    for k in range(n):
        e = offset + 2 + 12 * k
        tag, typ, count = struct.unpack(endian + "HHI", tiff[e:e + 8])
        size = _TYPE_SIZE.get(typ, 1) * count
        if size <= 4:
            value = tiff[e + 8:e + 8 + size]
        else:
            (ptr,) = struct.unpack(endian + "I", tiff[e + 8:e + 12])
            value = tiff[ptr:ptr + size]
            if len(value) != size:
                raise ValueError(f"EXIF tag {tag:#x} points outside the segment")
        out[tag] = (typ, count, value)
    return out


def _rationals(entry, endian: str) -> list[float]:
    typ, count, value = entry
    if typ not in (5, 10):
        raise ValueError("not a rational")
    fmt = endian + ("I" if typ == 5 else "i") * (2 * count)
    v = struct.unpack(fmt, value)
    return [v[2 * k] / v[2 * k + 1] if v[2 * k + 1] else float("nan") for k in range(count)]


def _ascii(entry) -> str:
    return entry[2].split(b"\0")[0].decode("ascii", "replace").strip()


def parse_jpeg_gps(data: bytes) -> GpsTag | None:
    lat = lon = alt = rel = None
    for marker, payload in _segments(data):
        if marker != 0xE1:
            continue
        if payload.startswith(b"Exif\0\0") and lat is None:
            try:
                lat, lon, alt = _gps_from_tiff(payload[6:])
            except (ValueError, struct.error, KeyError, IndexError, ZeroDivisionError):
                lat = lon = alt = None
        elif b"http://ns.adobe.com/xap/1.0/" in payload[:40]:
            m = _XMP_REL_ALT.search(payload)
            if m:
                rel = float(m.group(1) or m.group(2))
    if lat is None or lon is None:
        return None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or (lat == 0.0 and lon == 0.0):
        return None  # a camera without a fix often writes zeros
    return GpsTag(lat, lon, alt, rel)


def _gps_from_tiff(tiff: bytes) -> tuple[float, float, float | None]:
    endian = {b"II": "<", b"MM": ">"}[tiff[:2]]
    (ifd0,) = struct.unpack(endian + "I", tiff[4:8])
    ifd = _ifd(tiff, ifd0, endian)
    typ, _, value = ifd[_GPS_IFD_POINTER]
    (gps_off,) = struct.unpack(endian + "I", value[:4])
    gps = _ifd(tiff, gps_off, endian)

    def dms(tag_ref: int, tag: int, negative: str) -> float:
        d, m, s = _rationals(gps[tag], endian)
        v = d + m / 60.0 + s / 3600.0
        return -v if _ascii(gps[tag_ref]).upper() == negative else v

    lat = dms(1, 2, "S")
    lon = dms(3, 4, "W")
    alt = None
    if 6 in gps:
        alt = _rationals(gps[6], endian)[0]
        if 5 in gps and gps[5][2][:1] == b"\x01":
            alt = -alt
    return lat, lon, alt


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header (SOFn), without decoding it; None if not found."""
    for marker, payload in _segments(data):
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and len(payload) >= 5:
            h, w = struct.unpack(">HH", payload[1:5])
            return (w, h) if w and h else None
    return None


def read_gps(path: str | Path) -> GpsTag | None:
    """The photo's GPS tag, or None (no EXIF, no fix, or an unreadable one)."""
    with open(path, "rb") as f:
        head = f.read(256 * 1024)  # EXIF and XMP sit in the first segments
    return parse_jpeg_gps(head)


# -- writing (the simulated camera) -----------------------------------------------------------------

def _rational_bytes(values, endian: str) -> bytes:
    out = b""
    for v in values:
        fr = Fraction(v).limit_denominator(10_000_000)
        out += struct.pack(endian + "II", fr.numerator, fr.denominator)
    return out


def gps_exif_segment(lat: float, lon: float, alt: float, rel_alt: float | None = None) -> bytes:
    """An APP1 EXIF segment with a GPS IFD (big-endian TIFF), plus DJI-style XMP when `rel_alt` is given."""
    e = ">"

    def dms(v: float) -> list[float]:
        v = abs(v)
        d = int(v)
        m = int((v - d) * 60)
        s = (v - d - m / 60.0) * 3600.0
        return [d, m, round(s, 5)]

    entries = [
        (0, 1, 2, 4, b"\x02\x03\x00\x00"),                              # GPSVersionID 2.3
        (1, 2, 2, 2, (b"N" if lat >= 0 else b"S") + b"\0"),
        (2, 5, 3, 24, _rational_bytes(dms(lat), e)),
        (3, 2, 2, 2, (b"E" if lon >= 0 else b"W") + b"\0"),
        (4, 5, 3, 24, _rational_bytes(dms(lon), e)),
        (5, 1, 1, 1, b"\x01" if alt < 0 else b"\x00"),
        (6, 5, 1, 8, _rational_bytes([abs(alt)], e)),
    ]
    ifd0_off = 8
    ifd0_size = 2 + 12 + 4
    gps_off = ifd0_off + ifd0_size
    gps_size = 2 + 12 * len(entries) + 4
    data_off = gps_off + gps_size
    tiff = b"MM" + struct.pack(e + "HI", 42, ifd0_off)
    tiff += struct.pack(e + "H", 1) + struct.pack(e + "HHII", _GPS_IFD_POINTER, 4, 1, gps_off) + b"\0\0\0\0"
    gps_ifd, extra = struct.pack(e + "H", len(entries)), b""
    for tag, typ, count, size, value in entries:
        if size <= 4:
            gps_ifd += struct.pack(e + "HHI", tag, typ, count) + value.ljust(4, b"\0")
        else:
            gps_ifd += struct.pack(e + "HHII", tag, typ, count, data_off + len(extra))
            extra += value
    tiff += gps_ifd + b"\0\0\0\0" + extra
    payload = b"Exif\0\0" + tiff
    seg = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    if rel_alt is not None:
        xmp = (b"http://ns.adobe.com/xap/1.0/\0<x:xmpmeta xmlns:x=\"adobe:ns:meta/\"><rdf:RDF xmlns:rdf="
               b"\"http://www.w3.org/1999/02/22-rdf-syntax-ns#\"><rdf:Description xmlns:drone-dji="
               b"\"http://www.dji.com/drone-dji/1.0/\" drone-dji:RelativeAltitude=\""
               + f"{rel_alt:+.2f}".encode() + b"\"/></rdf:RDF></x:xmpmeta>")
        seg += b"\xff\xe1" + struct.pack(">H", len(xmp) + 2) + xmp
    return seg


def with_gps_exif(jpeg: bytes, lat: float, lon: float, alt: float, rel_alt: float | None = None) -> bytes:
    """`jpeg` with the GPS segment inserted after SOI (and after a JFIF APP0, where there is one)."""
    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG")
    at = 2
    if jpeg[2:4] == b"\xff\xe0":
        (n,) = struct.unpack(">H", jpeg[4:6])
        at = 4 + n
    return jpeg[:at] + gps_exif_segment(lat, lon, alt, rel_alt) + jpeg[at:]
