"""The v2r case: one preoperative liver and F intraoperative views (format ``v2r-case/1``).

See ``docs/case-format.md``. All lengths are millimetres; images follow the
OpenCV conventions of :mod:`v2r.geometry.camera`. Loading validates everything and
raises :class:`~v2r.errors.InputError` naming the file and the problem.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import trimesh

from .atomic import atomic_dir
from ..geometry.camera import Camera, backproject_depth
from .decoding import check_pixels, decode_image, load_npy
from ..errors import InputError, missing
from .jsonio import read_json, write_json
from .plausibility import check_case, check_mesh
from ..geometry.transform import POSE_TRANSLATION_MM, Similarity, is_rotation, transform_points
from .units import UNIT_MM

FORMAT = "v2r-case/1"
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off")
# A liver is ~150-250 mm across; anything under 1 unit across is almost surely metres.
METRES_EXTENT = 1.0
# Focal lengths and principal points in pixels: an image v2r reads has at most 40 million pixels,
# and past ~1e38 px the fit's float32 projections overflow (fx = 1e40 was a traceback).
MAX_INTRINSIC_PX = 1e7


def metres_hint(what: str, advice: str = "convert the case with `v2r convert-units CASE_DIR OUT_DIR --from m`") -> str:
    return f"{what} looks like metres, but v2r works in millimetres; {advice}"


@dataclass(frozen=True, eq=False)
class View:
    """One intraoperative view.

    camera: intrinsics and ``world_from_camera``.
    mask: (H, W) bool, True = liver.
    points: (N, 3) float64, observed cloud Q_v in this view's camera frame, mm.
    depth: (H, W) float32 mm along z (0 = none), or None.
    image: (H, W, 3) uint8 RGB, or None (overlays only).
    ignore: (H, W) bool, True = the liver may be hidden here (instruments,
      highlights, border): silhouette terms and Dice skip these pixels; or None.
    """

    name: str
    camera: Camera
    mask: np.ndarray
    points: np.ndarray
    depth: np.ndarray | None = None
    image: np.ndarray | None = None
    ignore: np.ndarray | None = None

    @property
    def points_world(self) -> np.ndarray:
        """(N, 3) the observed cloud in the world frame, mm."""
        return transform_points(self.camera.world_from_camera, self.points)

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels where the silhouette is known (not ignored)."""
        return np.ones_like(self.mask) if self.ignore is None else ~self.ignore


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Synthetic cases only. transform: the true similarity preop -> world (rigid part);
    deformed: (V, 3) preop vertices under the true deformation, world frame, mm.
    targets: (T, 3) subsurface targets inside the preop volume, preop frame, mm, or None;
    targets_deformed: (T, 3) the same targets under the true deformation, world frame, mm."""

    transform: Similarity
    deformed: np.ndarray
    targets: np.ndarray | None = None
    targets_deformed: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class Case:
    """preop: the preoperative surface (vertices in mm, its own frame).
    views: the F views. gt: ground truth or None. path: the folder it came from.
    warnings: what :mod:`v2r.io.plausibility` found doubtful when it was loaded.
    posterior: (3,) unit vector in the preop frame pointing to the patient's posterior
    (case.json ``preop_frame.posterior``: a CT-space mesh knows it), or None: unknown."""

    preop: trimesh.Trimesh
    views: tuple[View, ...]
    gt: GroundTruth | None = None
    notes: str = ""
    path: Path | None = None
    extra: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    posterior: np.ndarray | None = None

    @property
    def name(self) -> str:
        return self.path.name if self.path is not None else "case"


# ---------------------------------------------------------------- readers

def _finite_number(path: Path, d: dict, key: str, positive: bool = False) -> float:
    if key not in d:
        raise InputError(path, f"missing '{key}'")
    if isinstance(d[key], bool):  # JSON true would be read as 1
        raise InputError(path, f"'{key}' is not a number: {json.dumps(d[key])}")
    try:
        x = float(d[key])
    except (TypeError, ValueError, OverflowError):
        raise InputError(path, f"'{key}' is not a number: {d[key]!r}") from None
    if not math.isfinite(x):
        raise InputError(path, f"'{key}' is not finite: {d[key]!r}")
    if positive and x <= 0:
        raise InputError(path, f"'{key}' must be > 0, got {x:g}")
    return x


# The posterior direction of the frames a CT-space mesh keeps (docs/case-format.md).
POSTERIOR_OF_FRAME = {"lps": (0.0, 1.0, 0.0), "ras": (0.0, -1.0, 0.0)}


def parse_posterior(text: str) -> tuple[float, float, float]:
    """``lps``, ``ras`` (the frame a CT-space mesh was exported in) or ``x,y,z`` (the
    direction itself, preop frame) -> the preop frame's posterior direction, unit length.
    InputError when it is none of these."""
    key = str(text).strip().lower()
    if key in POSTERIOR_OF_FRAME:
        return POSTERIOR_OF_FRAME[key]
    try:
        v = np.array([float(c) for c in key.split(",")], dtype=np.float64)
    except ValueError:
        v = np.zeros(0)
    if len(v) != 3 or (u := unit_direction(v)) is None:
        raise InputError(None, f"preop frame {text!r} is not one of {', '.join(POSTERIOR_OF_FRAME)} or a "
                               "non-zero direction x,y,z (the preop frame's posterior)")
    return tuple(float(c) for c in u)


def unit_direction(v: np.ndarray) -> np.ndarray | None:
    """``v`` scaled to length 1, or None when it is zero or not finite. Divided by its largest
    component first: the norm of (1e308, 1e308, 0) overflows to inf, and v / inf is (0, 0, 0)."""
    v = np.asarray(v, dtype=np.float64)
    big = float(np.abs(v).max()) if v.size else 0.0
    if not np.isfinite(v).all() or big == 0.0:
        return None
    v = v / big
    return v / np.linalg.norm(v)


def read_posterior(path: Path, frame) -> np.ndarray | None:
    """case.json's ``preop_frame`` ({"posterior": [x, y, z]}, the preop frame's posterior
    direction, any length > 0) as a (3,) unit vector; None when it is absent."""
    if frame is None:
        return None
    if not isinstance(frame, dict) or set(frame) - {"posterior"}:
        raise InputError(path, "'preop_frame' must be {\"posterior\": [x, y, z]} (the preop frame's posterior direction)")
    v = frame.get("posterior")
    if not isinstance(v, list) or len(v) != 3 or not all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                                          for c in v):
        raise InputError(path, f"'preop_frame.posterior' must be three numbers, got {json.dumps(v)}")
    u = unit_direction(v)
    if u is None:
        raise InputError(path, f"'preop_frame.posterior' must be a finite, non-zero direction, got {json.dumps(v)}")
    return u


def check_intrinsics_range(path: Path, values: dict[str, float]) -> None:
    """InputError for an intrinsic (name -> px) past ``MAX_INTRINSIC_PX``: camera.json's and
    the importers' alike, so that no import writes a case that check refuses."""
    for k, x in values.items():
        if not abs(x) <= MAX_INTRINSIC_PX:
            raise InputError(path, f"'{k}' is {x:g} px, beyond {MAX_INTRINSIC_PX:g} px: no calibration of an image "
                                   "v2r reads (are the intrinsics in pixels?)")


def read_camera(path: Path, length_scale: float = 1.0) -> Camera:
    """Read ``camera.json`` (see the module doc of :mod:`v2r.geometry.camera` for conventions).
    ``length_scale`` multiplies the pose's translation (unit conversion)."""
    d = read_json(path)
    w = _finite_number(path, d, "width", positive=True)
    h = _finite_number(path, d, "height", positive=True)
    if w != int(w) or h != int(h):
        raise InputError(path, f"width and height must be whole pixels, got {w:g} x {h:g}")
    check_pixels(path, int(w), int(h), "camera")
    vals = {k: _finite_number(path, d, k, positive=k in ("fx", "fy")) for k in ("fx", "fy", "cx", "cy")}
    check_intrinsics_range(path, vals)
    pose = np.eye(4)
    if d.get("world_from_camera") is not None:
        try:
            pose = np.asarray(d["world_from_camera"], dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(path, "'world_from_camera' must be a 4 x 4 matrix of numbers") from None
        if pose.shape != (4, 4) or not np.isfinite(pose).all():
            raise InputError(path, f"'world_from_camera' must be a finite 4 x 4 matrix, got shape {pose.shape}")
        if not is_rotation(pose[:3, :3], atol=1e-3) or not np.allclose(pose[3], [0, 0, 0, 1]):
            raise InputError(path, "'world_from_camera' must be a rigid pose [R | t; 0 0 0 1] with R a rotation")
        pose[:3, 3] *= length_scale
        # The world is view0's camera frame, so every camera of a case is a laparoscope's reach from
        # it; coordinates near 1e300 overflow the distances of the seed's neighbour searches.
        if np.abs(pose[:3, 3]).max() > POSE_TRANSLATION_MM:
            raise InputError(path, f"'world_from_camera' translation {np.abs(pose[:3, 3]).max():.4g} mm is beyond "
                                   f"{POSE_TRANSLATION_MM:g} mm of the world frame (view0's camera): no laparoscope's "
                                   "pose; lengths are in mm")
    return Camera(int(w), int(h), world_from_camera=pose, **vals)


def read_mask(path: Path, size: tuple[int, int], what: str = "mask") -> np.ndarray:
    """Read an 8-bit single-channel PNG; non-zero = True. size: (H, W) expected."""
    if not path.is_file():
        raise missing(path)
    img = decode_image(path, what, size, png=True)
    if img.ndim != 2:
        raise InputError(path, f"{what} must be a single-channel 8-bit image, got {img.shape[2]} channels")
    if img.dtype != np.uint8:
        raise InputError(path, f"{what} must be 8-bit, got {img.dtype}")
    if img.shape != tuple(size):
        raise InputError(path, f"{what} is {img.shape[1]} x {img.shape[0]} but the camera is "
                               f"{size[1]} x {size[0]} (width x height)")
    return img > 0


def read_image(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Read an RGB(A) or gray image as (H, W, 3) uint8 RGB."""
    img = decode_image(path, "image", size)
    if img.dtype != np.uint8:  # 16-bit: keep the high byte, as OpenCV's colour reading does
        img = (img >> 8).astype(np.uint8) if img.dtype == np.uint16 else np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] != 3:
        img = img[..., :3] if img.shape[2] == 4 else np.repeat(img[..., :1], 3, axis=2)
    return np.ascontiguousarray(img)


def check_points(path: Path, pts: np.ndarray, what: str = "cloud") -> np.ndarray:
    """Validate (N, 3) points in mm: non-empty, finite, not metre-sized."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise InputError(path, f"{what} is empty")
    bad = ~np.isfinite(pts).all(1)
    if bad.any():
        raise InputError(path, f"{what} has {int(bad.sum())} point(s) with NaN or inf coordinates")
    if len(pts) > 1 and np.ptp(pts, axis=0).max() == 0.0:  # no unit makes one point a surface
        raise InputError(path, f"{what}'s {len(pts)} points all lie at one position: nothing of the surface to fit")
    if len(pts) > 1 and np.ptp(pts, axis=0).max() < METRES_EXTENT:
        raise InputError(path, metres_hint(f"{what} extent {np.ptp(pts, axis=0).max():.3g}"))
    return pts


def read_vertices(path: str | Path) -> np.ndarray:
    """The vertices of a point-cloud or mesh file (PLY, or any format trimesh reads) as
    (N, 3) float64 in the file's own unit, unchecked; InputError when missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise missing(path)
    try:
        geom = trimesh.load(str(path), process=False)
        if isinstance(geom, trimesh.Scene):  # what trimesh returns for a file with no vertices
            parts = [np.asarray(g.vertices) for g in geom.geometry.values()]
            pts = np.concatenate(parts) if parts else np.zeros((0, 3))
        else:
            pts = np.asarray(geom.vertices)
    except Exception as e:  # trimesh raises many kinds on corrupt files
        raise InputError(path, f"unreadable point cloud ({type(e).__name__}: {e})") from None
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


def read_points(path: Path, length_scale: float = 1.0) -> np.ndarray:
    """Read a point cloud (PLY; vertices of any mesh file) as (N, 3) float64, mm.
    ``length_scale`` converts the file's unit to mm (1000 for metres)."""
    return check_points(path, read_vertices(path) * length_scale, "point cloud")


def load_mesh(path: str | Path, length_scale: float = 1.0, metres_advice: str | None = None) -> trimesh.Trimesh:
    """Read a triangle mesh (PLY, OBJ, STL, OFF) with vertex order kept, in mm.

    ``length_scale`` converts the file's unit to mm (1000 for metres). ``metres_advice``: what
    the error for a mesh in metres tells to do (default: ``v2r convert-units`` the case).

    Raises InputError when missing, unreadable, faceless, non-finite, in metres, or not a
    plausible surface (face indices out of range, fewer than 4 faces, flat:
    :func:`v2r.io.plausibility.check_mesh`, whose warnings go to ``mesh.metadata["warnings"]``).
    """
    path = Path(path)
    if not path.is_file():
        raise missing(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(path, f"unsupported mesh type '{path.suffix}' (use {', '.join(MESH_SUFFIXES)})")
    try:
        geom = trimesh.load(str(path), process=False, maintain_order=True, skip_materials=True)
    except Exception as e:
        raise InputError(path, f"unreadable mesh ({type(e).__name__}: {e})") from None
    if isinstance(geom, trimesh.Scene):
        meshes = [g for g in geom.geometry.values() if isinstance(g, trimesh.Trimesh)]
        geom = trimesh.util.concatenate(meshes) if meshes else geom
    if isinstance(geom, trimesh.PointCloud) or (
            isinstance(geom, trimesh.Trimesh) and len(geom.vertices) and not len(geom.faces)):
        raise InputError(path, "mesh has no faces (v2r needs a triangle surface, not a point cloud)")
    if not isinstance(geom, trimesh.Trimesh) or len(geom.vertices) == 0:
        raise InputError(path, "unreadable mesh (no vertices)")
    mesh = geom
    v = np.asarray(mesh.vertices) * length_scale
    if not np.isfinite(v).all():
        raise InputError(path, "mesh has NaN or inf vertex coordinates")
    if np.ptp(v, axis=0).max() == 0.0:  # no unit makes one point a surface
        raise InputError(path, f"the mesh's {len(v)} vertices all lie at one position")
    if np.ptp(v, axis=0).max() < METRES_EXTENT:
        raise InputError(path, metres_hint(f"mesh extent {np.ptp(v, axis=0).max():.3g}",
                                           *([metres_advice] if metres_advice else [])))
    faces = np.asarray(mesh.faces, dtype=np.int64)
    warnings = check_mesh(path, v, faces)
    out = trimesh.Trimesh(v.astype(np.float64), faces, process=False)
    out.metadata["warnings"] = warnings
    return out


def load_view(folder: Path, name: str, length_scale: float = 1.0) -> View:
    if not folder.is_dir():
        raise InputError(folder, "view folder missing")
    cam = read_camera(folder / "camera.json", length_scale)
    mask = read_mask(folder / "mask.png", cam.size)
    if not mask.any():
        raise InputError(folder / "mask.png", "mask is empty (no liver pixel)")
    depth = None
    if (folder / "depth.npy").exists():
        p = folder / "depth.npy"
        depth = load_npy(p, cam.size, "depth")
        if not np.issubdtype(depth.dtype, np.floating) or not np.isfinite(depth).all():
            raise InputError(p, "depth must be finite floats in mm (0 = no depth)")
        if (depth < 0).any():
            raise InputError(p, "depth has negative values (0 = no depth)")
        depth = (depth * length_scale).astype(np.float32)
    if (folder / "points.ply").exists():
        points = read_points(folder / "points.ply", length_scale)
    elif depth is not None:
        points = check_points(folder / "depth.npy", backproject_depth(depth, cam, mask),
                              "back-projected cloud (depth > 0 inside the mask)")
    else:
        raise InputError(folder, "view needs points.ply or depth.npy")
    pts_path = folder / ("points.ply" if (folder / "points.ply").exists() else "depth.npy")
    behind = float((points[:, 2] <= 0).mean())
    if behind > 0.5:
        raise InputError(pts_path, f"{behind:.0%} of the points are behind the camera (z <= 0); "
                                   "points must be in this view's camera frame")
    image = read_image(folder / "image.png", cam.size) if (folder / "image.png").exists() else None
    ignore = (read_mask(folder / "ignore.png", cam.size, "ignore mask")
              if (folder / "ignore.png").exists() else None)
    return View(name, cam, mask, points, depth, image, ignore)


UNIT_SCALE = UNIT_MM
# Names a view may not have: gt/ holds the ground truth, v2r-out/ is register's default output.
RESERVED = ("gt", "v2r-out")


def case_entry(meta_path: Path, what: str, name) -> str:
    """A name from case.json: a file or folder directly inside the case folder. A name with
    a separator, '..' or an absolute path is refused (a case never reads outside its folder
    through case.json; symbolic links inside it are followed, docs/case-format.md)."""
    if not isinstance(name, str) or name in ("", ".", "..") or any(c in name for c in "/\\\0"):
        raise InputError(meta_path, f"{what} {name!r} must name a file or folder directly inside the case folder "
                                    "(no '/', '..' or absolute path)")
    if any(ord(c) < 32 or ord(c) == 127 for c in name):  # no message naming it could stay on one line
        raise InputError(meta_path, f"{what} {name!r} has a control character (a newline, tab, ...) in its name: "
                                    "rename it")
    return name


def load_case(path: str | Path, from_units: str | None = None) -> Case:
    """Load and validate a case folder. Raises InputError on the first problem.

    from_units: None reads a case in mm (``units`` must be "mm"); "m" or "cm" reads
    every length (meshes, clouds, depth, translations) in that unit and converts
    it to mm, whatever case.json says (see ``v2r convert-units``).
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError(path, "case folder missing")
    meta_path = path / "case.json"
    meta = read_json(meta_path)
    fmt = meta.get("format")
    if fmt != FORMAT:
        raise InputError(meta_path, f"unknown format {fmt!r} (this v2r reads {FORMAT!r})")
    units = meta.get("units", "mm")
    if from_units is None and not (isinstance(units, str) and units in UNIT_SCALE):  # not a unit to convert from
        raise InputError(meta_path, f"units {units!r} are not one of {', '.join(UNIT_SCALE)}: v2r works in mm")
    if from_units is None and units != "mm":
        raise InputError(meta_path, f"units {units!r} are not supported: v2r works in mm; "
                                    f"convert with `v2r convert-units CASE_DIR OUT_DIR --from {units}`")
    if from_units is not None and from_units not in UNIT_SCALE:
        raise InputError(None, f"unknown unit {from_units!r} (choose from {', '.join(UNIT_SCALE)})")
    k = UNIT_SCALE[from_units or "mm"]
    preop_name = case_entry(meta_path, "preop", meta.get("preop", "preop.ply"))
    preop = load_mesh(path / preop_name, k)
    names = meta.get("views")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise InputError(meta_path, "'views' must be a non-empty list of view folder names")
    for n in names:
        case_entry(meta_path, "view", n)
        if n in RESERVED:
            raise InputError(meta_path, f"view name {n!r} is reserved (for {'the ground truth' if n == 'gt' else 'outputs'})")
        if names.count(n) > 1:
            raise InputError(meta_path, f"view {n!r} is listed {names.count(n)} times")
    views = tuple(load_view(path / n, n, k) for n in names)
    gt = None
    if (path / "gt").is_dir():
        tj = path / "gt" / "transform.json"
        d = read_json(tj)
        try:
            tf = Similarity.from_json(d)
            tf = Similarity(tf.scale, tf.rotation, tf.translation * k)
        except (KeyError, TypeError, ValueError):
            raise InputError(tj, "expected {scale, rotation (3 x 3), translation (3)}") from None
        if not is_rotation(tf.rotation, atol=1e-3) or not tf.scale > 0:
            raise InputError(tj, "rotation must be a proper rotation and scale > 0")
        dp = path / "gt" / "deformed.ply"
        deformed = read_points(dp, k)
        if len(deformed) != len(preop.vertices):
            raise InputError(dp, f"has {len(deformed)} vertices, preop has {len(preop.vertices)}")
        targets = targets_deformed = None
        tp, tdp = path / "gt" / "targets.ply", path / "gt" / "targets_deformed.ply"
        if tp.is_file() or tdp.is_file():
            targets, targets_deformed = read_points(tp, k), read_points(tdp, k)
            if len(targets) != len(targets_deformed):
                raise InputError(tdp, f"has {len(targets_deformed)} points, targets.ply has {len(targets)}")
        gt = GroundTruth(tf, deformed, targets, targets_deformed)
    extra = {k: v for k, v in meta.items() if k not in ("format", "units", "preop", "views", "notes", "preop_frame")}
    case = Case(preop, views, gt, str(meta.get("notes", "")), path, extra,
                posterior=read_posterior(meta_path, meta.get("preop_frame")))
    warnings = [*preop.metadata.get("warnings", []), *check_case(case, k)]
    return replace(case, warnings=tuple(warnings)) if warnings else case


# ---------------------------------------------------------------- writers

def write_mask(path: Path, mask: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.where(mask, 255, 0).astype(np.uint8), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise InputError(path, "could not write image")


def write_image(path: Path, rgb: np.ndarray) -> None:
    import cv2

    bgr = cv2.cvtColor(np.asarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise InputError(path, "could not write image")


def write_points(path: Path, points: np.ndarray) -> None:
    """Binary PLY of (N, 3) points, float32, mm."""
    trimesh.PointCloud(np.asarray(points, dtype=np.float32)).export(str(path), file_type="ply")


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray, vertex_data: dict | None = None) -> None:
    """Binary PLY mesh, vertices in mm, vertex order and faces as given. vertex_data: name ->
    (V,) values, written as extra float32 vertex properties after x, y, z."""
    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    for name, values in (vertex_data or {}).items():
        mesh.vertex_attributes[name] = np.asarray(values, dtype=np.float32)
    mesh.export(str(path), file_type="ply")


def write_case_to(folder: Path, case: Case, preop_name: str = "preop.ply") -> None:
    """Write ``case`` into an existing empty folder (no atomicity; see :func:`save_case`)."""
    folder = Path(folder)
    write_mesh(folder / preop_name, case.preop.vertices, case.preop.faces)
    meta = {"format": FORMAT, "units": "mm", "preop": preop_name,
            "views": [v.name for v in case.views], "notes": case.notes, **case.extra}
    if case.posterior is not None:
        meta["preop_frame"] = {"posterior": [float(c) for c in case.posterior]}
    write_json(folder / "case.json", meta)
    for v in case.views:
        d = folder / v.name
        d.mkdir()
        write_json(d / "camera.json", v.camera.to_json())
        write_mask(d / "mask.png", v.mask)
        write_points(d / "points.ply", v.points)
        if v.depth is not None:
            np.save(d / "depth.npy", v.depth.astype(np.float32))
        if v.image is not None:
            write_image(d / "image.png", v.image)
        if v.ignore is not None:
            write_mask(d / "ignore.png", v.ignore)
    if case.gt is not None:
        (folder / "gt").mkdir()
        write_json(folder / "gt" / "transform.json", case.gt.transform.to_json())
        write_mesh(folder / "gt" / "deformed.ply", case.gt.deformed, case.preop.faces)
        if case.gt.targets is not None:
            write_points(folder / "gt" / "targets.ply", case.gt.targets)
            write_points(folder / "gt" / "targets_deformed.ply", case.gt.targets_deformed)


def save_case(case: Case, path: str | Path, overwrite: bool = False) -> Path:
    """Write ``case`` to ``path`` atomically (a temporary folder moved into place)."""
    with atomic_dir(path, overwrite) as tmp:
        write_case_to(tmp, case)
    return Path(path)
