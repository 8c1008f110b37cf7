"""Where on the preop the seen patch lies, without features: anchors × turns, trimmed ICP.

A laparoscope sees a tenth to a third of the liver, often a smooth patch. On a liver from a
segmentation (voxel steps on its surface) FPFH can match such a patch to the wrong part of
the liver in every hypothesis PROSAC draws, and ICP from there stays wrong (the seed 80-140°
off, the trimmed residual several times the truth's; ``benchmarks/results/accuracy-issue34.md``).
This search needs no descriptor: it lays the patch on the preop at ``anchors`` vertices
spread evenly over the liver (farthest-point sampling), the patch's normal on the surface's,
turned about it in ``turns`` steps, runs a few steps of trimmed point-to-point ICP from each of
these starts at once, and keeps the ``keep`` distinct poses that fit the patch best. They join the seed's hypotheses
(:func:`v2r.rigid.seed.rigid_seed`), which judges them like PROSAC's.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.mesh import smoothed_vertex_normals
from ..geometry.sampling import farthest_samples
from ..geometry.transform import Similarity, rotation_angle_deg, rotation_from_axis_angle
from ..runtime.threads import workers
from .features import principal_axes, stride_subsample
from .prosac import umeyama_batch


def _turn_onto(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) the shortest rotation taking unit vector ``a`` onto unit vector ``b``."""
    axis = np.cross(a, b)
    sin, cos = np.linalg.norm(axis), float(a @ b)
    if sin < 1e-9:
        if cos > 0:
            return np.eye(3)
        # half a turn about any axis normal to a
        p = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
        return rotation_from_axis_angle(np.pi * p / np.linalg.norm(p))
    return rotation_from_axis_angle(axis / sin * np.arctan2(sin, cos))


def placement_poses(observed: np.ndarray, origins: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                    samples: np.ndarray, anchors: int = 120, turns: int = 12, points: int = 100, iterations: int = 8,
                    prune_after: int = 3, trim: float = 0.8, keep: int = 6, distinct_deg: float = 15.0,
                    normal_radius: float = 10.0, model_points: int = 8000) -> list[tuple[Similarity, float]]:
    """The rigid poses model → world (scale 1) that lay the observed patch best on the model.

    observed: (N, 3) world mm, the views' merged clouds; origins: (N, 3) their cameras'
    centres, world mm; vertices (V, 3), faces (F, 3): the model (model frame, mm); samples:
    (S, 3) points on its surface (model frame, mm). Each of ``anchors`` evenly spread vertices
    is a start for each of ``turns`` turns about the patch's normal (its least principal
    axis, towards the cameras) onto the anchor's outward normal at the scale of
    ``normal_radius`` mm (:func:`v2r.geometry.mesh.smoothed_vertex_normals`); every start runs
    ``iterations`` steps of point-to-point ICP on ``points`` of the observations against
    ``model_points`` of the samples, keeping the best ``trim`` of pairs; after ``prune_after``
    steps only the best quarter of the starts goes on. Returns up to ``keep`` (pose, trimmed
    RMS mm) at least ``distinct_deg`` apart in rotation, best first. Deterministic.
    """
    q = np.asarray(observed, dtype=np.float64)
    if len(q) < 3 or anchors < 1 or turns < 1:
        return []
    qs = stride_subsample(q, points)
    centre, axes = principal_axes(q)
    m = axes[:, 0]
    if m @ (np.asarray(origins, dtype=np.float64).mean(0) - centre) < 0:
        m = -m  # the patch's normal points towards the cameras, as the surface's outward normal does
    at = farthest_samples(vertices, anchors)
    an = smoothed_vertex_normals(vertices, faces, normal_radius, at)
    spin = [rotation_from_axis_angle(m * (2.0 * np.pi * k / turns)) for k in range(turns)]
    rot = np.stack([sp @ _turn_onto(n, m) for n in an for sp in spin])  # (A·T, 3, 3)
    anchor_at = np.repeat(np.asarray(vertices, dtype=np.float64)[at], turns, axis=0)
    tra = centre - np.einsum("sij,sj->si", rot, anchor_at)  # the anchor onto the patch's centroid

    # a sparser copy of the samples for the search: a start's residual only ranks it
    model = stride_subsample(samples, model_points)
    tree = cKDTree(model)
    n_keep = max(3, int(np.ceil(trim * len(qs))))
    rms = np.full(len(rot), np.inf)
    for it in range(iterations + 1):
        local = np.einsum("sji,spj->spi", rot, qs[None] - tra[:, None])  # R^T (q - t): model frame
        d, j = tree.query(local.reshape(-1, 3), workers=workers())
        d, j = d.reshape(local.shape[:2]), j.reshape(local.shape[:2])
        cut = np.partition(d, n_keep - 1, axis=1)[:, n_keep - 1:n_keep]
        w = (d <= cut).astype(np.float64)
        rms = np.sqrt((np.where(w > 0, d, 0.0) ** 2).sum(1) / w.sum(1))
        if it == iterations:
            break
        if it == prune_after:
            # most starts are far off after a few steps: only the best quarter goes on
            best = np.sort(np.argsort(rms, kind="stable")[: max(keep, len(rms) // 4)])
            rot, tra, j, w = rot[best], tra[best], j[best], w[best]
        _, rot, tra = umeyama_batch(model[j], np.broadcast_to(qs, j.shape + (3,)), (1.0, 1.0), w)
    out: list[tuple[Similarity, float]] = []
    for i in np.argsort(rms, kind="stable"):
        if len(out) >= keep:
            break
        if all(rotation_angle_deg(rot[i], p.rotation) >= distinct_deg for p, _ in out):
            out.append((Similarity(1.0, rot[i], tra[i]), float(rms[i])))
    return out
