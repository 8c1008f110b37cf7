"""A small RGB-D capture of the shipped liver through a real (distorting) laparoscope lens.

Each captured pixel (u, v) is ray-cast along the ray the lens maps onto it (the OpenCV
distortion model inverted by ``cv2.undistortPoints``, iterated to convergence), so the
frames are what a camera with these coefficients would record. Pixels whose ray the
model cannot invert (past the fold of the radial polynomial) record nothing.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from v2r.geometry.camera import Camera, look_at
from v2r.importers.undistort import fold_radius
from v2r.synth.cases import P2ILF_CAMERA
from v2r.geometry.transform import transform_points

# The P2ILF laparoscope (tests/data/p2ilf-patient2/camera.json): k1, k2, p1, p2, k3.
P2ILF_DISTORTION = np.array([-2.3184898303739043e-01, 3.4051349187505525e-01, 0.0, 0.0, -2.3860036358921605e-01])


@dataclass(frozen=True)
class Frame:
    """The truth of one captured frame: the ideal pinhole camera (with its world pose)."""

    stem: str
    camera: Camera


@functools.lru_cache(maxsize=4)
def _lens_rays(k: tuple, size: tuple[int, int], distortion: tuple) -> tuple[np.ndarray, np.ndarray]:
    h, w = size
    return lens_rays(Camera(w, h, k[0], k[1], k[2], k[3]), np.array(distortion))


def lens_rays(camera: Camera, distortion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every captured pixel, (H, W, 2) the normalized ray (x, y) it sees and (H, W) bool valid."""
    uv = np.stack(np.meshgrid(np.arange(camera.width, dtype=np.float64),
                              np.arange(camera.height, dtype=np.float64)), -1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 300, 1e-12)
    xy = cv2.undistortPoints(uv, camera.K, distortion, criteria=crit).reshape(-1, 2)
    back, _ = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), camera.K, distortion)
    ok = np.abs(back.reshape(-1, 2) - uv.reshape(-1, 2)).max(1) < 1e-3
    ok &= np.hypot(xy[:, 0], xy[:, 1]) < fold_radius(distortion, 3.0)
    return xy.reshape(camera.height, camera.width, 2), ok.reshape(camera.height, camera.width)


def capture(mesh: trimesh.Trimesh, camera: Camera, rays: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(mask (H, W) bool, depth (H, W) float32 mm along z) recorded through the lens whose
    per-pixel rays are ``rays`` (from :func:`lens_rays`)."""
    import open3d as o3d

    xy, ok = rays
    vc = transform_points(camera.camera_from_world, mesh.vertices)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vc.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    d = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], -1)  # z = 1, so t is the depth along z
    rays = np.concatenate([np.zeros_like(d), d], -1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    hit = np.isfinite(t) & ok
    return hit, np.where(hit, t, 0.0).astype(np.float32)


def make_capture(folder: Path, mesh: trimesh.Trimesh, n: int = 4, size: tuple[int, int] = (270, 480),
                 distortion: np.ndarray = P2ILF_DISTORTION, depth_format: str = "npy",
                 depth_unit_mm: float = 1.0, distance_mm: float = 150.0, seed: int = 0) -> list[Frame]:
    """Write n frames ``frame<k>_{depth,mask,rgb}`` and ``intrinsics.json`` (P2ILF style:
    strings, named k1..k4, p1, p2) into ``folder``; depth stored as value * 1 / depth_unit_mm."""
    folder.mkdir(parents=True, exist_ok=True)
    h, w = size
    cam = P2ILF_CAMERA.resized(w, h)
    k1, k2, p1, p2, k3 = (float(x) for x in distortion)
    (folder / "intrinsics.json").write_text(json.dumps({
        "projection": "frame", "width": str(w), "height": str(h), "fx": repr(cam.fx), "fy": repr(cam.fy),
        "cx": repr(cam.cx), "cy": repr(cam.cy), "skew": "0.0", "k1": repr(k1), "k2": repr(k2), "k3": repr(k3),
        "k4": "0.0", "p1": repr(p1), "p2": repr(p2)}))
    rng = np.random.default_rng(seed)
    c = mesh.vertices.mean(0)
    frames = []
    rays = _lens_rays((cam.fx, cam.fy, cam.cx, cam.cy), cam.size, tuple(float(x) for x in distortion))
    for i in range(n):
        d = np.array([0.3, -0.5, 0.8]) + rng.normal(scale=0.05, size=3)
        d /= np.linalg.norm(d)
        pose = look_at(c + d * distance_mm, c + rng.normal(scale=3.0, size=3))
        view = Camera(w, h, cam.fx, cam.fy, cam.cx, cam.cy, pose)
        mask, depth = capture(mesh, view, rays)
        stem = f"frame{2 + 4 * i}"  # frame2, frame6, frame10, ...: natural order differs from text order
        stored = depth / depth_unit_mm
        if depth_format == "npy":
            np.save(folder / f"{stem}_depth.npy", stored.astype(np.float32))
        elif depth_format == "png":
            cv2.imwrite(str(folder / f"{stem}_depth.png"), np.round(stored).astype(np.uint16))
        elif depth_format == "exr":
            import OpenEXR

            with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                              {"Z": stored.astype(np.float32)}) as f:
                f.write(str(folder / f"{stem}_depth.exr"))
        cv2.imwrite(str(folder / f"{stem}_mask.png"), np.where(mask, 255, 0).astype(np.uint8))
        rgb = np.where(mask[..., None], [60, 70, 160], [70, 50, 110]).astype(np.uint8)  # BGR on disk
        cv2.imwrite(str(folder / f"{stem}_rgb.png"), rgb)
        frames.append(Frame(stem, view))
    return frames
