"""The P2I-LReg dataset (Self-P2IR, the Vis2Reg benchmark) as v2r cases.

Layout of a patient folder (``01`` ... ``21``), as the Self-P2IR loader reads it::

    model/reconstructed_mesh_world_m.obj    preop mesh, metres (world frame)
    real/liverPcds/<id>.ply                 liver cloud, mm, OpenCV camera frame
    real/labels/<id>/label.png              liver = 1 (labelme; label_names.txt names the classes)
    real/labels/<id>/img.png                RGB frame (optional here)
    real/scale/<id>.txt                     one scalar (kept in case.json, not applied)
    real/CAM_K.yml                          {'00000': [{'cam_K': [9 values]}]}, one K per patient
    syn/liverPcds/<id>.ply                  rendered liver cloud, mm, camPose's camera axes
    syn/labels/lbl<rank>.png                liver = 0 (rank: the last 5 characters of <id>)
    syn/camPose.yml                         {rank: [{cam_R_c2w: 9 values, cam_t_c2w: 3 values, mm}]}
    syn/CAM_K.yml
    train_real.txt test_real.txt train_syn.txt test_syn.txt   frame ids, one a line

Conventions (``docs/importers.md``): every length is converted to mm; views are in the
OpenCV camera frame (x right, y down, z forward); real frames of a case share one
camera pose (identity ``world_from_camera``: the near-static keyframe window), have no
ground truth; synthetic frames get their true pose from camPose:

    world_from_cam = [R_c2w | t_c2w]             (camPose: camera -> world, mm; world = mesh frame)
    cv_from_world  = A · world_from_cam^-1        (A = diag(1, -1, -1) for Blender camera axes, else I)

and the case's world is view0's OpenCV camera, so ``gt/transform.json`` is
``cv0_from_world`` and view k's ``world_from_camera`` is ``cv0_from_world · cvk_from_world^-1``.
Whether camPose's camera has Blender axes (looks down -z) is read from the cloud: a
synthetic cloud in front of its camera with z < 0 is in Blender axes. The importer then
checks that the posed mesh lies on the cloud and refuses the frame if not.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterator

import numpy as np
import trimesh

from ..geometry.camera import Camera, project
from ..io.case import Case, GroundTruth, View, read_image
from ..errors import InputError, missing_folder
from ..geometry.transform import Similarity, is_rotation, rigid_inverse, transform_points
from .caseset import ImportedCase, ImportReport, natural_key, subsample, windows, write_case_set
from .intrinsics import camera_from_k, read_yaml
from .labels import liver_mask, read_label_names
from .units import read_cloud_mm, read_mesh_mm

PARTS = ("real", "syn")
SPLITS = ("train", "test", "all")
AXES = ("auto", "blender", "opencv")
MESH = Path("model") / "reconstructed_mesh_world_m.obj"
# Camera axes: Blender / OpenGL (x right, y up, z backwards) -> OpenCV (x right, y down, z forward).
OPENCV_FROM_BLENDER = np.diag([1.0, -1.0, -1.0])
# How far a principal point may sit from the image centre before the image is taken for
# another size than K's (real lenses are off-centre by a few %, a resized label by 2x).
CENTRE_RATIO = (0.75, 1.33)
UNIT_HINT = "P2I-LReg meshes are in metres and its clouds in millimetres"


@dataclass(frozen=True)
class P2ILRegSettings:
    """What to import and how strictly to check it.

    part: "real" or "syn"; split: "train", "test" or "all" (both lists, never mixed in a
    case); views: frames per case (F); patients: folder names ("01", ...), empty = all;
    syn_axes: camera axes of camPose and the synthetic clouds, "auto" (from the clouds'
    sign of z), "blender" or "opencv"; max_points: keep at most this many points per
    view (seeded subset), None = all; min_cloud_in_mask: least fraction of a cloud that
    must project onto its mask (0 disables the check); pose_tolerance_mm: largest median
    distance (mm) from a synthetic cloud to the mesh posed by camPose; preop_posterior: the
    preop mesh frame's posterior direction, recorded in every case.json (None: unknown;
    :func:`v2r.io.case.parse_posterior`).
    """

    part: str = "real"
    split: str = "test"
    views: int = 3
    patients: tuple[str, ...] = ()
    syn_axes: str = "auto"
    max_points: int | None = None
    min_cloud_in_mask: float = 0.5
    pose_tolerance_mm: float = 5.0
    seed: int = 0
    preop_posterior: tuple[float, float, float] | None = None

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "views": "[1, inf)", "max_points": "[1, inf)", "min_cloud_in_mask": "[0, 1]",
        "pose_tolerance_mm": "(0, inf)", "seed": "[0, 4294967295]", "preop_posterior": "[-1, 1]"
    }

    def __post_init__(self):
        for name, value, allowed in (("part", self.part, PARTS), ("split", self.split, SPLITS),
                                     ("syn_axes", self.syn_axes, AXES)):
            if value not in allowed:
                raise InputError(None, f"unknown {name} {value!r} (choose from {', '.join(allowed)})")
        if self.views < 1:
            raise InputError(None, f"views must be >= 1, got {self.views}")
        if self.max_points is not None and self.max_points < 1:
            raise InputError(None, f"max_points must be >= 1, got {self.max_points}")
        if not 0.0 <= self.min_cloud_in_mask <= 1.0:
            raise InputError(None, f"min_cloud_in_mask must be in [0, 1], got {self.min_cloud_in_mask}")
        object.__setattr__(self, "patients", tuple(normalise_patient(p) for p in self.patients))

    def to_json(self) -> dict:
        d = asdict(self)
        d["patients"] = list(self.patients)
        return d


def normalise_patient(name: str) -> str:
    """'1' -> '01' (the dataset's folder names); other names unchanged."""
    name = str(name).strip()
    return f"{int(name):02d}" if name.isdigit() else name


# ---------------------------------------------------------------- files

@dataclass(frozen=True)
class Frame:
    """One keyframe on disk. rank: its place in time (frame_<N>_json's N; a syn id's last 5 digits)."""

    id: str
    split: str
    rank: int
    cloud: Path
    label: Path
    image: Path | None = None
    scale: Path | None = None


def patient_dirs(src: Path, patients: tuple[str, ...] = ()) -> list[Path]:
    """The patient folders of ``src``: ``src`` itself if it holds ``model/``, else its
    sub-folders that do (all, or those named in ``patients``)."""
    src = Path(src)
    if not src.is_dir():
        raise missing_folder(src)
    if (src / "model").is_dir():
        if patients and src.name not in patients:
            raise InputError(src, f"is patient {src.name}, not {', '.join(patients)}")
        return [src]
    if patients:
        dirs = [src / p for p in patients]
        for d in dirs:
            if not (d / "model").is_dir():
                raise InputError(d / "model", "missing (not a P2I-LReg patient folder)")
        return dirs
    dirs = sorted((d for d in src.iterdir() if d.is_dir() and (d / "model").is_dir()), key=lambda d: natural_key(d.name))
    if not dirs:
        raise InputError(src, "not a P2I-LReg folder: no model/ here and no patient folder (01 ... 21) holding one")
    return dirs


def read_split(patient: Path, part: str, split: str) -> list[str]:
    """Frame ids listed in ``<split>_<part>.txt`` (blank lines skipped)."""
    p = patient / f"{split}_{part}.txt"
    if not p.is_file():
        raise InputError(p, "missing (the frame list of this split)")
    ids = [ln.strip() for ln in p.read_text(errors="replace").splitlines() if ln.strip()]
    if len(set(ids)) != len(ids):
        raise InputError(p, "lists a frame more than once")
    return ids


def real_rank(frame_id: str) -> int | None:
    m = re.search(r"frame_(\d+)_json", frame_id)
    return int(m.group(1)) if m else None


def syn_rank(list_path: Path, frame_id: str) -> int:
    tail = frame_id[-5:]
    if len(tail) != 5 or not tail.isdigit():
        raise InputError(list_path, f"synthetic frame id {frame_id!r} does not end in a 5-digit rank")
    return int(tail)


def _exists(p: Path, what: str = "") -> Path:
    if not p.is_file():
        raise InputError(p, "missing" + (f" ({what})" if what else ""))
    return p


def list_frames(patient: Path, part: str, split: str) -> list[Frame]:
    """The frames of one split, in time order, with every file they need checked present."""
    frames = []
    for fid in read_split(patient, part, split):
        if part == "real":
            lbl = patient / "real" / "labels" / fid
            img = lbl / "img.png"
            frames.append(Frame(fid, split, real_rank(fid) or 0,
                                _exists(patient / "real" / "liverPcds" / f"{fid}.ply"),
                                _exists(lbl / "label.png"), img if img.is_file() else None,
                                _exists(patient / "real" / "scale" / f"{fid}.txt")))
        else:
            rank = syn_rank(patient / f"{split}_{part}.txt", fid)
            frames.append(Frame(fid, split, rank, _exists(patient / "syn" / "liverPcds" / f"{fid}.ply"),
                                _exists(patient / "syn" / "labels" / f"lbl{fid[-5:]}.png")))
    # Real ids without a frame number keep their list order after the numbered ones.
    return sorted(frames, key=lambda f: (f.rank, natural_key(f.id)))


def read_cam_k(path: Path) -> np.ndarray:
    """(3, 3) K from ``CAM_K.yml`` (``{'00000': [{'cam_K': [9 values]}]}``), pixels."""
    d = read_yaml(path, strings=True)
    try:
        entry = next(iter(d.values()))
        entry = entry[0] if isinstance(entry, list) else entry
        k = np.array([float(x) for x in entry["cam_K"]], dtype=np.float64)
    except (AttributeError, StopIteration, KeyError, IndexError, TypeError, ValueError):
        raise InputError(path, "expected {'00000': [{'cam_K': [9 numbers]}]}") from None
    if k.size != 9 or not np.isfinite(k).all():
        raise InputError(path, f"cam_K must be 9 finite numbers, got {k.size}")
    return k.reshape(3, 3)


def read_cam_poses(path: Path) -> dict[int, np.ndarray]:
    """camPose.yml -> {rank: (4, 4) world_from_camera, mm} (camera axes as stored)."""
    d = read_yaml(path, strings=True)
    if not isinstance(d, dict):
        raise InputError(path, "expected {rank: [{cam_R_c2w: [9 numbers], cam_t_c2w: [3 numbers]}]}")
    poses = {}
    for key, entry in d.items():
        try:
            entry = entry[0] if isinstance(entry, list) else entry
            r = np.array([float(x) for x in entry["cam_R_c2w"]], dtype=np.float64)
            t = np.array([float(x) for x in entry["cam_t_c2w"]], dtype=np.float64)
            rank = int(key)
        except (KeyError, IndexError, TypeError, ValueError):
            raise InputError(path, f"entry {key!r}: expected [{{cam_R_c2w: [9 numbers], cam_t_c2w: [3 numbers]}}]") from None
        if r.size != 9 or t.size != 3 or not (np.isfinite(r).all() and np.isfinite(t).all()):
            raise InputError(path, f"entry {key!r}: cam_R_c2w needs 9 and cam_t_c2w 3 finite numbers")
        if not is_rotation(r.reshape(3, 3), atol=1e-3):
            raise InputError(path, f"entry {key!r}: cam_R_c2w is not a rotation")
        m = np.eye(4)
        m[:3, :3] = r.reshape(3, 3)
        m[:3, 3] = t
        poses[rank] = m
    return poses


def read_scale(path: Path) -> float:
    """The one scalar of ``real/scale/<id>.txt`` (unitless)."""
    try:
        v = np.loadtxt(path, dtype=np.float64).reshape(-1)
    except (OSError, ValueError) as e:
        raise InputError(path, f"unreadable ({e})") from None
    if v.size != 1 or not np.isfinite(v).all():
        raise InputError(path, f"expected one finite number, got {v.size} value(s)")
    return float(v[0])


# ---------------------------------------------------------------- geometry

def camera_for_image(k_path: Path, k: np.ndarray, size: tuple[int, int], image_path: Path) -> Camera:
    """A Camera for an image of ``size`` (H, W) from a K that carries no image size.

    K's principal point sits near its image's centre, so an image of another size (a
    resized or cropped label) shows as a centre far off; that is refused.
    """
    h, w = size
    cam = camera_from_k(k_path, k, w, h)
    ew, eh = 2 * cam.cx + 1, 2 * cam.cy + 1
    if not (CENTRE_RATIO[0] <= w / ew <= CENTRE_RATIO[1] and CENTRE_RATIO[0] <= h / eh <= CENTRE_RATIO[1]):
        raise InputError(image_path, f"image is {w} x {h} but {k_path.name}'s principal point "
                                     f"({cam.cx:.1f}, {cam.cy:.1f}) is for an image of about {ew:.0f} x {eh:.0f} "
                                     "(a resized label needs its K resized too)")
    return cam


def opencv_camera_from_world(world_from_cam: np.ndarray, axes: str) -> np.ndarray:
    """(4, 4) OpenCV-camera-from-world for a camPose ``world_from_cam`` (c2w, mm).

    axes: "blender" (camPose's camera looks down -z, y up) or "opencv".
    """
    m = rigid_inverse(world_from_cam)
    if axes == "blender":
        a = np.eye(4)
        a[:3, :3] = OPENCV_FROM_BLENDER
        m = a @ m
    return m


def cloud_axes(points: np.ndarray) -> str:
    """"blender" when most of a camera-frame cloud has z < 0 (in front of a -z-looking camera)."""
    return "blender" if float(np.median(points[:, 2])) < 0 else "opencv"


def to_opencv(points: np.ndarray, axes: str) -> np.ndarray:
    """(N, 3) camera-frame points in ``axes`` -> OpenCV camera axes."""
    return points @ OPENCV_FROM_BLENDER.T if axes == "blender" else points


def _every(points: np.ndarray, n: int) -> np.ndarray:
    return points[:: max(1, len(points) // n)]


def fraction_in_mask(points: np.ndarray, camera: Camera, mask: np.ndarray, margin_px: int = 2) -> float:
    """Fraction of (N, 3) camera-frame points (mm) in front of the camera that project onto
    ``mask`` (H, W bool) grown by ``margin_px`` (depth edges straddle the mask's edge)."""
    import cv2

    pts = _every(points, 20000)
    uv, z = project(pts, camera)
    ui, vi = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    ok = (z > 0) & (ui >= 0) & (ui < camera.width) & (vi >= 0) & (vi < camera.height)
    k = 2 * margin_px + 1
    grown = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
    ok[ok] &= grown[vi[ok], ui[ok]]
    return float(ok.mean())


def median_distance_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> float:
    """Median distance (mm) from (N, 3) points to a mesh surface (same frame)."""
    from ..evaluation.metrics import surface_distances

    return float(np.median(surface_distances(_every(points, 2000), vertices, faces)))


# ---------------------------------------------------------------- views

@dataclass(frozen=True, eq=False)
class Patient:
    """A patient's data shared by its frames: preop (mm, world frame), K, camPose (syn)."""

    dir: Path
    part: str
    preop: trimesh.Trimesh
    k: np.ndarray
    k_path: Path
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    poses_path: Path | None = None

    @property
    def name(self) -> str:
        return self.dir.name


def load_patient(d: Path, part: str) -> Patient:
    preop = read_mesh_mm(d / MESH, "m", UNIT_HINT)
    k_path = d / part / "CAM_K.yml"
    k = read_cam_k(k_path)
    if part == "syn":
        pp = d / "syn" / "camPose.yml"
        return Patient(d, part, preop, k, k_path, read_cam_poses(pp), pp)
    return Patient(d, part, preop, k, k_path)


def _check_in_mask(frame: Frame, points: np.ndarray, cam: Camera, mask: np.ndarray, s: P2ILRegSettings,
                   behind_hint: str = "") -> float:
    """The fraction of the cloud on the mask; InputError when it is behind the camera or off the mask."""
    front = float((points[:, 2] > 0).mean())
    if front < 0.5:
        raise InputError(frame.cloud, f"{1 - front:.0%} of the points are behind the camera (z <= 0): "
                                      "the cloud is not in the OpenCV camera frame (x right, y down, z forward)"
                                      + behind_hint)
    f = fraction_in_mask(points, cam, mask)
    if f < s.min_cloud_in_mask:
        raise InputError(frame.cloud, f"only {f:.0%} of the cloud projects onto the liver of {frame.label} "
                                      f"(at least {s.min_cloud_in_mask:.0%} expected): cloud, mask and K disagree "
                                      "(inverted mask, other frame or other K?); --min-cloud-in-mask 0 skips this check")
    return f


def _view_mask(frame: Frame, part: str) -> np.ndarray:
    if part == "syn":
        mask = liver_mask(frame.label, "zero")
    else:
        names_path = frame.label.parent / "label_names.txt"
        mask = liver_mask(frame.label, "nonzero", read_label_names(names_path), names_path)
    if not mask.any():
        raise InputError(frame.label, "mask is empty (no liver pixel)")
    return mask


def real_view(patient: Patient, frame: Frame, name: str, s: P2ILRegSettings) -> tuple[View, dict]:
    """A real keyframe as a View (identity pose) and its record for case.json (scale, in-mask fraction)."""
    mask = _view_mask(frame, "real")
    cam = camera_for_image(patient.k_path, patient.k, mask.shape, frame.label)
    image = read_image(frame.image, cam.size) if frame.image is not None else None
    pts = read_cloud_mm(frame.cloud, "mm", UNIT_HINT)
    f = _check_in_mask(frame, pts, cam, mask, s)
    pts = subsample(pts, s.max_points, s.seed)
    record = {"frame": frame.id, "scale": read_scale(frame.scale), "cloud_in_mask": round(f, 4)}
    return View(name, cam, mask, pts, None, image), record


def _pose_fit(patient: Patient, raw: np.ndarray, c2w: np.ndarray, axes: str, inverted: bool = False) -> float:
    """Median distance (mm) from a synthetic cloud (camPose's camera frame, ``axes``) to the
    mesh posed by the very OpenCV pose the case gets, camPose read as camera-to-world (or,
    ``inverted``, as world-to-camera)."""
    pose = opencv_camera_from_world(rigid_inverse(c2w) if inverted else c2w, axes)
    return median_distance_to_mesh(to_opencv(raw, axes), transform_points(pose, patient.preop.vertices),
                                   patient.preop.faces)


def syn_view(patient: Patient, frame: Frame, name: str, s: P2ILRegSettings) -> tuple[View, np.ndarray, dict]:
    """A synthetic frame as a View (pose set by the caller), its OpenCV camera_from_world
    (4, 4, mm), and its record for case.json (axes, fit to the mesh, in-mask fraction)."""
    if frame.rank not in patient.poses:
        raise InputError(patient.poses_path, f"no entry for frame {frame.id} (rank {frame.rank:05d})")
    c2w = patient.poses[frame.rank]
    raw = read_cloud_mm(frame.cloud, "mm", UNIT_HINT)
    axes = cloud_axes(raw) if s.syn_axes == "auto" else s.syn_axes
    fit = _pose_fit(patient, raw, c2w, axes)
    if fit > s.pose_tolerance_mm:
        inverse_fits = _pose_fit(patient, raw, c2w, axes, inverted=True) <= s.pose_tolerance_mm
        raise InputError(patient.poses_path,
                         f"entry {frame.rank:05d} does not put the preop mesh onto {frame.cloud.name}: median "
                         f"distance {fit:.1f} mm > {s.pose_tolerance_mm:g} mm, reading cam_R_c2w / cam_t_c2w as "
                         "camera-to-world" + ("; it fits when read as world-to-camera" if inverse_fits else ""))
    cv_from_world = opencv_camera_from_world(c2w, axes)
    pts = to_opencv(raw, axes)
    mask = _view_mask(frame, "syn")
    cam = camera_for_image(patient.k_path, patient.k, mask.shape, frame.label)
    f = _check_in_mask(frame, pts, cam, mask, s, f" once read with {axes} camera axes (see --syn-axes)")
    pts = subsample(pts, s.max_points, s.seed)
    record = {"frame": frame.id, "camera_axes": axes, "median_distance_to_posed_mesh_mm": round(fit, 3),
              "cloud_in_mask": round(f, 4)}
    return View(name, cam, mask, pts), cv_from_world, record


# ---------------------------------------------------------------- cases

@dataclass(frozen=True)
class Group:
    """F consecutive frames of one patient and split, imported as one case."""

    patient: Path
    split: str
    index: int
    frames: tuple[Frame, ...]

    def name(self, part: str) -> str:
        return f"{self.patient.name}-{part}-{self.split}-{self.index:03d}"


def plan(src: Path, s: P2ILRegSettings) -> tuple[list[Group], list[str]]:
    """Every case to import (in patient, split, time order) and the frames left over
    (fewer than F at the end of a split), as 'patient/id'."""
    groups, left = [], []
    splits = ("train", "test") if s.split == "all" else (s.split,)
    for d in patient_dirs(src, s.patients):
        for split in splits:
            g, rest = windows(list_frames(d, s.part, split), s.views)
            groups += [Group(d, split, i, frames) for i, frames in enumerate(g)]
            left += [f"{d.name}/{f.id}" for f in rest]
    return groups, left


def build_case(patient: Patient, group: Group, s: P2ILRegSettings) -> ImportedCase:
    """One case from a group of frames (see the module doc for frames and poses)."""
    ids = [f.id for f in group.frames]
    meta = {"patient": patient.name, "part": s.part, "split": group.split, "frames": ids,
            "source": str(patient.dir)}
    if s.part == "real":
        views, records = zip(*(real_view(patient, f, f"view{i}", s) for i, f in enumerate(group.frames)))
        meta |= {"scale": [r["scale"] for r in records], "views": list(records)}
        notes = (f"P2I-LReg patient {patient.name}, real {group.split} keyframes {', '.join(ids)}; no ground truth; "
                 "the views share one camera pose (identity world_from_camera: near-static window, assumed); "
                 "real/scale values are kept under p2ilreg.scale, not applied")
        return ImportedCase(group.name(s.part), Case(patient.preop, tuple(views), None, notes, None,
                                                     {"p2ilreg": meta}), tuple(ids))
    out = [syn_view(patient, f, f"view{i}", s) for i, f in enumerate(group.frames)]
    cv0_from_world = out[0][1]
    views = []
    for view, cv_from_world, _ in out:
        # World = view0's OpenCV camera; camPose gives every view's pose in the mesh frame.
        pose = cv0_from_world @ rigid_inverse(cv_from_world)
        views.append(replace(view, camera=replace(view.camera, world_from_camera=pose)))
    gt_tf = Similarity(1.0, cv0_from_world[:3, :3], cv0_from_world[:3, 3])
    gt = GroundTruth(gt_tf, gt_tf.apply(patient.preop.vertices))  # the synthetic scenes are rigid
    meta |= {"views": [r for _, _, r in out], "ground_truth": "syn/camPose.yml (rigid)"}
    notes = (f"P2I-LReg patient {patient.name}, synthetic {group.split} frames {', '.join(ids)}; "
             "ground truth from syn/camPose.yml (rigid: gt/deformed.ply is the posed preop)")
    return ImportedCase(group.name(s.part), Case(patient.preop, tuple(views), gt, notes, None, {"p2ilreg": meta}),
                        tuple(ids))


def iter_cases(groups: list[Group], s: P2ILRegSettings) -> Iterator[ImportedCase]:
    """Cases one at a time; a patient's mesh, K and poses are read once (groups are by patient)."""
    patient = None
    for g in groups:
        if patient is None or patient.dir != g.patient:
            patient = load_patient(g.patient, s.part)
        yield build_case(patient, g, s)


def import_p2ilreg(src: str | Path, out_dir: str | Path, settings: P2ILRegSettings = P2ILRegSettings(),
                   overwrite: bool = False) -> ImportReport:
    """Import P2I-LReg patients from ``src`` (the dataset root or one patient folder) into
    ``out_dir``, one case folder per group of ``settings.views`` frames, atomically."""
    src = Path(src)
    groups, left = plan(src, settings)
    manifest = {"importer": "p2ilreg", "source": str(src), "settings": settings.to_json()}
    return write_case_set(iter_cases(groups, settings), out_dir, manifest, overwrite, left, settings.preop_posterior)
