"""Bounded decoding: an image's or an array's header is read before its data.

A PNG may declare 60000 x 60000 pixels in a few hundred bytes, and a real 20000 x 20000
one decodes to a gigabyte before anything compares its size with the camera's. So every
image and ``.npy`` array v2r reads is first checked from its header: its format, its size
against the expected one (the camera's, when known) and against ``MAX_PIXELS``.
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError, first_line, missing

# 40 million pixels: more than an 8K frame (33 MP); a mask of it is 40 MB, decoded.
MAX_PIXELS = 40_000_000
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_MAGIC = ((b"\xff\xd8\xff", "JPEG"), (b"GIF8", "GIF"), (b"BM", "BMP"), (b"II*\x00", "TIFF"), (b"MM\x00*", "TIFF"),
          (b"RIFF", "WebP"), (b"\x76\x2f\x31\x01", "OpenEXR"), (b"\x93NUMPY", "a numpy array"))


def sniff(head: bytes) -> str:
    """The format of a file from its first bytes: "PNG", "JPEG", ... or "unknown"."""
    if head.startswith(PNG_SIGNATURE):
        return "PNG"
    return next((name for magic, name in _MAGIC if head.startswith(magic)), "unknown")


def check_pixels(path: Path, width: int, height: int, what: str = "image") -> None:
    """InputError when ``width`` x ``height`` exceeds ``MAX_PIXELS`` (or is not positive)."""
    if width <= 0 or height <= 0:
        raise InputError(path, f"{what} declares {width} x {height} pixels")
    if width * height > MAX_PIXELS:
        raise InputError(path, f"{what} declares {width} x {height} pixels, more than v2r decodes "
                               f"({MAX_PIXELS / 1e6:g} million)")


def image_header(path: str | Path, what: str = "image") -> tuple[str, int, int]:
    """(format, width, height) from the header of an image file, nothing decoded.

    PNG's IHDR is read directly; other formats through Pillow's lazy open. InputError when
    the file is missing, empty, or of no format v2r knows.
    """
    path = Path(path)
    if not path.is_file():  # a FIFO would block the read below forever
        raise missing(path)
    try:
        with open(path, "rb") as f:
            head = f.read(33)
    except (FileNotFoundError, IsADirectoryError):
        raise missing(path) from None
    except OSError as e:
        raise InputError(path, f"unreadable ({e.strerror})") from None
    fmt = sniff(head)
    if fmt == "PNG":
        if len(head) < 24 or head[12:16] != b"IHDR":
            raise InputError(path, f"unreadable {what}: a PNG without its IHDR header")
        w, h = struct.unpack(">II", head[16:24])
        return fmt, int(w), int(h)
    if fmt == "OpenEXR":
        w, h = _exr_size(path, what)
        return fmt, w, h
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:  # lazy: reads the header only
                return im.format or fmt, int(im.size[0]), int(im.size[1])
    except Image.DecompressionBombError:
        raise InputError(path, f"{what} declares more pixels than v2r decodes ({MAX_PIXELS / 1e6:g} million)") from None
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError, struct.error) as e:
        raise InputError(path, f"unreadable {what} ({fmt if fmt != 'unknown' else 'not an image file'}: "
                               f"{first_line(e)})") from None


def _exr_size(path: Path, what: str) -> tuple[int, int]:
    """(width, height) from an OpenEXR header's ``dataWindow`` (Pillow cannot read EXR)."""
    with open(path, "rb") as f:
        head = f.read(65536)
    i = 8  # magic and version
    while i < len(head) and head[i] != 0:
        try:
            name_end = head.index(b"\0", i)
            type_end = head.index(b"\0", name_end + 1)
            (size,) = struct.unpack("<i", head[type_end + 1:type_end + 5])
        except (ValueError, struct.error):
            break
        value = head[type_end + 5:type_end + 5 + max(size, 0)]
        if head[i:name_end] == b"dataWindow" and len(value) == 16:
            x0, y0, x1, y1 = struct.unpack("<4i", value)
            return x1 - x0 + 1, y1 - y0 + 1
        i = type_end + 5 + max(size, 0)
    raise InputError(path, f"unreadable {what} (an OpenEXR file without a dataWindow)")


def check_image(path: str | Path, size: tuple[int, int] | None = None, what: str = "image", png: bool = False,
                against: str = "the camera is") -> tuple[int, int]:
    """Check an image from its header before decoding it; returns its (height, width).

    size: the expected (height, width), or None. png: refuse other formats (a mask saved as
    JPEG has lossy, blurred edges). Refuses more than ``MAX_PIXELS``.
    """
    fmt, w, h = image_header(path, what)
    if png and fmt != "PNG":
        raise InputError(path, f"{what} is a {fmt} file, not a PNG (a lossy format blurs a mask's edges; "
                               "save it as PNG)")
    check_pixels(Path(path), w, h, what)
    if size is not None and (h, w) != tuple(size):
        raise InputError(path, f"{what} is {w} x {h} but {against} {size[1]} x {size[0]} (width x height)")
    return h, w


def decode_image(path: str | Path, what: str = "image", size: tuple[int, int] | None = None, png: bool = False,
                 against: str = "the camera is") -> np.ndarray:
    """Decode an image after :func:`check_image`, with Pillow (which raises, where OpenCV's
    codecs print to stderr): (H, W) for gray (uint8, or uint16 for 16-bit), (H, W, C) for
    colour, channels in RGB(A) order; a palette image is expanded to its colours."""
    from PIL import Image, UnidentifiedImageError

    check_image(path, size, what, png, against)
    try:
        with Image.open(path) as im:
            if im.mode in ("P", "PA"):
                im = im.convert("RGBA" if "transparency" in im.info or im.mode == "PA" else "RGB")
            elif im.mode == "1":
                im = im.convert("L")
            elif im.mode.startswith("I;16"):
                im = im.convert("I;16")
            arr = np.asarray(im)
    except (OSError, UnidentifiedImageError, ValueError, SyntaxError, struct.error, EOFError) as e:
        raise InputError(path, f"unreadable {what} ({first_line(e)})") from None
    return arr


def load_npy(path: str | Path, shape: tuple[int, ...] | None = None, what: str = "array",
             max_elements: int = MAX_PIXELS, against: str = "the camera is") -> np.ndarray:
    """A ``.npy`` array, its header checked first: no pickles, at most ``max_elements``
    values, and ``shape`` when given. InputError on anything else (a truncated file too)."""
    path = Path(path)
    if not path.is_file():  # a FIFO would block the read below forever
        raise missing(path)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                hdr_shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                hdr_shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"unknown .npy version {version}")
    except (FileNotFoundError, IsADirectoryError):
        raise missing(path) from None
    except Exception:  # numpy's header parser raises many kinds (ValueError, SyntaxError, TokenError, ...)
        raise InputError(path, f"unreadable {what} (not a valid .npy file)") from None
    if dtype.hasobject:
        raise InputError(path, f"{what} holds Python objects; v2r reads numbers only")
    n = int(np.prod(hdr_shape, dtype=np.float64)) if hdr_shape else 1
    if n > max_elements:
        raise InputError(path, f"{what} declares shape {tuple(hdr_shape)}, more than v2r reads "
                               f"({max_elements / 1e6:g} million values)")
    if shape is not None and tuple(hdr_shape) != tuple(shape):
        raise InputError(path, f"{what} is {tuple(hdr_shape)} but {against} {tuple(shape)} (height, width)")
    try:
        return np.load(path, allow_pickle=False)
    except Exception:  # numpy raises several kinds (and misleading texts) on a truncated file
        raise InputError(path, f"unreadable {what} (not a valid .npy file)") from None
