"""A plain RGB-D capture as v2r cases: frames of depth + liver mask (+ RGB), one intrinsics file.

Layout of SRC::

    <stem>_depth.png | .npy | .exr   depth along z; 16-bit PNG, or float / integer array;
                                     multiplied by ``depth_scale`` to mm (default 1: mm);
                                     0, NaN or inf = no depth
    <stem>_mask.png                  liver mask, {0, 1} or {0, 255} (liver = non-zero)
    <stem>_rgb.png                   RGB frame (optional)
    intrinsics.json | .yml | .yaml   pinhole K, image size, optional distortion (:mod:`.intrinsics`)

Frames are taken in the natural order of their stems and grouped into F-view cases of
consecutive frames; the views of a case share one camera pose (identity
``world_from_camera``), as in a near-static window. Each view's cloud is its depth
back-projected inside the mask. When the intrinsics have lens distortion, images, masks
and depth are first undistorted to the ideal pinhole camera with the same K
(:mod:`.undistort`), which is the camera written to ``camera.json``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..geometry.camera import backproject_depth
from ..io.case import Case, View, read_image
from ..io.decoding import check_image, decode_image, load_npy
from ..errors import InputError, missing_folder
from .caseset import ImportedCase, ImportReport, natural_key, subsample, windows, write_case_set
from .intrinsics import Intrinsics, read_intrinsics
from .labels import liver_mask
from .undistort import UndistortMap, undistort_frame, undistort_map
from .units import UNIT_MM, check_depth_mm, read_mesh_mm

DEPTH_SUFFIXES = (".png", ".npy", ".exr")
INTRINSICS_NAMES = ("intrinsics.json", "intrinsics.yml", "intrinsics.yaml")
DEPTH_HINT = "pass --depth-scale (mm per depth unit, e.g. 1000 for metres)"


@dataclass(frozen=True)
class RGBDSettings:
    """views: frames per case (F); depth_scale: mm per unit of the depth files;
    mesh_units: unit of the preop mesh file ("mm", "cm" or "m"); undistort: undistort
    when the intrinsics carry distortion (False imports the frames as if pinhole);
    max_points: keep at most this many points per view (seeded subset), None = all;
    write_depth: also write each view's depth.npy (mm, after undistortion); preop_posterior:
    the mesh frame's posterior direction, recorded in every case.json (None: unknown;
    :func:`v2r.io.case.parse_posterior`)."""

    views: int = 3
    depth_scale: float = 1.0
    mesh_units: str = "mm"
    undistort: bool = True
    max_points: int | None = None
    write_depth: bool = False
    seed: int = 0
    preop_posterior: tuple[float, float, float] | None = None

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "views": "[1, inf)", "depth_scale": "(0, inf)", "max_points": "[1, inf)", "seed": "[0, 4294967295]",
        "preop_posterior": "[-1, 1]"
    }

    def __post_init__(self):
        if self.views < 1:
            raise InputError(None, f"views must be >= 1, got {self.views}")
        if not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise InputError(None, f"depth scale must be a number > 0, got {self.depth_scale}")
        if self.mesh_units not in UNIT_MM:
            raise InputError(None, f"unknown mesh unit {self.mesh_units!r} (choose from {', '.join(UNIT_MM)})")
        if self.max_points is not None and self.max_points < 1:
            raise InputError(None, f"max_points must be >= 1, got {self.max_points}")


@dataclass(frozen=True)
class RGBDFrame:
    """The files of one frame."""

    stem: str
    depth: Path
    mask: Path
    rgb: Path | None = None


def find_intrinsics(src: Path, given: Path | None = None) -> Path:
    """``given``, or the one intrinsics file of SRC."""
    if given is not None:
        return Path(given)
    found = [src / n for n in INTRINSICS_NAMES if (src / n).is_file()]
    if not found:
        raise InputError(src / INTRINSICS_NAMES[0], "missing (or intrinsics.yml / intrinsics.yaml)")
    if len(found) > 1:
        raise InputError(src, f"several intrinsics files ({', '.join(p.name for p in found)}); keep one or pass --intrinsics")
    return found[0]


def list_frames(src: Path) -> list[RGBDFrame]:
    """Every frame of SRC in natural stem order; each needs one depth file and a mask."""
    src = Path(src)
    if not src.is_dir():
        raise missing_folder(src)
    kinds: dict[str, dict[str, list[Path]]] = {}
    for p in src.iterdir():
        for kind in ("depth", "mask", "rgb"):
            tail = f"_{kind}"
            if p.is_file() and p.stem.endswith(tail) and (p.suffix.lower() in DEPTH_SUFFIXES if kind == "depth"
                                                          else p.suffix.lower() == ".png"):
                kinds.setdefault(p.stem[: -len(tail)], {}).setdefault(kind, []).append(p)
    if not kinds:
        raise InputError(src, "no frame found (expected <stem>_depth.png|.npy|.exr and <stem>_mask.png)")
    frames = []
    for stem in sorted(kinds, key=natural_key):
        k = kinds[stem]
        if "depth" not in k:
            raise InputError(src / f"{stem}_depth.png", "missing (or .npy / .exr)")
        if len(k["depth"]) > 1:
            raise InputError(src, f"frame {stem!r} has several depth files ({', '.join(p.name for p in k['depth'])})")
        if "mask" not in k:
            raise InputError(src / f"{stem}_mask.png", "missing")
        frames.append(RGBDFrame(stem, k["depth"][0], k["mask"][0], k.get("rgb", [None])[0]))
    return frames


def _read_exr(path: Path) -> np.ndarray:
    """The depth channel of an OpenEXR file: OpenCV when built with OpenEXR, else the OpenEXR package."""
    import cv2

    if cv2.haveImageReader(str(path)):
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is not None:
            return img if img.ndim == 2 else img[..., 0]
    try:
        import OpenEXR
    except ImportError:
        raise InputError(path, "reading .exr needs the OpenEXR package (pip install openexr) "
                               "or an OpenCV built with OpenEXR") from None
    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            for name in ("Z", "Y", "R", "depth", "RGB", "RGBA"):
                if name in ch:
                    px = ch[name].pixels
                    return px if px.ndim == 2 else px[..., 0]
            if len(ch) == 1:
                return next(iter(ch.values())).pixels
    except (OSError, RuntimeError) as e:
        raise InputError(path, f"unreadable OpenEXR file ({e})") from None
    raise InputError(path, f"no depth channel (Z, Y, R or depth) among {sorted(ch)}")


def read_depth(path: Path, depth_scale: float = 1.0, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) float32 depth along z in mm (file value x ``depth_scale``); 0 = no depth.
    size: the expected (H, W), checked from the file's header before it is decoded."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        raw = load_npy(path, size, "depth array", against="the intrinsics are for")
    elif suffix == ".exr":
        check_image(path, size, "depth", against="the intrinsics are for")
        raw = _read_exr(path)
    else:
        raw = decode_image(path, "depth", size, png=True, against="the intrinsics are for")
        if raw.dtype == np.uint8:
            raise InputError(path, "8-bit depth PNG: 256 levels cannot hold a depth in mm; write 16-bit PNG, .npy or .exr")
    if raw.ndim != 2 or not (np.issubdtype(raw.dtype, np.floating) or np.issubdtype(raw.dtype, np.integer)):
        raise InputError(path, f"depth must be one channel of numbers, got {raw.dtype} of shape {raw.shape}")
    d = raw.astype(np.float64)
    d[~np.isfinite(d)] = 0.0  # sensors mark missing depth with NaN or inf
    if (d < 0).any():
        raise InputError(path, f"depth has {int((d < 0).sum())} negative value(s) (0 = no depth)")
    return (d * depth_scale).astype(np.float32)


def _check_size(path: Path, shape: tuple[int, ...], size: tuple[int, int], what: str) -> None:
    if tuple(shape[:2]) != tuple(size):
        raise InputError(path, f"{what} is {shape[1]} x {shape[0]} but the intrinsics are for "
                               f"{size[1]} x {size[0]} (width x height)")


def frame_view(frame: RGBDFrame, intr: Intrinsics, umap: UndistortMap | None, name: str,
               s: RGBDSettings) -> View:
    """One frame as a View: undistorted (when ``umap``), depth back-projected inside the mask."""
    cam = intr.camera
    depth = read_depth(frame.depth, s.depth_scale, cam.size)
    _check_size(frame.depth, depth.shape, cam.size, "depth")
    check_image(frame.mask, cam.size, "mask", png=True, against="the intrinsics are for")
    mask = liver_mask(frame.mask, "nonzero")
    _check_size(frame.mask, mask.shape, cam.size, "mask")
    image = read_image(frame.rgb, cam.size) if frame.rgb is not None else None
    if not mask.any():
        raise InputError(frame.mask, "mask is empty (no liver pixel)")
    check_depth_mm(frame.depth, depth, mask, DEPTH_HINT)
    ignore = None
    if umap is not None:
        mask, depth, image = undistort_frame(umap, mask, depth, image)
        outside = umap.outside
        ignore = outside if outside.any() else None
        if not mask.any():
            raise InputError(frame.mask, "mask is empty after undistortion")
    pts = backproject_depth(depth, cam, mask)
    if len(pts) == 0:
        raise InputError(frame.depth, "no depth > 0 inside the mask")
    pts = subsample(pts, s.max_points, s.seed)
    return View(name, cam, mask, pts, depth if s.write_depth else None, image, ignore)


# Undistortion may leave the corners of the ideal image without a source pixel; a
# calibration that leaves most of it empty (k1 = 1e6, a sign error) is not a laparoscope's.
MAX_OUTSIDE = 0.5


def checked_undistort_map(intr: Intrinsics, path: Path) -> UndistortMap:
    """The undistortion map of ``intr``; InputError when most ideal pixels have no source."""
    umap = undistort_map(intr.camera, intr.distortion)
    outside = float(umap.outside.mean())
    if outside > MAX_OUTSIDE:
        raise InputError(path, f"the distortion coefficients {np.round(intr.distortion, 6).tolist()} leave "
                               f"{outside:.0%} of the undistorted image without a source pixel: not a plausible "
                               "lens calibration (check their values and order: k1 k2 p1 p2 k3 ...)")
    return umap


def iter_cases(groups, intr: Intrinsics, preop, src: Path, s: RGBDSettings,
               meta: dict, umap: UndistortMap | None = None) -> Iterator[ImportedCase]:
    for i, frames in enumerate(groups):
        views = tuple(frame_view(f, intr, umap, f"view{j}", s) for j, f in enumerate(frames))
        stems = [f.stem for f in frames]
        notes = (f"RGB-D capture {src.name}, frames {', '.join(stems)}; no ground truth; the views share one "
                 "camera pose (identity world_from_camera: near-static window, assumed)"
                 + ("; undistorted to the ideal pinhole camera" if umap is not None else "")
                 + ("; lens distortion NOT corrected" if intr.distorted and umap is None else ""))
        extra = {"rgbd": {**meta, "frames": stems}}
        yield ImportedCase(f"rgbd-{i:03d}", Case(preop, views, None, notes, None, extra), tuple(stems))


def import_rgbd(src: str | Path, out_dir: str | Path, mesh: str | Path, settings: RGBDSettings = RGBDSettings(),
                intrinsics: str | Path | None = None, overwrite: bool = False) -> ImportReport:
    """Import the RGB-D frames of ``src`` with preop ``mesh`` into ``out_dir``, one case per
    group of ``settings.views`` consecutive frames, atomically."""
    src = Path(src)
    frames = list_frames(src)
    intr_path = find_intrinsics(src, intrinsics)
    intr = read_intrinsics(intr_path)
    preop = read_mesh_mm(mesh, settings.mesh_units, "pass --mesh-units (mm, cm or m)")
    groups, left = windows(frames, settings.views)
    undistorted = intr.distorted and settings.undistort
    umap = checked_undistort_map(intr, intr_path) if undistorted else None
    meta = {"source": str(src), "intrinsics": str(intr_path), "depth_scale_mm": settings.depth_scale,
            "distortion": intr.distortion.tolist(), "undistorted": undistorted}
    manifest = {"importer": "rgbd", "source": str(src), "mesh": str(mesh), "intrinsics": str(intr_path),
                "settings": asdict(settings)}
    return write_case_set(iter_cases(groups, intr, preop, src, settings, meta, umap), out_dir, manifest, overwrite,
                          [f.stem for f in left], settings.preop_posterior)
