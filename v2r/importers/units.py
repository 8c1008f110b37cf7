"""Length units of imported files: read in the unit a layout declares, refuse what looks like another.

A file carries no unit, so the importer knows it from the layout (P2I-LReg meshes are
metres, its clouds millimetres) or from the user (``--mesh-units``, ``--depth-scale``).
A wrong unit is off by 10x or 1000x, far outside what a liver can measure, so a
plausible range of sizes in mm is enough to catch it and to name the likely unit (the
ranges and units themselves: :mod:`v2r.io.units`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from ..io.case import check_points, load_mesh, read_vertices
from ..errors import InputError, missing
from ..io.units import CLOUD_EXTENT_MM, DEPTH_MM, LIVER_EXTENT_MM, UNIT_MM, UNIT_NAME, check_size, likely_unit, unit_scale


def read_mesh_mm(path: str | Path, unit: str, hint: str = "") -> trimesh.Trimesh:
    """A triangle mesh whose file is in ``unit``, returned in mm (:func:`v2r.io.case.load_mesh`).

    Raises InputError when the file's extent does not look like a liver in ``unit``.
    """
    path = Path(path)
    if not path.is_file():
        raise missing(path)
    raw = _raw_vertices(path)
    check_size(path, float(np.ptp(raw, axis=0).max()), unit, LIVER_EXTENT_MM, "mesh extent", hint)
    return load_mesh(path, unit_scale(unit))


def _raw_vertices(path: Path) -> np.ndarray:
    """(V, 3) the vertices as stored, in the file's unit."""
    try:
        geom = trimesh.load(str(path), process=False, skip_materials=True)
    except Exception as e:  # trimesh raises many kinds on corrupt files
        raise InputError(path, f"unreadable mesh ({type(e).__name__}: {e})") from None
    if isinstance(geom, trimesh.Scene):
        parts = [np.asarray(g.vertices) for g in geom.geometry.values()]
        v = np.concatenate(parts) if parts else np.zeros((0, 3))
    else:
        v = np.asarray(geom.vertices, dtype=np.float64).reshape(-1, 3)
    if len(v) == 0 or not np.isfinite(v).all():
        raise InputError(path, "mesh has no vertices, or non-finite ones")
    return v


def read_cloud_mm(path: str | Path, unit: str = "mm", hint: str = "") -> np.ndarray:
    """A point cloud (PLY, or the vertices of any mesh file) in ``unit``, as (N, 3) float64 mm.

    Extra vertex properties (colours, normals) are ignored. Raises InputError when the
    file is missing or unreadable, empty, non-finite, or not sized like a liver surface.
    """
    path = Path(path)
    pts = read_vertices(path)
    # Layouts pad clouds with (0, 0, 0) rows (the Self-P2IR loader drops them too).
    pts = pts[~(pts == 0).all(1)]
    if len(pts) == 0:
        raise InputError(path, "point cloud is empty")
    if not np.isfinite(pts).all():
        raise InputError(path, f"point cloud has {int((~np.isfinite(pts).all(1)).sum())} point(s) with NaN or inf")
    if len(pts) > 1:
        check_size(path, float(np.ptp(pts, axis=0).max()), unit, CLOUD_EXTENT_MM, "point cloud extent", hint)
    return check_points(path, pts * unit_scale(unit), "point cloud")


def check_depth_mm(path: Path, depth_mm: np.ndarray, mask: np.ndarray, hint: str = "") -> None:
    """Raise InputError when the median depth inside ``mask`` (mm) is not a laparoscopic distance.

    depth_mm: (H, W) mm along z, 0 = none; mask: (H, W) bool.
    """
    d = depth_mm[mask & (depth_mm > 0)]
    if d.size == 0:
        raise InputError(path, "no depth > 0 inside the mask")
    med = float(np.median(d))
    if not DEPTH_MM[0] <= med <= DEPTH_MM[1]:
        guess = likely_unit(med, DEPTH_MM)
        looks = f"; the depth looks like {UNIT_NAME[guess]}" if guess else ""
        raise InputError(path, f"median depth inside the mask is {med:.4g} mm, not a laparoscopic distance "
                               f"({DEPTH_MM[0]:g}-{DEPTH_MM[1]:g} mm){looks}" + (f"; {hint}" if hint else ""))
