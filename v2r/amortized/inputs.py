"""What the network sees of a case: P and Q as even, oriented clouds of ~1-2 k points.

P is the preop surface sampled densely and voxel-averaged, with PCA normals turned
outwards; Q is each view's cloud after the rigid seed's own outlier removal and MLS
smoothing, merged in the world frame and voxel-averaged at the *same* voxel as P, with
normals towards the cameras. Same density on both sides keeps the one-to-one assumption
of the Sinkhorn assignment honest. Built from the primitives of :mod:`v2r.rigid.features`
(no FPFH). Both stay in mm in their own frames (P: preop, Q: world); the network divides
lengths by ``half_extent`` (half the preop bounding box's longest side).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.mesh import outward_vertex_normals
from ..rigid.features import (estimate_normals, fpfh, merge_views, mls_project, orient_along, orient_towards,
                              sample_surface, statistical_inliers, voxel_downsample)


@dataclass(frozen=True)
class InputSettings:
    """How P and Q are sampled.

    voxel_fraction: the voxel, as a fraction of the preop bounding-box diagonal (mm).
    model_density: preop surface samples per voxel side before averaging.
    max_model_points / max_observed_points: caps after the voxel grid (a seeded random
    subset beyond). normal_radius_voxels: PCA normal radius. smooth_radius_voxels: MLS
    radius for Q (0 = off). outlier_neighbours / outlier_std_ratio: statistical outlier
    removal of each view (as the rigid seed). node_voxels: the coarse nodes of the
    transformer, one per cell of this many voxels. fpfh_radius_voxels: FPFH descriptors
    (Open3D, rotation-invariant) over this radius as the points' input features (0 = none:
    the encoder sees only the point-pair geometry of its kNN edges).
    """

    voxel_fraction: float = 0.025
    model_density: float = 3.0
    max_model_points: int = 1536
    max_observed_points: int = 1024
    normal_radius_voxels: float = 2.0
    smooth_radius_voxels: float = 1.0
    outlier_neighbours: int = 20
    outlier_std_ratio: float = 2.0
    node_voxels: float = 3.0
    fpfh_radius_voxels: float = 4.0
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "voxel_fraction": "(0, 0.5]", "model_density": "(0, 100]", "max_model_points": "[16, inf)",
        "max_observed_points": "[16, inf)", "normal_radius_voxels": "(0, inf)",
        "smooth_radius_voxels": "[0, inf)", "outlier_neighbours": "[1, 1000]",
        "outlier_std_ratio": "(0, inf)", "node_voxels": "(0, inf)", "fpfh_radius_voxels": "[0, inf)"
    }

    @property
    def feature_dim(self) -> int:
        """Width of the per-point input features (33 FPFH bins, or 0)."""
        return 33 if self.fpfh_radius_voxels > 0 else 0


@dataclass(frozen=True, eq=False)
class NetworkInputs:
    """One case as the network sees it.

    model_points, model_normals: (N_P, 3) P in the preop frame, mm, outward unit normals.
    obs_points, obs_normals: (N_Q, 3) Q in the world frame, mm, normals towards the cameras.
    centre: (3,) preop bounding-box centre, mm; half_extent: half its longest side, mm
    (the normalisation of :class:`v2r.nonrigid.field.DisplacementField`). voxel_mm: the sampling voxel.
    model_nodes, obs_nodes: (M_P,), (M_Q,) int64 indices of the coarse nodes;
    model_to_node, obs_to_node: (N_P,), (N_Q,) int64 the node (position in *_nodes) of
    each point. model_features, obs_features: (N, F) float32 input features (FPFH, each
    of its three 11-bin histograms normalised to sum 1), F = 0 without.
    """

    model_points: np.ndarray
    model_normals: np.ndarray
    obs_points: np.ndarray
    obs_normals: np.ndarray
    centre: np.ndarray
    half_extent: float
    voxel_mm: float
    model_nodes: np.ndarray
    model_to_node: np.ndarray
    obs_nodes: np.ndarray
    obs_to_node: np.ndarray
    model_features: np.ndarray
    obs_features: np.ndarray

    def to_npz(self) -> dict:
        return {k: np.asarray(getattr(self, k)) for k in self.__dataclass_fields__}

    @staticmethod
    def from_npz(d) -> "NetworkInputs":
        kw = {k: np.asarray(d[k]) for k in NetworkInputs.__dataclass_fields__}
        kw["half_extent"] = float(kw["half_extent"])
        kw["voxel_mm"] = float(kw["voxel_mm"])
        return NetworkInputs(**kw)


def preop_frame(vertices: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(bounding-box centre (3,), half its longest side, its diagonal), mm."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    return (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-6), float(np.linalg.norm(hi - lo))


def voxel_nodes(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Coarse nodes of a cloud: per occupied cell of side ``cell`` mm, the point nearest
    the cell's mean. points: (N, 3) mm. Returns (node indices (M,) into points, sorted by
    cell; node of each point (N,) as a position in the node array)."""
    mean, _ = voxel_downsample(points, cell)
    tree = cKDTree(points)
    nodes = np.unique(tree.query(mean)[1])
    to_node = cKDTree(points[nodes]).query(points)[1]
    return nodes.astype(np.int64), to_node.astype(np.int64)


def _cap(n: int, cap: int, rng: np.random.Generator) -> np.ndarray:
    return np.arange(n) if n <= cap else np.sort(rng.choice(n, cap, replace=False))


def model_cloud(vertices: np.ndarray, faces: np.ndarray, voxel: float, s: InputSettings,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """P: (N, 3) preop-frame points, mm, and (N, 3) outward unit normals (as
    :func:`v2r.rigid.features.model_features`, without FPFH)."""
    dense, dense_n = sample_surface(vertices, faces, outward_vertex_normals(vertices, faces), voxel / s.model_density,
                                    rng)
    p, _ = voxel_downsample(dense, voxel)
    ref = dense_n[cKDTree(dense).query(p)[1]]
    n = orient_along(estimate_normals(p, s.normal_radius_voxels * voxel), ref)
    keep = _cap(len(p), s.max_model_points, rng)
    return p[keep], n[keep]


def observed_cloud(views, voxel: float, s: InputSettings, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Q: (N, 3) world-frame points, mm, and (N, 3) unit normals towards the cameras.

    Each view is cleaned alone (outliers, then MLS on a half-voxel grid: monocular depth
    has a per-view bias, and smoothing across views would average it into a thick
    surface), then all views are merged on the voxel grid."""
    pts, origins = [], []
    for v in views:
        p, o = merge_views([v])
        keep = statistical_inliers(p, s.outlier_neighbours, s.outlier_std_ratio)
        p, o = voxel_downsample(p[keep], 0.5 * voxel, o[keep])
        if s.smooth_radius_voxels > 0:
            p = mls_project(p, s.smooth_radius_voxels * voxel)
        pts.append(p), origins.append(o)
    q, o = voxel_downsample(np.concatenate(pts), voxel, np.concatenate(origins))
    n = orient_towards(estimate_normals(q, s.normal_radius_voxels * voxel), q, o)
    keep = _cap(len(q), s.max_observed_points, rng)
    return q[keep], n[keep]


def prepare_inputs(case, settings: InputSettings = InputSettings(), seed: int = 0) -> NetworkInputs:
    """P and Q of ``case`` (a :class:`v2r.io.case.Case`); the same case and seed give the same inputs."""
    rng = np.random.default_rng(seed)
    verts = np.asarray(case.preop.vertices, dtype=np.float64)
    faces = np.asarray(case.preop.faces, dtype=np.int64)
    # the surface's frame: far vertices on no face (a doubtful preop, warned of) would size the voxels
    centre, half, diag = preop_frame(verts[np.unique(faces)])
    voxel = settings.voxel_fraction * diag
    p, pn = model_cloud(verts, faces, voxel, settings, rng)
    q, qn = observed_cloud(case.views, voxel, settings, rng)
    mn, m2n = voxel_nodes(p, settings.node_voxels * voxel)
    on, o2n = voxel_nodes(q, settings.node_voxels * voxel)
    fp, fq = point_features(p, pn, voxel, settings), point_features(q, qn, voxel, settings)
    return NetworkInputs(p, pn, q, qn, centre, half, voxel, mn, m2n, on, o2n, fp, fq)


def point_features(points: np.ndarray, normals: np.ndarray, voxel: float, s: InputSettings) -> np.ndarray:
    """(N, F) float32 input features of a cloud: FPFH over ``fpfh_radius_voxels``, each
    11-bin histogram scaled to sum 1 (Open3D's sum to 200), or (N, 0)."""
    if s.fpfh_radius_voxels <= 0:
        return np.zeros((len(points), 0), np.float32)
    return (fpfh(points, normals, s.fpfh_radius_voxels * voxel) / 200.0).astype(np.float32)


def interpolation_weights(sources: np.ndarray, queries: np.ndarray, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-distance weights to carry per-point features from sources (N, 3) to
    queries (M, 3), mm (PointNet++'s feature propagation). Returns (indices (M, k) int64,
    weights (M, k) float32 summing to 1)."""
    k = min(k, len(sources))
    d, i = cKDTree(sources).query(queries, k=list(range(1, k + 1)))  # a list keeps the (M, k) shape for k = 1
    w = 1.0 / np.maximum(d, 1e-6)
    w /= w.sum(1, keepdims=True)
    return i.astype(np.int64), w.astype(np.float32)
