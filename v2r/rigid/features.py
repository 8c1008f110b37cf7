"""Clouds and their features: the merged observation Q, the sampled model P, FPFH.

P and Q are treated alike (dense points, voxel-downsampled, PCA normals over the same
radius) so that their FPFH descriptors are comparable; only the normals' sign comes from
different knowledge (outward for the model, towards the camera for the observation).
Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class FeatureCloud:
    """A voxel-downsampled cloud with oriented normals and FPFH descriptors.

    points: (N, 3) float64 mm; normals: (N, 3) unit; features: (N, 33) float64 FPFH
    (each histogram sums to 300, Open3D's convention).
    """

    points: np.ndarray
    normals: np.ndarray
    features: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def _o3d_cloud(points: np.ndarray, normals: np.ndarray | None = None):
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pcd


def merge_views(views) -> tuple[np.ndarray, np.ndarray]:
    """Q = ∪ Q_v in the world frame.

    Returns (points (N, 3) world mm, origins (N, 3): the camera centre, world mm, of the
    view each point came from, used to orient normals towards the camera).
    """
    pts = [v.points_world for v in views]
    origins = [np.broadcast_to(v.camera.world_from_camera[:3, 3], p.shape) for v, p in zip(views, pts)]
    return np.concatenate(pts), np.concatenate(origins)


def statistical_inliers(points: np.ndarray, neighbours: int = 20, std_ratio: float = 2.0) -> np.ndarray:
    """(N,) bool: points kept by Open3D's statistical outlier removal (mean distance to
    ``neighbours`` nearest points within ``std_ratio`` standard deviations)."""
    keep = np.zeros(len(points), bool)
    if len(points) <= neighbours:
        keep[:] = True
        return keep
    _, idx = _o3d_cloud(points).remove_statistical_outlier(neighbours, std_ratio)
    keep[np.asarray(idx, dtype=np.int64)] = True
    return keep


def voxel_downsample(points: np.ndarray, voxel: float, origins: np.ndarray | None = None):
    """Voxel-grid averages of points (N, 3) mm at ``voxel`` mm (grid anchored at the
    points' minimum corner; output ordered by voxel index, so deterministic).

    Returns (points (M, 3), origins (M, 3) or None): each voxel's mean point and the
    mean of its points' camera centres.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return points.reshape(0, 3), None if origins is None else np.zeros((0, 3))
    cell = np.floor((points - points.min(0)) / voxel).astype(np.int64)
    dims = cell.max(0) + 1
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    _, inv, count = np.unique(key, return_inverse=True, return_counts=True)

    def mean(x):
        return np.stack([np.bincount(inv, x[:, k], len(count)) for k in range(3)], 1) / count[:, None]

    return mean(points), None if origins is None else mean(np.asarray(origins, dtype=np.float64))


def stride_subsample(points: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` of points (N, ...), by a fixed stride (deterministic, spread over all views)."""
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The observed patch's centroid (3,) and principal axes (3, 3), one a column, least spread
    first: its normal, then its short and long in-plane axes (points (N, 3) mm)."""
    q = np.asarray(points, dtype=np.float64)
    centre = q.mean(0)
    return centre, np.linalg.eigh(np.cov((q - centre).T))[1]


def estimate_normals(points: np.ndarray, radius: float, max_nn: int = 30) -> np.ndarray:
    """(N, 3) unit PCA normals over a ``radius`` mm ball (sign arbitrary)."""
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    pcd = _o3d_cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    return np.asarray(pcd.normals)


def orient_towards(normals: np.ndarray, points: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """Flip normals (N, 3) so each points towards its origin (N, 3) (the camera centre)."""
    flip = ((origins - points) * normals).sum(1) < 0
    return np.where(flip[:, None], -normals, normals)


def orient_along(normals: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Flip normals (N, 3) to agree in sign with reference directions (N, 3)."""
    flip = (normals * reference).sum(1) < 0
    return np.where(flip[:, None], -normals, normals)


def fpfh(points: np.ndarray, normals: np.ndarray, radius: float, max_nn: int = 100) -> np.ndarray:
    """(N, 33) Open3D FPFH descriptors over a ``radius`` mm ball."""
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    f = o3d.pipelines.registration.compute_fpfh_feature(
        _o3d_cloud(points, normals), o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    return np.asarray(f.data, dtype=np.float64).T.copy()


def sample_surface(vertices: np.ndarray, faces: np.ndarray, vertex_normals: np.ndarray, spacing: float,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random points on a triangle mesh, about one per ``spacing``² mm².

    vertices: (V, 3) mm; faces: (F, 3); vertex_normals: (V, 3) outward unit normals.
    Returns (points (N, 3) mm, normals (N, 3): the vertex normals interpolated, unit).
    """
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = max(int(np.ceil(area.sum() / spacing**2)), 1)
    f = rng.choice(len(faces), n, p=area / area.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    pts = np.einsum("nk,nkd->nd", w, tri[f])
    nrm = np.einsum("nk,nkd->nd", w, vertex_normals[faces[f]])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return pts, nrm


def mls_project(points: np.ndarray, radius: float, min_neighbours: int = 6) -> np.ndarray:
    """One moving-least-squares step of order 1: each point (N, 3) mm projected onto the
    PCA plane of its neighbours within ``radius`` mm (points with fewer than
    ``min_neighbours`` are left alone). Removes depth noise across the surface while
    keeping its shape up to O(radius² · curvature)."""
    from scipy.spatial import cKDTree

    n = len(points)
    if n == 0:
        return points.copy()
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    j = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    count = np.bincount(i, minlength=n).astype(np.float64)
    mean = np.stack([np.bincount(i, points[j, k], minlength=n) for k in range(3)], 1) / count[:, None]
    d = points[j] - mean[i]
    cov = np.zeros((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.bincount(i, d[:, a] * d[:, b], minlength=n)
    normal = np.linalg.eigh(cov)[1][:, :, 0]
    out = points - ((points - mean) * normal).sum(1, keepdims=True) * normal
    return np.where((count >= min_neighbours)[:, None], out, points)


def observation_features(points: np.ndarray, origins: np.ndarray, voxel: float, normal_radius: float,
                         feature_radius: float, smooth_radius: float = 0.0) -> FeatureCloud:
    """Q at ``voxel`` mm with normals towards the cameras and FPFH.

    points, origins: (N, 3) world mm (see :func:`merge_views`). With ``smooth_radius`` > 0
    the cloud is first averaged on a half-voxel grid and MLS-projected
    (:func:`mls_project`): FPFH on a smooth liver lives on small normal variations, which
    millimetre depth noise otherwise drowns."""
    if smooth_radius > 0:
        points, origins = voxel_downsample(points, 0.5 * voxel, origins)
        points = mls_project(points, smooth_radius)
    p, o = voxel_downsample(points, voxel, origins)
    n = orient_towards(estimate_normals(p, normal_radius), p, o)
    return FeatureCloud(p, n, fpfh(p, n, feature_radius))


def model_features(vertices: np.ndarray, faces: np.ndarray, vertex_normals: np.ndarray, voxel: float,
                   normal_radius: float, feature_radius: float, rng: np.random.Generator,
                   density: float = 3.0) -> FeatureCloud:
    """P: the model surface sampled ``density`` times finer than ``voxel``, downsampled to
    ``voxel`` mm like Q, PCA normals turned outwards, FPFH.

    vertices: (V, 3) mm; vertex_normals: (V, 3) outward (``v2r.geometry.mesh.outward_vertex_normals``).
    """
    dense, dense_n = sample_surface(vertices, faces, vertex_normals, voxel / density, rng)
    p, _ = voxel_downsample(dense, voxel)
    from scipy.spatial import cKDTree

    ref = dense_n[cKDTree(dense).query(p)[1]]
    n = orient_along(estimate_normals(p, normal_radius), ref)
    return FeatureCloud(p, n, fpfh(p, n, feature_radius))
