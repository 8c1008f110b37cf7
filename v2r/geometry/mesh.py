"""Surface geometry of the preop mesh that several stages need. Lengths in mm."""

from __future__ import annotations

import numpy as np
import trimesh


def referenced_vertices(faces: np.ndarray, count: int) -> np.ndarray | None:
    """Indices of the ``count`` vertices that some face of ``faces`` (F, 3) uses, or None
    when every vertex is (the common case, so callers keep their whole-array arithmetic).
    A vertex on no face is not part of the surface: it must not size or centre anything."""
    used = np.unique(np.asarray(faces))
    return None if len(used) == count else used


def vertex_areas(mesh: trimesh.Trimesh) -> np.ndarray:
    """(V,) a third of the area of the faces around each vertex, mm²."""
    a = np.zeros(len(mesh.vertices))
    np.add.at(a, np.asarray(mesh.faces).ravel(), np.repeat(mesh.area_faces / 3.0, 3))
    return a


def _outward_mesh(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """A copy of the mesh with its winding repaired and its faces turned outward."""
    m = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    trimesh.repair.fix_winding(m)
    if m.is_watertight and m.volume < 0:
        m.invert()
    return m


def outward_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals pointing out of the surface.

    Real meshes come with inconsistent winding (the P2ILF ``meshGT.obj`` does), so the
    winding is repaired on a copy first; the caller's faces are left as they are.
    """
    return np.asarray(_outward_mesh(vertices, faces).vertex_normals, dtype=np.float64)


def smoothed_vertex_normals(vertices: np.ndarray, faces: np.ndarray, radius_mm: float,
                            at: np.ndarray | None = None) -> np.ndarray:
    """(V, 3) unit outward normals at the scale of ``radius_mm``: each vertex's is the
    area-weighted mean of the normals of its own faces and of every face whose centroid lies
    within ``radius_mm`` of it (0: :func:`outward_vertex_normals`). at: (K,) distinct vertex
    indices to give them for, (K, 3) (None: every vertex).

    A segmentation's surface turns at the scale of its voxels (steps of a 2 mm slice, facets
    that decimation leaves on them), while a cloud's points are compared with the surface at
    the scale of its noise and spacing: a point-to-plane residual along a step's normal
    measures the step, not the distance. On a smooth mesh whose curvature radius is well
    above ``radius_mm`` the two agree to a few degrees.
    """
    idx = np.arange(len(vertices)) if at is None else np.asarray(at, dtype=np.int64)
    if radius_mm <= 0:
        return outward_vertex_normals(vertices, faces)[idx]
    from scipy import sparse
    from scipy.spatial import cKDTree

    m = _outward_mesh(vertices, faces)
    f = np.asarray(m.faces)
    near = cKDTree(m.triangles_center).query_ball_point(np.asarray(vertices, dtype=np.float64)[idx], radius_mm)
    row_of = np.full(len(vertices), -1, dtype=np.int64)
    row_of[idx] = np.arange(len(idx))
    own = row_of[f.ravel()]  # each face corner's row, -1 where that vertex is not asked for
    mine = own >= 0
    rows = np.concatenate([np.repeat(np.arange(len(near)), [len(i) for i in near]), own[mine]])
    cols = np.concatenate([np.concatenate([np.asarray(i, dtype=np.int64) for i in near] or [np.zeros(0, np.int64)]),
                           np.repeat(np.arange(len(f)), 3)[mine]])
    ring = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(idx), len(f)))
    ring.data[:] = 1.0  # a face both near and the vertex's own counts once
    n = np.asarray(ring @ (m.area_faces[:, None] * m.face_normals))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    # a vertex on no face, or whose faces cancel (a sheet folded on itself), keeps trimesh's
    return np.where(length > 1e-12, n / length.clip(1e-12), np.asarray(m.vertex_normals, dtype=np.float64)[idx])


def interpolated_normals(vertices: np.ndarray, faces: np.ndarray, bary, radius_mm: float = 0.0) -> np.ndarray:
    """(N, 3) unit outward normals at surface samples (``bary``: their (N, V) barycentric
    matrix over ``vertices``, mm), from :func:`smoothed_vertex_normals` at ``radius_mm``."""
    n = np.asarray(bary @ smoothed_vertex_normals(vertices, faces, radius_mm))
    return n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
