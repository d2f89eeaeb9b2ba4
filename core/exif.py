"""What a photo says about itself: EXIF (with `exifread`) and DJI's XMP, read from the file's header.

Drone photos carry their position in the EXIF GPS IFD (latitude/longitude as degrees, minutes,
seconds with N/S, E/W references; altitude with a below-sea-level flag) and their lens in the EXIF
IFD (FocalLength in mm, FocalLengthIn35mmFilm, sometimes FocalPlaneXResolution). DJI cameras add XMP
(plain XML in an APP1 segment): ``drone-dji:RelativeAltitude`` (barometric height over the take-off
point, far better than GPS altitude) and, on newer models, ``drone-dji:CalibratedFocalLength`` and
``CalibratedOpticalCenterX/Y`` in pixels. EXIF is read with `exifread` (the maintained library);
the XMP packet is parsed with the standard library's XML parser. A photo with anything odd in its
metadata simply has fewer priors: reading never fails.

The small header walker (`_segments`) stays hand-written: `exifread` neither returns the XMP packet
of a JPEG nor its frame size (SOFn), and `jpeg_size` must not decode the photo.

`gps_exif_segment` builds the APP1 segment the simulated camera writes, so the folder-of-photos path
is exercised with the same bytes a real drone's photos have.
"""

from __future__ import annotations

import io
import logging
import math
import re
import struct
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from fractions import Fraction
from pathlib import Path

__all__ = ["GpsTag", "PhotoMeta", "PhotoTime", "photo_time", "read_photo_time", "gps_exif_segment", "jpeg_size", "parse_jpeg_gps", "parse_photo_meta",
           "read_gps", "read_photo_meta", "with_gps_exif"]

_GPS_IFD_POINTER = 0x8825
_XMP_HEADER = b"http://ns.adobe.com/xap/1.0/\0"
_DJI_NS = "http://www.dji.com/drone-dji/1.0/"
_HEADER_BYTES = 256 * 1024
"""EXIF and XMP sit in the first segments (64 KiB each at most); a thumbnail can push XMP past 64 KiB."""

logging.getLogger("exifread").setLevel(logging.ERROR)  # it warns on every maker note it does not know


class GpsTag(tuple):
    """(lat_deg, lon_deg, alt_amsl_m or None, rel_alt_m or None)."""

    __slots__ = ()

    def __new__(cls, lat, lon, alt=None, rel_alt=None):
        return super().__new__(cls, (lat, lon, alt, rel_alt))

    lat = property(lambda self: self[0])
    lon = property(lambda self: self[1])
    alt = property(lambda self: self[2])
    rel_alt = property(lambda self: self[3])


@dataclass(frozen=True)
class PhotoMeta:
    """The few EXIF/XMP facts the pipeline uses; None where the photo does not say."""

    make: str | None = None
    model: str | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None
    focal_plane_px_per_mm: float | None = None
    """EXIF FocalPlaneXResolution in pixels per mm (of an image `exif_width` pixels wide)."""
    exif_width: int | None = None
    """EXIF ExifImageWidth: the width the focal-plane resolution refers to."""
    gps: GpsTag | None = None
    xmp: dict[str, str] = field(default_factory=dict)
    """The ``drone-dji:`` XMP fields, by local name (``RelativeAltitude`` → ``"+39.80"``)."""
    time: "PhotoTime | None" = None
    """When the photo was taken (`photo_time`), None where the photo does not say."""

    def xmp_float(self, key: str) -> float | None:
        try:
            v = float(self.xmp[key])
        except (KeyError, ValueError):
            return None
        return v if math.isfinite(v) else None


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


def _dji_xmp(data: bytes) -> dict[str, str]:
    """The ``drone-dji:`` fields of the XMP packet (attributes or elements), {} when there is none."""
    for marker, payload in _segments(data):
        if marker == 0xE1 and payload.startswith(_XMP_HEADER):
            try:
                root = ET.fromstring(payload[len(_XMP_HEADER):].rstrip(b"\0 \n\r\t"))
            except ET.ParseError:
                return {}
            out: dict[str, str] = {}
            for el in root.iter():
                for k, v in el.attrib.items():
                    if k.startswith("{" + _DJI_NS + "}"):
                        out[k[len(_DJI_NS) + 2:]] = v.strip()
                if el.tag.startswith("{" + _DJI_NS + "}") and el.text and el.text.strip():
                    out[el.tag[len(_DJI_NS) + 2:]] = el.text.strip()
            return out
    return {}


def _ratio(tag) -> float | None:
    """A numeric EXIF value (a rational or an integer) as a finite float, else None."""
    try:
        v = tag.values[0]
        v = float(v.num) / float(v.den) if hasattr(v, "den") else float(v)
    except (AttributeError, IndexError, TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) else None


def _text(tags: dict, key: str) -> str | None:
    t = tags.get(key)
    if t is None:
        return None
    s = str(t.values).replace("\0", "").strip() if isinstance(t.values, str) else str(t).strip()
    return s or None


def _dms(tags: dict, key: str, ref_key: str, negative: str) -> float | None:
    t = tags.get(key)
    try:
        d, m, s = (float(v.num) / float(v.den) for v in t.values[:3])
    except (AttributeError, TypeError, ValueError, ZeroDivisionError):
        return None
    v = d + m / 60.0 + s / 3600.0
    return -v if (_text(tags, ref_key) or "").upper().startswith(negative) else v


def _gps(tags: dict, rel_alt: float | None) -> GpsTag | None:
    lat = _dms(tags, "GPS GPSLatitude", "GPS GPSLatitudeRef", "S")
    lon = _dms(tags, "GPS GPSLongitude", "GPS GPSLongitudeRef", "W")
    if lat is None or lon is None or not (math.isfinite(lat) and math.isfinite(lon)):
        return None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or (lat == 0.0 and lon == 0.0):
        return None  # a camera without a fix often writes zeros
    alt = _ratio(tags["GPS GPSAltitude"]) if "GPS GPSAltitude" in tags else None
    ref = tags.get("GPS GPSAltitudeRef")
    if alt is not None and ref is not None and list(getattr(ref, "values", [0]))[:1] == [1]:
        alt = -alt
    return GpsTag(lat, lon, alt, rel_alt)


_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
"""EXIF FocalPlaneResolutionUnit → millimetres per unit (2 inch, 3 cm, 4 mm, 5 µm)."""


def _focal_plane(tags: dict) -> float | None:
    res = _ratio(tags["EXIF FocalPlaneXResolution"]) if "EXIF FocalPlaneXResolution" in tags else None
    unit = _ratio(tags["EXIF FocalPlaneResolutionUnit"]) if "EXIF FocalPlaneResolutionUnit" in tags else 2.0
    if not res or res <= 0 or unit not in _UNIT_MM:
        return None
    return res / _UNIT_MM[int(unit)]


@dataclass(frozen=True)
class PhotoTime:
    """When a photo was taken, and how far that can be trusted.

    `ns`: nanoseconds since the Unix epoch in UTC when `zone_known`; otherwise the camera clock's
    reading taken as if it were UTC (a camera clock without an offset is local time of a zone the
    photo does not name: hours off UTC, right to the day for the magnetic model)."""

    ns: int
    zone_known: bool
    source: str
    """Where the time came from, in words ("the photos' GPS date and time (UTC)", …)."""


_EXIF_TIME = "%Y:%m:%d %H:%M:%S"


def _clock(text: str | None, subsec: str | None = None) -> datetime | None:
    """An EXIF "YYYY:MM:DD HH:MM:SS" (plus SubSecTime digits) as a naive datetime; None when blank or invalid."""
    try:
        t = datetime.strptime((text or "").strip()[:19], _EXIF_TIME)
    except ValueError:
        return None  # "0000:00:00 00:00:00" and blanks: a camera whose clock was never set
    digits = "".join(c for c in (subsec or "") if c.isdigit())[:6]
    return t + timedelta(microseconds=int(digits.ljust(6, "0"))) if digits else t


def _offset(text: str | None) -> timezone | None:
    """An EXIF OffsetTime ("+02:00", "-05:00") as a timezone; None when absent or not one."""
    m = re.fullmatch(r"([+-])(\d\d):(\d\d)", (text or "").strip())
    if not m or int(m.group(2)) > 14 or int(m.group(3)) >= 60:
        return None
    sign = 1 if m.group(1) == "+" else -1
    return timezone(sign * timedelta(hours=int(m.group(2)), minutes=int(m.group(3))))


def _gps_time(tags: dict) -> datetime | None:
    """GPSDateStamp + GPSTimeStamp (UTC, from the satellites) as an aware datetime; None when incomplete."""
    date, hms = _text(tags, "GPS GPSDate"), tags.get("GPS GPSTimeStamp")
    try:
        h, m, s = (float(v.num) / float(v.den) for v in hms.values[:3])
        day = datetime.strptime((date or "").strip()[:10], "%Y:%m:%d")
    except (AttributeError, TypeError, ValueError, ZeroDivisionError):
        return None
    if not (0 <= h < 24 and 0 <= m < 60 and 0 <= s < 61):
        return None
    return day.replace(tzinfo=timezone.utc) + timedelta(hours=h, minutes=m, seconds=s)


def _ns(t: datetime) -> int:
    """An aware datetime as integer nanoseconds since the epoch (no float rounding)."""
    d = t - datetime(1970, 1, 1, tzinfo=timezone.utc)
    return (d.days * 86400 + d.seconds) * 1_000_000_000 + d.microseconds * 1000


def photo_time(tags: dict) -> PhotoTime | None:
    """The photo's time from its EXIF tags (as `exifread` names them), best source first.

    1. GPSDateStamp + GPSTimeStamp: UTC from the satellites. 2. DateTimeOriginal with OffsetTimeOriginal
    (EXIF 2.31): the camera clock and its offset from UTC. 3. DateTimeOriginal (or DateTime) alone: the
    camera clock in a zone the photo does not name (DJI's FC300S writes only this), `zone_known` False."""
    gps = _gps_time(tags)
    if gps is not None:
        return PhotoTime(_ns(gps), True, "the photos' GPS date and time (UTC)")
    for key, sub in (("EXIF DateTimeOriginal", "EXIF SubSecTimeOriginal"), ("Image DateTime", "EXIF SubSecTime")):
        local = _clock(_text(tags, key), _text(tags, sub))
        if local is None:
            continue
        name = key.split()[-1]
        zone = _offset(_text(tags, "EXIF OffsetTimeOriginal") or _text(tags, "EXIF OffsetTime"))
        if zone is not None:
            return PhotoTime(_ns(local.replace(tzinfo=zone)), True, f"the photos' EXIF {name} and OffsetTimeOriginal")
        return PhotoTime(_ns(local.replace(tzinfo=timezone.utc)), False, f"the photos' EXIF {name} (no time zone)")
    return None


def read_photo_time(path: str | Path) -> PhotoTime | None:
    """`photo_time` of a photo file; None when it has none or cannot be read."""
    try:
        return read_photo_meta(path).time
    except OSError:
        return None


def parse_photo_meta(data: bytes) -> PhotoMeta:
    """EXIF and DJI XMP of a photo's first bytes; an empty `PhotoMeta` for anything unreadable."""
    try:
        tags = exifread_tags(data)
    except Exception:  # noqa: BLE001 - odd metadata means fewer priors, never a failure
        tags = {}
    xmp = _dji_xmp(data)
    rel = None
    if "RelativeAltitude" in xmp:
        try:
            rel = float(xmp["RelativeAltitude"])
        except ValueError:
            rel = None
        rel = rel if rel is not None and math.isfinite(rel) else None
    f35 = _ratio(tags["EXIF FocalLengthIn35mmFilm"]) if "EXIF FocalLengthIn35mmFilm" in tags else None
    fmm = _ratio(tags["EXIF FocalLength"]) if "EXIF FocalLength" in tags else None
    width = _ratio(tags["EXIF ExifImageWidth"]) if "EXIF ExifImageWidth" in tags else None
    return PhotoMeta(_text(tags, "Image Make"), _text(tags, "Image Model"), fmm if fmm and fmm > 0 else None,
                     f35 if f35 and f35 > 0 else None, _focal_plane(tags), int(width) if width else None,
                     _gps(tags, rel), xmp, _safe_time(tags))


def _safe_time(tags: dict) -> PhotoTime | None:
    try:
        return photo_time(tags)
    except Exception:  # noqa: BLE001 - odd metadata means no time, never a failure
        return None


def exifread_tags(data: bytes) -> dict:
    """`exifread.process_file` on bytes (no maker notes, no thumbnail)."""
    import exifread

    return exifread.process_file(io.BytesIO(data), details=False, extract_thumbnail=False)


def read_photo_meta(path: str | Path) -> PhotoMeta:
    """`parse_photo_meta` of the photo's header (its first 256 KiB)."""
    with open(path, "rb") as f:
        return parse_photo_meta(f.read(_HEADER_BYTES))


def parse_jpeg_gps(data: bytes) -> GpsTag | None:
    """The GPS tag of a JPEG's bytes (with DJI's relative altitude), or None."""
    return parse_photo_meta(data).gps


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header (SOFn), without decoding it; None if not found."""
    for marker, payload in _segments(data):
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and len(payload) >= 5:
            h, w = struct.unpack(">HH", payload[1:5])
            return (w, h) if w and h else None
    return None


def read_gps(path: str | Path) -> GpsTag | None:
    """The photo's GPS tag, or None (no EXIF, no fix, or an unreadable one)."""
    return read_photo_meta(path).gps


# -- writing (the simulated camera) -----------------------------------------------------------------

def _rational_bytes(values, endian: str) -> bytes:
    out = b""
    for v in values:
        fr = Fraction(v).limit_denominator(10_000_000)
        out += struct.pack(endian + "II", fr.numerator, fr.denominator)
    return out


def gps_exif_segment(lat: float, lon: float, alt: float, rel_alt: float | None = None) -> bytes:
    """An APP1 EXIF segment with a GPS IFD (big-endian TIFF), plus DJI-style XMP when `rel_alt` is given.

    Hand-written on purpose: `exifread` only reads, and the simulated camera must write a GPS IFD and
    DJI's XMP packet into the JPEG bytes OpenCV encoded (Pillow would re-encode the photo and drop the
    XMP). Forty lines of struct packing, checked against `exifread` by tests/test_exif.py.
    """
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
