"""Points on the preop surface: the even samples the fits' data terms and priors see, and a
dense sampling that no triangle escapes (the volume lattice's shell). Lengths in mm.

The even samples depend on the preop alone, so they go through the patient cache.
"""

from __future__ import annotations

import numpy as np


def farthest_samples(points: np.ndarray, count: int) -> np.ndarray:
    """(count,) indices of ``points`` (V, 3) by farthest-point sampling from the point nearest
    the centroid: deterministic, even over the surface (the patient network's fixed samples,
    the placement search's anchors)."""
    x = np.asarray(points, dtype=np.float64)
    count = min(count, len(x))
    first = int(np.argmin(((x - x.mean(0)) ** 2).sum(1)))
    chosen = np.empty(count, np.int64)
    chosen[0] = first
    d = ((x - x[first]) ** 2).sum(1)
    for i in range(1, count):
        chosen[i] = int(np.argmax(d))
        d = np.minimum(d, ((x - x[chosen[i]]) ** 2).sum(1))
    return chosen


def surface_samples(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int):
    """:func:`even_surface_samples` through the patient cache (:mod:`v2r.io.cache`)."""
    from ..io.cache import fetch

    v, f = np.asarray(vertices), np.asarray(faces)
    return fetch(SURFACE_SAMPLES, (v, f, int(count), int(seed)), lambda: even_surface_samples(v, f, count, seed))


def even_surface_samples(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int):
    """An even sampling of the preop surface, the points the losses see.

    Returns (points (N, 3) mm, B): B is the (N, V) sparse barycentric matrix with
    ``points = B @ vertices``, so a displacement known at the vertices is known at the
    samples. Even (Poisson-disk-like) samples rather than the vertices: the splat radius
    follows the mean spacing, so a clumpy or coarse vertex set renders a silhouette too
    large (28 % too large for a 1170-vertex liver) and the silhouette term then shrinks
    and shifts the liver.
    """
    import scipy.sparse as sp
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pts, fidx = trimesh.sample.sample_surface_even(mesh, count, seed=seed)
    tri = np.asarray(faces)[fidx]
    bary = trimesh.triangles.points_to_barycentric(np.asarray(vertices)[tri], pts)
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(1, keepdims=True)
    n = len(pts)
    b = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(n), 3), tri.ravel())), shape=(n, len(vertices)))
    return np.asarray(b @ vertices), b


def _samples_kind():
    from ..io.cache import Kind, sparse_from_arrays, sparse_to_arrays

    return Kind("surface-samples", 1, lambda it: {"points": it[0], **sparse_to_arrays("bary", it[1])},
                lambda d: (d["points"], sparse_from_arrays("bary", d)))


SURFACE_SAMPLES = _samples_kind()


def dense_surface_points(v: np.ndarray, f: np.ndarray, step: float, max_points: int = 20_000_000) -> np.ndarray:
    """(P, 3) mm: points on every triangle no farther than ``step`` (mm) apart, the referenced
    vertices included. ValueError where more than ``max_points`` would be needed."""
    tri = v[f]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
    subdiv = np.clip(np.ceil(longest / step), 1, 256).astype(int)
    total = float(((subdiv + 1) * (subdiv + 2) // 2).sum())
    if total > max_points:
        raise ValueError(f"{total:.0f} points, more than {max_points}, would be needed {step:.3g} mm apart")
    out = [v[np.unique(f)]]
    for n in np.unique(subdiv):
        t = tri[subdiv == n]
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        a, b = i[keep] / n, j[keep] / n
        w = np.stack([1 - a - b, a, b], 1)  # (k, 3)
        out.append(np.einsum("kc,tcd->tkd", w, t).reshape(-1, 3))
    return np.concatenate(out)
