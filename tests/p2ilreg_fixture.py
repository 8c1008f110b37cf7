"""A small P2I-LReg patient folder made from the shipped liver, in the dataset's exact layout.

No sample of P2I-LReg is available offline, so this writes one the way the dataset
stores it (``v2r/importers/p2ilreg.py`` lists the layout): the mesh in **metres**
(OBJ), clouds in **mm**, real labels as labelme palette PNGs with liver = 1, synthetic
labels with liver = 0, ``CAM_K.yml`` as a Python-style dict, ``camPose.yml`` as Blender
camera-to-world poses (mm), one scale txt per real frame, and the four split lists.
Real clouds are in the OpenCV camera frame; synthetic clouds in camPose's camera axes.

Every view is ray-cast from the mesh, so the truth is known exactly: ``Patient.truth``
holds each synthetic frame's OpenCV camera_from_world. Knobs write the pitfalls the
importer must refuse (a mesh in mm, clouds in metres, an inverted camPose, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from v2r.geometry.camera import Camera, backproject_depth, look_at
from v2r.render.raycast import raycast_mesh
from v2r.synth.cases import P2ILF_CAMERA
from v2r.geometry.transform import rigid_inverse

BLENDER_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # its own inverse
LABELME_PALETTE = [0, 0, 0, 128, 0, 0] + [0] * (3 * 254)


@dataclass(frozen=True)
class Spec:
    """size: (H, W) of every image (the real dataset: 1080 x 1920); frame counts per split;
    campose: "c2w" (the dataset's) or "w2c" (inverted, wrong); syn_axes: camera axes of
    camPose and the synthetic clouds; units of the mesh and clouds as written;
    campose_style: "dict" (Python-style, quoted keys) or "block" (YAML, bare 00012 keys)."""

    size: tuple[int, int] = (108, 192)
    real_train: int = 2
    real_test: int = 4
    syn_train: int = 2
    syn_test: int = 4
    campose: str = "c2w"
    syn_axes: str = "blender"
    mesh_unit: str = "m"
    cloud_unit: str = "mm"
    campose_style: str = "dict"
    distance_mm: float = 260.0


@dataclass
class Patient:
    dir: Path
    real_ids: dict[str, list[str]] = field(default_factory=dict)
    syn_ids: dict[str, list[str]] = field(default_factory=dict)
    truth: dict[int, np.ndarray] = field(default_factory=dict)  # syn rank -> OpenCV camera_from_world, mm
    real_k: np.ndarray | None = None


def _poses(mesh: trimesh.Trimesh, n: int, seed: int, distance_mm: float) -> list[np.ndarray]:
    """n OpenCV world_from_camera poses around the liver, each looking at its centre."""
    rng = np.random.default_rng(seed)
    c = mesh.vertices.mean(0)
    base = np.array([0.3, -0.5, 0.8])
    out = []
    for _ in range(n):
        d = base + rng.normal(scale=0.25, size=3)
        d /= np.linalg.norm(d)
        out.append(look_at(c + d * distance_mm, c + rng.normal(scale=5.0, size=3), up=rng.normal(size=3)))
    return out


def _render(mesh: trimesh.Trimesh, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(mask (H, W) bool, cloud (N, 3) OpenCV camera frame, mm) of the mesh seen by ``cam``."""
    ray = raycast_mesh(mesh.vertices, mesh.faces, cam)
    return ray.hit, backproject_depth(ray.depth, cam, ray.hit)


def _ply(path: Path, pts: np.ndarray, colours: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    c = np.tile([[200, 80, 60, 255]], (len(pts), 1)).astype(np.uint8) if colours else None
    trimesh.PointCloud(pts.astype(np.float32), colors=c).export(str(path), file_type="ply")


def _k_yaml(path: Path, cam: Camera) -> None:
    k = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]
    path.write_text("{'00000': [{'cam_K': [" + ", ".join(repr(float(x)) for x in k) + "]}]}\n")


def _campose_yaml(path: Path, poses: dict[int, np.ndarray], style: str) -> None:
    def nums(a):
        return "[" + ", ".join(repr(float(x)) for x in np.ravel(a)) + "]"

    if style == "dict":
        items = [f"'{r:05d}': [{{'cam_R_c2w': {nums(m[:3, :3])}, 'cam_t_c2w': {nums(m[:3, 3])}}}]"
                 for r, m in poses.items()]
        path.write_text("{" + ",\n ".join(items) + "}\n")
    else:
        path.write_text("".join(f"{r:05d}:\n- cam_R_c2w: {nums(m[:3, :3])}\n  cam_t_c2w: {nums(m[:3, 3])}\n"
                                for r, m in poses.items()))


def make_patient(root: Path, mesh_mm: trimesh.Trimesh, name: str = "01", spec: Spec = Spec(),
                 seed: int = 0) -> Patient:
    """Write patient folder ``root/name`` from a liver mesh in mm (the world frame)."""
    unit = {"m": 1e-3, "mm": 1.0}
    d = Path(root) / name
    (d / "model").mkdir(parents=True)
    trimesh.Trimesh(mesh_mm.vertices * unit[spec.mesh_unit], mesh_mm.faces, process=False).export(
        str(d / "model" / "reconstructed_mesh_world_m.obj"), file_type="obj")
    h, w = spec.size
    out = Patient(d)

    # Real keyframes: frame numbers with gaps, listed out of order (9 < 10 < 100 numerically).
    real_cam = P2ILF_CAMERA.resized(w, h)
    out.real_k = real_cam.K
    (d / "real").mkdir()
    _k_yaml(d / "real" / "CAM_K.yml", real_cam)
    numbers = [9, 100, 10, 23, 4, 57, 31, 80][: spec.real_train + spec.real_test]
    splits = {"train": numbers[: spec.real_train], "test": numbers[spec.real_train:]}
    poses = _poses(mesh_mm, len(numbers), seed, spec.distance_mm)
    for split, nums in splits.items():
        ids = [f"frame_{n}_json" for n in nums]
        out.real_ids[split] = ids
        (d / f"{split}_real.txt").write_text("".join(i + "\n" for i in ids))
    for j, n in enumerate(numbers):
        fid = f"frame_{n}_json"
        mask, pts = _render(mesh_mm, Camera(w, h, real_cam.fx, real_cam.fy, real_cam.cx, real_cam.cy, poses[j]))
        _ply(d / "real" / "liverPcds" / f"{fid}.ply", pts * unit[spec.cloud_unit], colours=True)
        lbl = d / "real" / "labels" / fid
        lbl.mkdir(parents=True)
        im = Image.fromarray(mask.astype(np.uint8))  # L; the palette makes it P
        im.putpalette(LABELME_PALETTE)
        im.save(lbl / "label.png")
        (lbl / "label_names.txt").write_text("_background_\nliver\n")
        rgb = np.where(mask[..., None], [150, 60, 50], [90, 40, 45]).astype(np.uint8)
        Image.fromarray(rgb).save(lbl / "img.png")
        (d / "real" / "scale").mkdir(exist_ok=True)
        (d / "real" / "scale" / f"{fid}.txt").write_text(f"{1.0 + 0.01 * j:.6f}\n")

    # Synthetic frames: camPose camera-to-world in Blender camera axes (or as the spec says).
    syn_cam = Camera(w, h, 0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2)
    (d / "syn" / "labels").mkdir(parents=True)
    _k_yaml(d / "syn" / "CAM_K.yml", syn_cam)
    ranks = [12, 7, 3, 40, 41, 5, 18, 29][: spec.syn_train + spec.syn_test]
    poses = _poses(mesh_mm, len(ranks), seed + 1, spec.distance_mm)
    written = {}
    for j, r in enumerate(ranks):
        world_from_cv = poses[j]
        mask, pts = _render(mesh_mm, Camera(w, h, syn_cam.fx, syn_cam.fy, syn_cam.cx, syn_cam.cy, world_from_cv))
        out.truth[r] = rigid_inverse(world_from_cv)
        if spec.syn_axes == "blender":
            c2w, pts = world_from_cv @ BLENDER_FROM_OPENCV, pts @ BLENDER_FROM_OPENCV[:3, :3].T
        else:
            c2w = world_from_cv
        written[r] = rigid_inverse(c2w) if spec.campose == "w2c" else c2w
        _ply(d / "syn" / "liverPcds" / f"ptsLiverCam{r:05d}.ply", pts * unit[spec.cloud_unit])
        Image.fromarray(np.where(mask, 0, 255).astype(np.uint8)).save(d / "syn" / "labels" / f"lbl{r:05d}.png")
    _campose_yaml(d / "syn" / "camPose.yml", written, spec.campose_style)
    for split, rs in (("train", ranks[: spec.syn_train]), ("test", ranks[spec.syn_train:])):
        ids = [f"ptsLiverCam{r:05d}" for r in rs]
        out.syn_ids[split] = ids
        (d / f"{split}_syn.txt").write_text("".join(i + "\n" for i in ids))
    return out
