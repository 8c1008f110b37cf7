"""Camera intrinsics and lens distortion from the files captures come with.

Accepted files (pixels, OpenCV pinhole convention of :mod:`v2r.geometry.camera`):

- JSON (``intrinsics.json``): ``width``, ``height`` and either ``fx fy cx cy`` or a 3 x 3
  ``K``; numbers may be strings (the P2ILF ``camera.json``). Distortion, optional: a list
  under ``dist`` / ``distortion`` / ``dist_coeffs`` / ``distortion_coefficients`` / ``D``
  in OpenCV order (k1, k2, p1, p2[, k3[, k4, k5, k6]]), or named keys ``k1 k2 k3 p1 p2``
  (and ``k4 k5 k6``, OpenCV's rational-model terms). A non-zero ``skew`` is refused.
- OpenCV YAML (``%YAML:1.0``, written by ``cv::FileStorage``, e.g. OpenCV's calibration
  sample): ``camera_matrix`` (or ``K``), ``distortion_coefficients`` (or ``D``),
  ``image_width``, ``image_height``.
- Plain YAML with the same keys, matrices as nested lists or ``{rows, cols, data}``
  (the ROS ``camera_info`` layout).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry.camera import Camera
from ..io.decoding import check_pixels
from ..io.case import check_intrinsics_range
from ..errors import InputError, first_line, missing
from ..io.jsonio import read_json

K_KEYS = ("K", "camera_matrix", "cameraMatrix", "cam_K")
DIST_KEYS = ("dist", "distortion", "dist_coeffs", "distortion_coefficients", "distCoeffs", "D")
# OpenCV's order of the distortion vector (rational model; thin-prism terms are not read).
DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
WIDTH_KEYS = ("width", "image_width", "imageWidth")
HEIGHT_KEYS = ("height", "image_height", "imageHeight")


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """camera: pinhole intrinsics, identity pose. distortion: (n,) float64 OpenCV
    coefficients k1, k2, p1, p2, k3, ... (unitless, n = 0 when none)."""

    camera: Camera
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.distortion != 0))


# YAML files of captures are small; a bigger one is not a calibration or pose file.
MAX_YAML_BYTES = 16 * 2**20


def read_yaml(path: str | Path, strings: bool = False):
    """Parse a YAML file (Python-style flow dicts included). ``strings``: keep every scalar
    a string (so keys such as ``00012`` are not read as octal numbers).

    Bounded: at most ``MAX_YAML_BYTES``, no anchors or aliases (a few lines of aliases
    expand to billions of nodes), nesting as deep as Python's recursion allows."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise missing(path)
    if path.stat().st_size > MAX_YAML_BYTES:
        raise InputError(path, f"is larger than a YAML calibration or pose file may be ({MAX_YAML_BYTES // 2**20} MB)")

    base = yaml.BaseLoader if strings else yaml.SafeLoader

    class Loader(base):
        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent):
                raise yaml.composer.ComposerError(None, None, "YAML aliases (*name) are not accepted",
                                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)

    try:
        with open(path, encoding="utf-8") as f:
            return yaml.load(f, Loader=Loader)
    except RecursionError:
        raise InputError(path, "not valid YAML (nested too deeply)") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise InputError(path, f"not valid YAML ({first_line(e)})") from None


def _number(path: Path, value, what: str) -> float:
    if isinstance(value, bool):  # JSON / YAML true would be read as 1
        raise InputError(path, f"{what} is not a number: {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):
        raise InputError(path, f"{what} is not a number: {value!r}") from None
    if not math.isfinite(x):
        raise InputError(path, f"{what} is not finite: {value!r}")
    return x


def _holds_bool(value) -> bool:
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, bool):
            return True
        if isinstance(v, (list, tuple)):
            stack += v
    return False


def _matrix(path: Path, value, what: str) -> np.ndarray:
    """Nested lists, a flat list, or ``{rows, cols, data}`` -> float64 array."""
    if isinstance(value, dict) and "data" in value:
        value = value["data"]
    if _holds_bool(value):  # true would be read as 1
        raise InputError(path, f"'{what}' must be numbers, got {value!r}")
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(path, f"'{what}' must be numbers, got {value!r}") from None
    if not np.isfinite(a).all():
        raise InputError(path, f"'{what}' has non-finite values")
    return a


def _first(d: dict, keys: tuple[str, ...]):
    for k in keys:
        if k in d and d[k] is not None:
            return k, d[k]
    return None, None


def camera_from_k(path: Path, k: np.ndarray, width: int, height: int) -> Camera:
    """A Camera from a 3 x 3 (or 9-value) K; refuses skew and a last row other than (0, 0, 1)."""
    k = np.asarray(k, dtype=np.float64)
    if k.size != 9:
        raise InputError(path, f"K must have 9 values (3 x 3), got {k.size}")
    k = k.reshape(3, 3)
    if abs(k[0, 1]) > 1e-6 * abs(k[0, 0]) or np.abs(k[1, 0]) > 1e-9 or not np.allclose(k[2], [0, 0, 1]):
        raise InputError(path, f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {k.tolist()}")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise InputError(path, f"fx and fy must be > 0, got {k[0, 0]:g} and {k[1, 1]:g}")
    check_intrinsics_range(path, {"fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2]})
    return Camera(width, height, k[0, 0], k[1, 1], k[0, 2], k[1, 2])


def intrinsics_from_dict(path: str | Path, d: dict) -> Intrinsics:
    """Intrinsics from a parsed JSON / YAML mapping (keys in the module doc)."""
    path = Path(path)
    if not isinstance(d, dict):
        raise InputError(path, "expected a mapping of intrinsics")
    size = []
    for keys in (WIDTH_KEYS, HEIGHT_KEYS):
        key, val = _first(d, keys)
        if key is None:
            raise InputError(path, f"missing '{keys[0]}' (image size in pixels)")
        x = _number(path, val, f"'{key}'")
        if x <= 0 or x != int(x):
            raise InputError(path, f"'{key}' must be a whole number of pixels > 0, got {val!r}")
        size.append(int(x))
    w, h = size
    check_pixels(path, w, h, "camera")
    key, val = _first(d, K_KEYS)
    if key is not None:
        cam = camera_from_k(path, _matrix(path, val, key), w, h)
    else:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise InputError(path, f"missing {', '.join(repr(m) for m in missing)} (or a 3 x 3 'K')")
        kk = np.array([[_number(path, d["fx"], "'fx'"), 0, _number(path, d["cx"], "'cx'")],
                       [0, _number(path, d["fy"], "'fy'"), _number(path, d["cy"], "'cy'")], [0, 0, 1]])
        cam = camera_from_k(path, kk, w, h)
    if "skew" in d and _number(path, d["skew"], "'skew'") != 0:
        raise InputError(path, f"a non-zero skew ({d['skew']}) is not supported")
    key, val = _first(d, DIST_KEYS)
    if key is not None:
        dist = _matrix(path, val, key).reshape(-1)
        if dist.size not in (0, 4, 5, 8):
            raise InputError(path, f"'{key}' must have 4, 5 or 8 coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]), "
                                   f"got {dist.size}")
    else:
        named = [_number(path, d.get(n, 0.0), f"'{n}'") for n in DIST_NAMES]
        dist = np.asarray(named[: 8 if any(named[5:]) else 5], dtype=np.float64)
    return Intrinsics(cam, dist)


def _read_opencv_yaml(path: Path) -> dict:
    """The nodes of a ``cv::FileStorage`` YAML file that describe a camera, as a plain dict."""
    import cv2

    def refused(e: Exception) -> InputError:
        cause = e.__cause__ or e  # OpenCV's parse errors can surface as SystemError wrapping cv2.error
        lines = str(cause).strip().splitlines()
        return InputError(path, f"not a readable OpenCV YAML file ({lines[-1] if lines else type(cause).__name__})")

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:
        raise refused(e) from None
    try:
        out = {}
        for key in K_KEYS + DIST_KEYS + WIDTH_KEYS + HEIGHT_KEYS + ("fx", "fy", "cx", "cy", "skew"):
            node = fs.getNode(key)
            if node.empty():
                continue
            if node.isMap() or node.isSeq():
                m = node.mat()
                out[key] = m.tolist() if m is not None else [node.at(i).real() for i in range(node.size())]
            else:
                out[key] = node.real()
        return out
    except (cv2.error, SystemError) as e:
        raise refused(e) from None
    finally:
        fs.release()


def read_intrinsics(path: str | Path) -> Intrinsics:
    """Read intrinsics (and distortion) from JSON, OpenCV YAML or plain YAML (see the module doc)."""
    path = Path(path)
    if not path.is_file():
        raise missing(path)
    if path.suffix.lower() == ".json":
        return intrinsics_from_dict(path, read_json(path))
    if path.suffix.lower() in (".yml", ".yaml"):
        with open(path, errors="replace") as f:
            head = f.readline()
        d = _read_opencv_yaml(path) if head.startswith("%YAML") else read_yaml(path)
        return intrinsics_from_dict(path, d)
    raise InputError(path, "intrinsics must be a .json, .yml or .yaml file")
