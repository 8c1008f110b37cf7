"""Trimmed ICP (TrICP, Chetverikov et al. 2002) of the observations onto the model surface.

Pairs always go observation → model (each observed point to the model surface), and only
the best ``trim`` fraction of pairs enters each step, so unseen model parts and outliers
cost nothing and a shrunken model is never rewarded. Open3D's ``registration_icp`` has no
trimming, and letting it estimate scale collapses the source, hence these loops.
Stage 1: point-to-point with the scale inside its bounds (Umeyama); stage 2:
point-to-plane with Tukey's biweight, scale still free inside its bounds (a partial view
pins scale weakly, and point-to-point slides along it slowly). Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..runtime.threads import workers
from ..geometry.transform import Similarity, rotation_from_axis_angle, umeyama


class ModelSurface:
    """The model's triangle surface, densely sampled, for fast closest-point queries.

    vertices: (V, 3) mm, model frame; faces: (F, 3). About one sample per ``spacing``² mm²,
    each carrying its triangle's plane, so the foot of a query on the nearest sample's
    plane is the closest surface point up to O(spacing²·curvature). ``exact_distance``
    uses Open3D's ray-casting scene for reported figures.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, spacing: float, rng: np.random.Generator):
        self._setup(vertices, faces, *plane_samples(vertices, faces, spacing, rng), spacing)

    @classmethod
    def from_samples(cls, vertices: np.ndarray, faces: np.ndarray, samples: np.ndarray, sample_normals: np.ndarray,
                     spacing: float) -> "ModelSurface":
        """The surface from the samples :func:`plane_samples` drew before (the patient cache)."""
        self = cls.__new__(cls)
        self._setup(vertices, faces, samples, sample_normals, spacing)
        return self

    def _setup(self, vertices, faces, samples, sample_normals, spacing):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.samples, self.sample_normals = samples, sample_normals
        self.spacing = float(spacing)
        self.tree = cKDTree(self.samples)
        self._scene = None

    def closest(self, points: np.ndarray, max_dist: float = np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For query points (N, 3) mm, model frame: (foot points (N, 3) on the nearest
        sample's triangle plane, those planes' unit normals (N, 3), distance (N,) to the
        nearest sample, mm). Queries farther than ``max_dist`` from every sample get
        distance inf and their own position as foot (the k-d tree stops early for them)."""
        d, i = self.tree.query(points, distance_upper_bound=max_dist, workers=workers())
        miss = ~np.isfinite(d)
        i = np.where(miss, 0, i)
        p, n = self.samples[i], self.sample_normals[i]
        foot = points - ((points - p) * n).sum(1, keepdims=True) * n
        if miss.any():
            foot[miss] = points[miss]
        return foot, n, d

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) approximate distance (mm) to the surface: exact on the sample's plane when
        the query is within a sample spacing of it, the distance to the sample beyond."""
        foot, _, d = self.closest(points)
        plane = np.linalg.norm(points - foot, axis=1)
        return np.where(d <= self.spacing, plane, d)

    def exact_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) exact unsigned distance (mm) to the triangles (Open3D ``RaycastingScene``)."""
        from ..runtime.open3d_light import open3d_module
        o3d = open3d_module()

        if self._scene is None:
            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(self.vertices, dtype=np.float32)),
                                      o3d.core.Tensor(np.ascontiguousarray(self.faces, dtype=np.uint32)))
        q = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
        return self._scene.compute_distance(q).numpy().astype(np.float64)


def plane_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Samples of a triangle surface, about one per ``spacing``² mm², with their triangles'
    unit normals: (N, 3) mm, (N, 3). Every face gets its centroid, the rest is spread by
    area, so thin faces are not lost."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normals = cross / np.maximum(2.0 * area[:, None], 1e-12)
    n = max(int(np.ceil(area.sum() / spacing**2)), len(faces))
    extra = rng.choice(len(faces), n - len(faces), p=area / area.sum())
    f = np.concatenate([np.arange(len(faces)), np.sort(extra)])
    r1 = np.sqrt(rng.random(len(f)))
    r2 = rng.random(len(f))
    w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    w[: len(faces)] = 1.0 / 3.0
    return np.einsum("nk,nkd->nd", w, tri[f]), normals[f]


def residuals(obs: np.ndarray, surface: ModelSurface, pose: Similarity, exact: bool = False) -> np.ndarray:
    """(N,) distance, world mm, from observed points (N, 3) world to the posed model surface."""
    local = pose.inverse().apply(obs)
    return pose.scale * (surface.exact_distance(local) if exact else surface.distance(local))


def trimmed_rms(res: np.ndarray, trim: float) -> float:
    """RMS (mm) of the best ``trim`` fraction of residuals (N,)."""
    if len(res) == 0:
        return float("inf")
    k = max(1, int(np.ceil(trim * len(res))))
    r = np.partition(res, k - 1)[:k]
    return float(np.sqrt((r**2).mean()))


def trimmed_pairs(res: np.ndarray, trim: float, max_dist: float) -> np.ndarray:
    """(N,) bool: the best ``trim`` fraction of pairs by residual (N,), none beyond ``max_dist``."""
    k = max(3, int(np.ceil(trim * len(res))))
    cut = np.inf if k >= len(res) else np.partition(res, k - 1)[k - 1]
    return (res <= cut) & (res <= max_dist)


@dataclass(frozen=True)
class IcpResult:
    """pose: model → world; iterations: steps taken; converged: the last step moved the
    observations less than the tolerance."""

    pose: Similarity
    iterations: int
    converged: bool


def _clamp_scale(fit: Similarity, src: np.ndarray, dst: np.ndarray, bounds: tuple[float, float]) -> Similarity:
    s = float(np.clip(fit.scale, *bounds))
    if s == fit.scale:
        return fit
    return Similarity(s, fit.rotation, dst.mean(0) - s * fit.rotation @ src.mean(0))


def trimmed_icp_point_to_point(obs: np.ndarray, surface: ModelSurface, init: Similarity, *,
                               scale_bounds: tuple[float, float], trim: float, max_dist: float,
                               iterations: int = 15, tol_mm: float = 1e-3) -> IcpResult:
    """Trimmed point-to-point ICP with bounded scale.

    obs: (N, 3) world mm; init: model → world. Each step pairs every observed point with
    its closest model-surface point, keeps the best ``trim`` fraction (none beyond
    ``max_dist`` world mm), and refits ``obs ≈ s R c + t`` by Umeyama, s clamped to the
    bounds (``(1, 1)`` pins it). Converges when the posed pairs move less than ``tol_mm``.
    """
    pose = init
    fixed = scale_bounds[0] == scale_bounds[1]
    it = 0
    for it in range(1, iterations + 1):
        local = pose.inverse().apply(obs)
        c, _, d = surface.closest(local, max_dist / pose.scale + surface.spacing)
        res = np.where(np.isfinite(d), pose.scale * np.linalg.norm(local - c, axis=1), np.inf)
        keep = trimmed_pairs(res, trim, max_dist)
        if keep.sum() < 3:
            break
        src, dst = c[keep], obs[keep]
        fit = umeyama(src, dst, with_scale=not fixed)
        fit = Similarity(scale_bounds[0], fit.rotation, fit.translation) if fixed else fit
        fit = _clamp_scale(fit, src, dst, scale_bounds)
        move = np.abs(fit.apply(src) - pose.apply(src)).max()
        pose = fit
        if move < tol_mm:
            return IcpResult(pose, it, True)
    return IcpResult(pose, it, False)


def trimmed_icp_point_to_plane(obs: np.ndarray, surface: ModelSurface, init: Similarity, *,
                               scale_bounds: tuple[float, float], trim: float, max_dist: float,
                               kernel_mm: float, iterations: int = 30, tol_mm: float = 1e-4) -> IcpResult:
    """Trimmed point-to-plane ICP, Tukey-weighted, scale within its bounds.

    obs: (N, 3) world mm. Each step works in the model frame on the best ``trim``
    fraction of pairs: it linearises ``Σ w_i (n_i · (δ(q_i) − c_i))²`` for a small similarity
    δ(q) = (1 + σ) R(ω) (q − q̄) + q̄ + v about the centroid q̄ of the pairs' surface points
    (which decouples rotation and scale from translation), with Tukey's biweight of scale ``kernel_mm``
    (world) as IRLS weights, and applies the exact δ. When the scale would leave its
    bounds, it is clamped and the rigid part re-solved.
    """
    pose = init
    lo, hi = scale_bounds
    it = 0
    for it in range(1, iterations + 1):
        s = pose.scale
        local = pose.inverse().apply(obs)
        c, n, dist = surface.closest(local, max_dist / s + surface.spacing)
        res = np.where(np.isfinite(dist), s * np.linalg.norm(local - c, axis=1), np.inf)
        keep = trimmed_pairs(res, trim, max_dist)
        if keep.sum() < 7:
            break
        q, foot, nn = local[keep], c[keep], n[keep]
        d = ((q - foot) * nn).sum(1)  # signed distance to the plane, model mm
        k = kernel_mm / s
        w = np.where(np.abs(d) < k, (1.0 - (d / k) ** 2) ** 2, 0.0)
        if (w > 0).sum() < 7:
            break
        qbar = (w[:, None] * foot).sum(0) / w.sum()
        # Regressors from the feet on the surface, not the noisy observations: q·n carries
        # the same depth noise as d, which would bias σ (errors in variables) and let the
        # scale creep up a little at every step. (ω × d n)·n = 0, so rotation is unchanged.
        fc = foot - qbar
        a = np.concatenate([np.cross(fc, nn), nn, (fc * nn).sum(1, keepdims=True)], 1)
        cols = 7 if lo != hi else 6
        x = _weighted_solve(a[:, :cols], -d, w)
        sigma = x[6] if cols == 7 else 0.0
        # δ shrinks the observations by (1 + σ), i.e. the model grows: new scale s / (1 + σ).
        s_new = s / (1.0 + sigma)
        if not lo <= s_new <= hi:
            sigma = s / float(np.clip(s_new, lo, hi)) - 1.0
            x = _weighted_solve(a[:, :6], -d - sigma * a[:, 6], w)
        r_d = rotation_from_axis_angle(x[:3])
        delta = Similarity(1.0 + sigma, r_d, qbar + x[3:6] - (1.0 + sigma) * r_d @ qbar)
        pose = pose.compose(delta.inverse())
        move = s * np.abs(delta.apply(q) - q).max()
        if move < tol_mm:
            return IcpResult(pose, it, True)
    return IcpResult(pose, it, False)


def _weighted_solve(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """argmin_x Σ w (a x − b)² for a (N, K), b (N,), w (N,), lightly damped."""
    ata = (a * w[:, None]).T @ a
    atb = (a * w[:, None]).T @ b
    return np.linalg.solve(ata + 1e-9 * np.trace(ata) / len(ata) * np.eye(len(ata)), atb)
