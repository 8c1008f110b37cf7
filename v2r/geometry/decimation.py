"""A coarser copy of a surface, and how the original's vertices hang on it.

:func:`decimate` is Open3D's quadric decimation, cleaned (the elastic model's coarse
volume mesh starts from it). :func:`coarse_copy` adds the link back: each original
vertex's closest point on the copy as barycentric weights of the copy's triangle, so a
displacement computed on the copy is known at every original vertex (the patient
network's simulations run on a copy of a large preop, :mod:`v2r.amortized.patient_training`).
Lengths in mm.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


def decimate(m, n_vertices: int):
    """``m`` (a trimesh.Trimesh) decimated by quadrics to about ``n_vertices`` (Open3D),
    merged and cleaned, its winding made consistent."""
    import trimesh

    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices), o3d.utility.Vector3iVector(m.faces))
    om = om.simplify_quadric_decimation(int(2 * n_vertices))  # closed genus-0: F ≈ 2 V
    om.remove_degenerate_triangles()
    om.remove_duplicated_triangles()
    om.remove_unreferenced_vertices()
    out = trimesh.Trimesh(np.asarray(om.vertices), np.asarray(om.triangles), process=True)
    trimesh.repair.fix_winding(out)
    return out


class CoarseCopy(NamedTuple):
    """vertices: (C, 3) mm, the copy's, in the original's frame; faces: (G, 3); link: (V, C)
    sparse, row i the barycentric weights of original vertex i's closest point on the copy,
    so ``link @ values`` carries per-copy-vertex values (e.g. displacements (C, 3), mm) to
    the V original vertices; gap_mm: the largest distance from an original vertex to the copy."""

    vertices: np.ndarray
    faces: np.ndarray
    link: object
    gap_mm: float


def coarse_copy(vertices: np.ndarray, faces: np.ndarray, n_vertices: int) -> CoarseCopy:
    """A copy of the surface (vertices (V, 3) mm, faces (F, 3)) with about ``n_vertices``
    vertices (:func:`decimate`), linked back to the original's vertices."""
    import scipy.sparse as sp
    import trimesh

    from ..render.raycast import triangle_scene
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    v = np.asarray(vertices, dtype=np.float64)
    c = decimate(trimesh.Trimesh(v, np.asarray(faces), process=False), n_vertices)
    cv, cf = np.asarray(c.vertices, dtype=np.float64), np.asarray(c.faces, dtype=np.int64)
    hit = triangle_scene(cv, cf).compute_closest_points(o3d.core.Tensor(v.astype(np.float32)))
    tri = cf[hit["primitive_ids"].numpy().astype(np.int64)]
    foot = hit["points"].numpy().astype(np.float64)
    bary = np.clip(trimesh.triangles.points_to_barycentric(cv[tri], foot), 0.0, None)
    bary /= bary.sum(1, keepdims=True).clip(1e-300)
    link = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(len(v)), 3), tri.ravel())), shape=(len(v), len(cv)))
    return CoarseCopy(cv, cf, link, float(np.linalg.norm(v - foot, axis=1).max()))
