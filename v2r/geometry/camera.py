"""Pinhole cameras in the OpenCV convention used by the case format.

Pixel (u, v) = (column, row); the centre of pixel index (u, v) lies at image
coordinates (u, v), so the top-left pixel's centre is the origin. Camera frame:
x right, y down, z forward, millimetres. A pixel with depth z (along the optical
axis, mm) back-projects to ``((u - cx) z / fx, (v - cy) z / fy, z)``.

Functions accept numpy arrays or torch tensors and return the same kind, so the
differentiable renderer and the numpy metrics share one convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..runtime.lazy import is_tensor


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics and the view's pose.

    width, height: pixels. fx, fy, cx, cy: pixels, OpenCV convention (see module doc).
    world_from_camera: (4, 4) rigid pose, mm; maps this view's camera frame to the
    world frame (by convention view0's camera frame, so view0 is the identity).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self):
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for k in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, k, float(getattr(self, k)))
        object.__setattr__(self, "world_from_camera",
                           np.asarray(self.world_from_camera, dtype=np.float64).reshape(4, 4))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def camera_from_world(self) -> np.ndarray:
        from .transform import rigid_inverse

        return rigid_inverse(self.world_from_camera)

    @property
    def size(self) -> tuple[int, int]:
        """(height, width), the shape of this camera's images."""
        return self.height, self.width

    def resized(self, width: int, height: int) -> "Camera":
        """The same camera for an image resampled to (height, width).

        Pixel edges scale, not centres: ``u' + 1/2 = s (u + 1/2)``, so
        ``cx' = s (cx + 1/2) - 1/2``.
        """
        sx = width / self.width
        sy = height / self.height
        return replace(self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
                       cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5)

    def scaled_to(self, max_side: int) -> "Camera":
        """Resized so that the longer image side is at most ``max_side`` pixels (aspect kept):
        a smaller image keeps its size, since its mask cannot be area-averaged up."""
        s = min(max_side / max(self.width, self.height), 1.0)
        return self.resized(max(1, round(self.width * s)), max(1, round(self.height * s)))

    def to_json(self) -> dict:
        return {
            "width": self.width, "height": self.height,
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "world_from_camera": self.world_from_camera.tolist(),
        }


def project(points, camera: Camera):
    """Pinhole projection.

    points: (..., 3) camera frame, mm. Returns (uv (..., 2) pixels, z (...,) mm).
    Points with z <= 0 get meaningless uv; callers mask them with ``z > 0``.
    """
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    if is_tensor(points):
        import torch

        zs = torch.where(z.abs() > 1e-9, z, torch.full_like(z, 1e-9))
        uv = torch.stack([camera.fx * x / zs + camera.cx, camera.fy * y / zs + camera.cy], -1)
    else:
        zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
        uv = np.stack([camera.fx * x / zs + camera.cx, camera.fy * y / zs + camera.cy], -1)
    return uv, z


def unproject(uv, z, camera: Camera):
    """Inverse of :func:`project`: uv (..., 2) pixels, z (...,) mm -> (..., 3) camera frame, mm."""
    x = (uv[..., 0] - camera.cx) * z / camera.fx
    y = (uv[..., 1] - camera.cy) * z / camera.fy
    if is_tensor(z):
        import torch

        return torch.stack([x, y, z], -1)
    return np.stack([x, y, z], -1)


def pixel_grid(camera: Camera, like=None):
    """(H, W, 2) pixel-centre coordinates (u, v); numpy, or torch if ``like`` is a tensor."""
    if is_tensor(like):
        import torch

        v, u = torch.meshgrid(torch.arange(camera.height, dtype=like.dtype),
                              torch.arange(camera.width, dtype=like.dtype), indexing="ij")
        return torch.stack([u, v], -1)
    v, u = np.mgrid[0:camera.height, 0:camera.width].astype(np.float64)
    return np.stack([u, v], -1)


def backproject_depth(depth: np.ndarray, camera: Camera, mask: np.ndarray | None = None) -> np.ndarray:
    """Back-project a depth map to camera-frame points.

    depth: (H, W) mm along z, 0 = no depth; mask: (H, W) bool or None.
    Returns (N, 3) float64 camera frame, mm, in row-major pixel order of the
    pixels with depth > 0 (and mask set).
    """
    depth = np.asarray(depth, dtype=np.float64)
    keep = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        keep &= np.asarray(mask, dtype=bool)
    v, u = np.nonzero(keep)
    uv = np.stack([u, v], -1).astype(np.float64)
    return unproject(uv, depth[v, u], camera)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) ``world_from_camera`` of a camera at ``eye`` whose +z looks at ``target`` (mm).

    ``up`` is roughly the world direction that appears upwards in the image (-y).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, -1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    if abs(float(np.dot(up, z))) > 0.99 * np.linalg.norm(up):
        up = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(-up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m
