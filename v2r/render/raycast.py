"""Exact mesh rendering by ray casting (Open3D ``RaycastingScene``, CPU).

This is the reference renderer: synthetic cases and the reported Dice use it,
never the differentiable point splats.
"""

from __future__ import annotations

import functools
import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from ..geometry.camera import Camera, project
from ..geometry.transform import transform_points


@dataclass(frozen=True)
class RaycastImage:
    """What a camera sees of a mesh.

    depth: (H, W) float64 mm along the optical axis, 0 where no hit.
    hit: (H, W) bool. triangle: (H, W) int64 face index, -1 where no hit.
    normal: (H, W, 3) float64 unit face normals in the camera frame (winding-dependent sign),
    0 where no hit. barycentric: (H, W, 2) float64, the hit's (u, v) weights of the
    triangle's 2nd and 3rd vertex, 0 where no hit. These two are made from the cast's float32
    arrays when first read: most readers (Dice, the visible domain, the overlays) never
    read them, and converting them took a third of each cast.
    """

    depth: np.ndarray
    hit: np.ndarray
    triangle: np.ndarray
    normals_f32: np.ndarray = field(repr=False)
    uvs_f32: np.ndarray = field(repr=False)

    @functools.cached_property
    def normal(self) -> np.ndarray:
        return _masked(self.normals_f32, self.hit)

    @functools.cached_property
    def barycentric(self) -> np.ndarray:
        return _masked(self.uvs_f32, self.hit)


def _masked(values: np.ndarray, hit: np.ndarray) -> np.ndarray:
    out = values.astype(np.float64)
    out[~hit] = 0.0
    out.flags.writeable = False
    return out


def triangle_scene(vertices: np.ndarray, faces: np.ndarray):
    """An Open3D ``RaycastingScene`` of the triangles (vertices (V, 3) mm, any frame; faces (F, 3)), float32."""
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
    return scene


# The last few casts, by content: the outputs of ``v2r register`` cast the same mesh into
# the same views for the Dice, the visible domain and the overlays.
_RECENT: OrderedDict[str, RaycastImage] = OrderedDict()
_RECENT_SIZE = 6


def release_memo() -> None:
    """Drop the memo of recent casts and the cached pixel rays: the Open3D memory this module
    keeps between calls. Open3D counts a tensor still alive when it unloads as a leak, and a
    process that imported it then exits with status 1 (isl-org/Open3D#3666)."""
    _RECENT.clear()
    _pinhole_rays.cache_clear()


def raycast_mesh(vertices: np.ndarray, faces: np.ndarray, camera: Camera) -> RaycastImage:
    """Ray-cast a mesh given in the world frame into ``camera``.

    vertices: (V, 3) world frame, mm; faces: (F, 3) int. One ray per pixel centre
    in the case-format convention (Open3D casts through (u + 1/2, v + 1/2), so K
    is shifted by half a pixel to match). The result's arrays are read-only: a cast of
    the same mesh into the same camera is returned from a small memo.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    h = hashlib.sha1(v.tobytes())
    h.update(f.tobytes())
    h.update(repr((camera.K.tolist(), camera.width, camera.height,
                   np.asarray(camera.camera_from_world).tolist())).encode())
    key = h.hexdigest()
    if key in _RECENT:
        _RECENT.move_to_end(key)
        return _RECENT[key]
    out = _cast(v, f, camera)
    for a in (out.depth, out.hit, out.triangle, out.normals_f32, out.uvs_f32):
        a.flags.writeable = False
    _RECENT[key] = out
    while len(_RECENT) > _RECENT_SIZE:
        _RECENT.popitem(last=False)
    return out


@functools.lru_cache(maxsize=6)
def _pinhole_rays(k_bytes: bytes, width: int, height: int):
    """One ray per pixel centre of a camera (K as float64 bytes) in its own frame: the same
    for every cast into it (a 960 x 540 set costs ~20 ms, and a registration casts ~9 times
    into the same few cameras; 12 MB each at 960 x 540). Open3D reads the tensor, never
    writes it."""
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    k = np.frombuffer(k_bytes, dtype=np.float64).reshape(3, 3).copy()
    k[0, 2] += 0.5
    k[1, 2] += 0.5
    return o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(k), o3d.core.Tensor(np.eye(4)), width, height)


def _cast(vertices: np.ndarray, faces: np.ndarray, camera: Camera) -> RaycastImage:
    vc = transform_points(camera.camera_from_world, vertices)
    scene = triangle_scene(vc, faces)
    ans = scene.cast_rays(_pinhole_rays(camera.K.tobytes(), camera.width, camera.height))
    t = ans["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    # Rays have unit z, so t is depth along z.
    depth = np.where(hit, t, 0.0)
    tri = ans["primitive_ids"].numpy().astype(np.int64)
    tri[~hit] = -1
    return RaycastImage(depth, hit, tri, ans["primitive_normals"].numpy(), ans["primitive_uvs"].numpy())


def visible_vertices(vertices: np.ndarray, faces: np.ndarray, camera: Camera,
                     mask: np.ndarray | None = None, tol_mm: float = 0.5) -> np.ndarray:
    """Vertices that ``camera`` sees: in front, inside the image (and ``mask``), unoccluded.

    vertices: (V, 3) world frame, mm. mask: (H, W) bool, e.g. the liver mask, which
    excludes instrument pixels. A vertex is unoccluded when the first hit of the ray
    from the camera centre towards it lies within ``tol_mm`` (+0.2 % of its range)
    of the vertex. Returns (V,) bool.
    """
    vc = transform_points(camera.camera_from_world, vertices)
    uv, z = project(vc, camera)
    ui = np.round(uv[:, 0]).astype(np.int64)
    vi = np.round(uv[:, 1]).astype(np.int64)
    ok = (z > 1e-6) & (ui >= 0) & (ui < camera.width) & (vi >= 0) & (vi < camera.height)
    if mask is not None:
        ok[ok] &= np.asarray(mask, dtype=bool)[vi[ok], ui[ok]]
    idx = np.nonzero(ok)[0]
    if len(idx) == 0:
        return ok
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    scene = triangle_scene(vc, faces)
    rng = np.linalg.norm(vc[idx], axis=1)
    d = vc[idx] / rng[:, None]
    rays = np.concatenate([np.zeros_like(d), d], 1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    ok[idx] = t >= rng - (tol_mm + 2e-3 * rng)
    return ok
