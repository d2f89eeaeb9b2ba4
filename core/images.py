"""Is this photo usable? Its size from the header, a pixel limit, and a full decode (Pillow).

A photo is bad only when it does not decode. Real cameras write data after the JPEG end-of-image
marker (MPF previews, maker-note trailers, zero padding), so the last two bytes say nothing; a
truncated JPEG, on the other hand, still "decodes" in OpenCV (the missing rows come out grey, with a
warning only), which is why the whole entropy-coded stream is decoded here with Pillow, whose
decoder raises on missing data (`ImageFile.LOAD_TRUNCATED_IMAGES` stays off).

The size is read from the header before anything is decoded and checked against a pixel limit, so
a header claiming 65,500 × 65,500 or a 30,000² PNG (1.8 GB once decoded) is refused at once. JPEGs
decode in draft mode at 1/8 DCT scale: every coefficient is still read (so truncation is caught) at
a small fraction of the memory and time of a full-size decode.

Pure: no OpenCV, nothing written.
"""

from __future__ import annotations

import io
import re
import warnings
from pathlib import Path

from PIL import Image, ImageFile

__all__ = ["DEFAULT_MAX_PIXELS", "FORMATS", "ImageCheckError", "check_image", "image_problem", "image_size"]

DEFAULT_MAX_PIXELS = 160_000_000
"""Above the largest aerial survey cameras (Phase One iXM-RS150F: 14,204 × 10,652 = 151 MP) and below
Pillow's own decompression-bomb guard (2 × `Image.MAX_IMAGE_PIXELS`, 179 MP), which refuses larger
images whatever this limit says. A 160 MP photo decodes to 160 MB grey (480 MB RGB) per feature worker."""
FORMATS = ("JPEG", "MPO", "PNG", "TIFF")
"""What the later stages (OpenCV, COLMAP) read; Pillow calls a JPEG with an MPF trailer "MPO"."""


class ImageCheckError(ValueError):
    """A photo refused before or while decoding; the message is the one-line reason."""


def _open(src: str | Path | bytes) -> Image.Image:
    """Pillow's lazy open: the header only (format and size), nothing decoded yet."""
    fp = io.BytesIO(src) if isinstance(src, (bytes, bytearray, memoryview)) else src
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the pixel limit decides
            return Image.open(fp)
    except Image.DecompressionBombError as e:
        # Pillow's own guard fires inside open(), before the size is ours to see; its message has the count.
        m = re.search(r"\((\d+) pixels\)", str(e))
        claim = f"{int(m.group(1)) / 1e6:,.0f} MP" if m else f"over {2 * Image.MAX_IMAGE_PIXELS / 1e6:,.0f} MP"
        raise ImageCheckError(f"image too large: its header claims {claim} (refused before decoding)") from None
    except Image.UnidentifiedImageError:
        raise ImageCheckError("not an image (unknown format, or its header is cut off)") from None
    except OSError as e:
        if e.errno is not None:  # the file itself (missing, a folder, no permission)
            raise ImageCheckError(f"unreadable: {e.strerror or e}") from None
        raise ImageCheckError(f"unreadable image header: {e}") from None
    except (SyntaxError, ValueError) as e:  # Pillow reports some broken headers with these
        raise ImageCheckError(f"unreadable image header: {e}") from None


def _check_header(im: Image.Image, max_pixels: int) -> tuple[int, int]:
    w, h = im.size
    if im.format not in FORMATS:
        raise ImageCheckError(f"unsupported image format {im.format} (expected {', '.join(FORMATS)})")
    if w <= 0 or h <= 0:
        raise ImageCheckError(f"image header gives an empty size {w} × {h}")
    if w * h > max_pixels:
        raise ImageCheckError(f"image too large: its header claims {w:,} × {h:,} = {w * h / 1e6:,.0f} MP "
                              f"(limit {max_pixels / 1e6:g} MP, refused before decoding)")
    return w, h


def image_size(src: str | Path | bytes, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[int, int]:
    """(width, height) from the header, without decoding; `ImageCheckError` when refused."""
    with _open(src) as im:
        return _check_header(im, max_pixels)


def check_image(src: str | Path | bytes, max_pixels: int = DEFAULT_MAX_PIXELS) -> tuple[int, int]:
    """(width, height) of a photo that decodes in full; `ImageCheckError` naming the problem otherwise."""
    if ImageFile.LOAD_TRUNCATED_IMAGES:
        raise RuntimeError("PIL.ImageFile.LOAD_TRUNCATED_IMAGES is set: truncated photos would pass")
    with _open(src) as im:
        w, h = _check_header(im, max_pixels)
        if im.format in ("JPEG", "MPO"):
            im.draft("L", (max(1, w // 8), max(1, h // 8)))
        try:
            im.load()
        except (OSError, SyntaxError, ValueError, EOFError) as e:
            truncated = "truncated" in str(e).lower()
            kind = "JPEG" if im.format == "MPO" else im.format  # Pillow's name for a JPEG with MPF previews
            raise ImageCheckError(f"truncated {kind} (the data ends before the image does)" if truncated
                                  else f"{kind} does not decode: {e}") from None
        return w, h


def image_problem(src: str | Path | bytes, max_pixels: int = DEFAULT_MAX_PIXELS) -> str | None:
    """Why a photo (a path or its bytes) is not usable, in one line; None when it decodes in full."""
    try:
        check_image(src, max_pixels)
    except ImageCheckError as e:
        return str(e)
    except MemoryError:
        return "image too large to decode in the memory available"
    return None
