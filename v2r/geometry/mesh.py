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


def outward_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit vertex normals pointing out of the surface.

    Real meshes come with inconsistent winding (the P2ILF ``meshGT.obj`` does), so the
    winding is repaired on a copy first; the caller's faces are left as they are.
    """
    m = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    trimesh.repair.fix_winding(m)
    if m.is_watertight and m.volume < 0:
        m.invert()
    return np.asarray(m.vertex_normals, dtype=np.float64)
