"""Tetrahedral meshes of the preop volume that build on every surface ``v2r check`` accepts.

Two meshes of the preop volume are made, one construction serving both:

- :func:`coarse_mesh`, the elastic model's (:mod:`v2r.nonrigid.elastic`): about ``n_vertices``
  surface nodes, the preop vertices linked barycentrically;
- :func:`exact_mesh`, the outputs' (:mod:`v2r.nonrigid.deformation`): nodes starting with the preop
  vertices themselves, interior nodes about two edges apart (a surface of more than
  ``EXACT_MAX_VERTICES``: the coarse mesh's tets after its vertices, as the lattice's are).

Each first asks TetGen (the surface decimated for the coarse one), inside a forked child
(:mod:`v2r.runtime.contained`), so that a surface on which TetGen corrupts the heap costs a
fallback, not the process. What TetGen gives is checked (finite nodes, indices in range,
tets of positive volume, one connected body). Where TetGen refuses the surface, aborts or
fails the check, the mesh is a **lattice**: cubes of a regular grid, each cut into six
tetrahedra (the Kuhn subdivision, conforming between neighbours), kept where the cell is
inside the surface or touched by it. Inside is decided on the grid itself: the cells the
surface passes through, then every cell that the outside cannot reach through free cells.
That needs no consistent winding, no manifold edges and no freedom from self-intersection;
holes in an open surface are closed by a morphological closing first, up to a few cells
wide. The lattice covers every surface vertex, so each is linked inside a tet.

The elastic model keeps only the largest connected body (tets, or cells, joined through
faces): an island of the preop then moves with the nearest part of the liver instead of
floating free of the elastic energy, and ``notes`` says so. Lengths are mm throughout.
"""

from __future__ import annotations

from itertools import permutations
from typing import NamedTuple

import numpy as np

from ..runtime.contained import NativeFailure, run_contained
from .decimation import decimate
from .sampling import dense_surface_points

# How long TetGen may take before it counts as hung (it hangs on some folded surfaces): a
# 4000-vertex liver meshes in ~1 s, and time grows about linearly with the faces.
TETGEN_TIMEOUT_S = 20.0
# Above this many surface vertices the outputs' mesh fills the volume from a coarse mesh of
# about INSIDE_VERTICES surface vertices instead of TetGen -Y on the surface itself, which
# makes ~6 tets a face (64 k vertices: 820 k tets, 25 s, and ~10 s of every command's
# outputs), while Δ comes from the elastic model's few hundred nodes.
EXACT_MAX_VERTICES = 12000
INSIDE_VERTICES = 4000
TETGEN_TIMEOUT_S_PER_FACE = 2e-4

# The six tetrahedra of a unit cube along its main diagonal (Kuhn): corner offsets (0/1 per axis)
_KUHN = np.array([[[0, 0, 0], list(np.eye(3, dtype=int)[p[0]]), list(np.eye(3, dtype=int)[p[0]] + np.eye(3, dtype=int)[p[1]]),
                   [1, 1, 1]] for p in permutations(range(3))], dtype=np.int64)  # (6, 4, 3)


class VolumeMesh(NamedTuple):
    """A tetrahedral mesh of the preop volume.

    nodes: (n, 3) float64, preop frame, mm. tets: (T, 4) int64 node indices, positively
    oriented. method: "tetgen" (the surface as it is), "tetgen-decimated" (the surface
    decimated first) or "lattice". why: why a lattice serves (TetGen's refusal or abort),
    "" otherwise. notes: the doubts about the preop's geometry that the mesh shows, one line
    each (bodies left out, an open surface), for the user's warnings.
    """

    nodes: np.ndarray
    tets: np.ndarray
    method: str
    notes: tuple[str, ...] = ()
    why: str = ""


class VolumeError(ValueError):
    """No volume mesh can be made of the surface (it encloses nothing a lattice can hold)."""


# ---------------------------------------------------------------- the two meshes

def coarse_mesh(vertices: np.ndarray, faces: np.ndarray, n_vertices: int, radius_edge_ratio: float = 2.0,
                max_surface_vertices: int | None = None) -> VolumeMesh:
    """The elastic model's mesh: TetGen on the surface decimated to about ``n_vertices``
    (then 2, 1/2, 4 and 1/4 times as many, at least 100 and at most the surface itself),
    or on the surface as it is when it has at most ``max_surface_vertices``; else a lattice
    of about as many nodes. vertices: (V, 3) mm; faces: (F, 3)."""
    v, f = _clean_arrays(vertices, faces)
    full = len(v)
    sizes = [full] if max_surface_vertices is not None and full <= max_surface_vertices else []
    for i, n in enumerate((n_vertices, 2 * n_vertices, n_vertices // 2, 4 * n_vertices, n_vertices // 4)):
        n = min(n, full)
        if (i == 0 or n >= 100) and n not in sizes:
            sizes.append(n)
    try:
        nodes, tets, size = run_contained(_tetgen_coarse, v, f, sizes, radius_edge_ratio, what="TetGen",
                                          timeout_s=_timeout(f))
        mesh, notes = _checked(nodes, tets)
        return VolumeMesh(mesh[0], mesh[1], "tetgen" if size == full else "tetgen-decimated", notes)
    except (NativeFailure, VolumeError) as e:
        reason = str(e)
    nodes, tets, notes = lattice_mesh(v, f, n_nodes=_lattice_nodes(n_vertices))
    return VolumeMesh(nodes, tets, "lattice", notes, reason)


def exact_mesh(vertices: np.ndarray, faces: np.ndarray, min_ratio: float = 1.5, max_volume: float = 1.0) -> VolumeMesh:
    """The outputs' mesh, its first V nodes exactly the preop vertices (V, 3) mm.

    TetGen with ``-Y`` (no Steiner points on the surface), a radius-edge bound
    ``min_ratio`` and a volume bound of ``max_volume`` h³ (h the mean edge). Where TetGen
    cannot keep the vertices as they are, the lattice's nodes follow the V vertices, which
    its tets do not use: Δ at a vertex is then its own value, and inside it is the
    lattice's P1 interpolation (:class:`v2r.nonrigid.deformation.VolumeDeformation`).
    A surface of more than ``EXACT_MAX_VERTICES`` (a segmentation exported at full
    resolution) is filled the same way from :func:`coarse_mesh` of it (method "coarse-inside").
    """
    v, f = _clean_arrays(vertices, faces)
    if filled_from_coarse(len(v)):
        inner = coarse_mesh(v, f, INSIDE_VERTICES)
        return VolumeMesh(np.concatenate([v, inner.nodes]), inner.tets + len(v), "coarse-inside", inner.notes,
                          inner.why)
    edge = _mean_edge(v, f)
    try:
        nodes, tets = run_contained(_tetgen_exact, v, f, min_ratio, max_volume * edge**3, what="TetGen",
                                    timeout_s=_timeout(f))
        (nodes, tets), notes = _checked(nodes, tets, keep_first=len(v))
        if len(nodes) >= len(v) and np.abs(nodes[: len(v)] - v).max() <= 1e-9 * np.ptp(v, 0).max():
            return VolumeMesh(nodes, tets, "tetgen", notes)
        reason = "TetGen merged or reordered the surface vertices"
    except (NativeFailure, VolumeError) as e:
        reason = str(e)
    corners, tets, notes = lattice_mesh(v, f, spacing=2.0 * edge)
    return VolumeMesh(np.concatenate([v, corners]), tets + len(v), "lattice", notes, reason)


def filled_from_coarse(n_vertices: int) -> bool:
    """Whether :func:`exact_mesh` fills a surface of ``n_vertices`` from :func:`coarse_mesh`
    (method "coarse-inside"; its patient-cache entry says so, :mod:`v2r.nonrigid.deformation`)."""
    return n_vertices > EXACT_MAX_VERTICES


def _timeout(faces: np.ndarray) -> float:
    return TETGEN_TIMEOUT_S + TETGEN_TIMEOUT_S_PER_FACE * len(faces)


def _lattice_nodes(n_surface_vertices: int) -> int:
    # TetGen's coarse model of a liver has ~1.1 nodes per surface vertex (332 for 300)
    return max(40, int(round(1.1 * n_surface_vertices)))


# ---------------------------------------------------------------- TetGen (in the child)

def _tetgen_coarse(v: np.ndarray, f: np.ndarray, sizes: list[int], ratio: float):
    import tetgen
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    trimesh.repair.fix_winding(m)  # TetGen needs consistent winding; a copy is repaired
    errors = []
    for n in sizes:
        surf = m if n == len(v) else decimate(m, n)
        which = "the surface" if n == len(v) else f"decimated to {n} vertices"
        try:
            nodes, tets, *_ = tetgen.TetGen(surf.vertices, surf.faces).tetrahedralize(
                quality=True, nobisect=True, minratio=ratio)
        except RuntimeError as e:
            errors.append(f"{which}: {' '.join(str(e).split())}")
            continue
        if len(tets):
            return np.asarray(nodes, np.float64), np.asarray(tets, np.int64), n
        errors.append(f"{which}: no tetrahedra")
    raise RuntimeError("; ".join(errors))


def _tetgen_exact(v: np.ndarray, f: np.ndarray, min_ratio: float, max_volume_mm3: float):
    import tetgen
    import trimesh

    m = trimesh.Trimesh(v, f, process=False)
    trimesh.repair.fix_winding(m)
    nodes, tets, *_ = tetgen.TetGen(m.vertices, m.faces).tetrahedralize(
        quality=True, nobisect=True, minratio=min_ratio, fixedvolume=True, maxvolume=max_volume_mm3)
    return np.asarray(nodes, np.float64), np.asarray(tets, np.int64)


# ---------------------------------------------------------------- checks

def _clean_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
        raise VolumeError(f"a surface needs (V, 3) vertices and (F, 3) faces, got {v.shape} and {f.shape}")
    if f.min() < 0 or f.max() >= len(v) or not np.isfinite(v).all():
        raise VolumeError("face indices out of range, or vertices not finite")
    return v, f


def _mean_edge(v: np.ndarray, f: np.ndarray) -> float:
    """The mean length of the surface's distinct edges, mm."""
    e = np.unique(np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    if not (length > 0).any():
        raise VolumeError("every face is degenerate")
    return float(length.mean())


def _checked(nodes: np.ndarray, tets: np.ndarray, keep_first: int = 0):
    """TetGen's answer checked and cleaned: ((nodes, tets), notes). Tets of no volume go and
    the rest are oriented positively. With ``keep_first`` (the outputs' mesh, whose first nodes
    must stay as they are) that is all; otherwise only the largest body (tets joined through
    faces) stays, its nodes renumbered: an elastic body apart from the rest would float free."""
    nodes = np.asarray(nodes, np.float64)
    tets = np.asarray(tets, np.int64)
    if nodes.ndim != 2 or nodes.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4 or not len(tets):
        raise VolumeError("TetGen's answer has no tetrahedra")
    if not np.isfinite(nodes).all() or tets.min() < 0 or tets.max() >= len(nodes):
        raise VolumeError("TetGen's answer is malformed (non-finite nodes or indices out of range)")
    tets, vol = _oriented(nodes, tets)
    scale = float(np.ptp(nodes, 0).max())
    good = vol > 1e-9 * scale**3
    if not good.any():
        raise VolumeError("TetGen's tetrahedra have no volume")
    if keep_first:  # the outputs' mesh only interpolates Δ: a separate body does no harm there
        return (nodes, tets[good]), ()
    tets, notes = _largest_body(tets[good], vol[good])
    used = np.unique(tets)
    renum = -np.ones(len(nodes), np.int64)
    renum[used] = np.arange(len(used))
    return (nodes[used], renum[tets]), notes


def _oriented(nodes: np.ndarray, tets: np.ndarray):
    e = nodes[tets[:, 1:]] - nodes[tets[:, :1]]
    det = np.linalg.det(e)
    tets = tets.copy()
    flip = det < 0
    tets[flip, 1], tets[flip, 2] = tets[flip, 2], tets[flip, 1].copy()
    return tets, np.abs(det) / 6.0


def _largest_body(tets: np.ndarray, vol: np.ndarray):
    """The tets of the largest body joined through shared faces, and a note on what went."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    faces = np.sort(tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
    _, inv = np.unique(faces, axis=0, return_inverse=True)
    owner = np.repeat(np.arange(len(tets)), 4)
    g = sp.csr_matrix((np.ones(len(owner)), (owner, inv.ravel())), shape=(len(tets), inv.max() + 1))
    count, label = connected_components(g @ g.T, directed=False)
    if count == 1:
        return tets, ()
    body_vol = np.bincount(label, weights=vol)
    main = int(np.argmax(body_vol))
    left = body_vol.sum() - body_vol[main]
    note = (f"the preop volume has {count} separate bodies; the largest ({body_vol[main] / 1e3:.0f} mL) is "
            f"modelled, and {count - 1} others ({left / 1e3:.1f} mL) move with the nearest part of it")
    return tets[label == main], (note,)


# ---------------------------------------------------------------- the lattice

def lattice_mesh(vertices: np.ndarray, faces: np.ndarray, spacing: float | None = None,
                 n_nodes: int | None = None) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """A lattice of tetrahedra filling a surface's inside (module doc), robust to any surface.

    vertices: (V, 3) mm; faces: (F, 3). Give ``spacing`` (mm, the cube's edge) or
    ``n_nodes`` (about how many nodes; the spacing is found in a few tries). Returns nodes
    (n, 3) mm, tets (T, 4) int64 and notes.
    """
    v, f = _clean_arrays(vertices, faces)
    used = np.unique(f)
    lo, hi = v[used].min(0), v[used].max(0)
    if spacing is None:
        size = float(np.prod(np.maximum(hi - lo, 1e-6)))
        spacing = (0.5 * size / max(n_nodes, 8)) ** (1 / 3)
        for _ in range(3):  # nodes ~ h^-3: a few proportional corrections
            cells, origin, notes = _occupied_cells(v, f, spacing)
            n = _corner_count(cells)
            if abs(n / n_nodes - 1) < 0.15:
                break
            spacing *= (n / n_nodes) ** (1 / 3)
        else:  # the last correction is not built yet
            cells, origin, notes = _occupied_cells(v, f, spacing)
    else:
        cells, origin, notes = _occupied_cells(v, f, spacing)
    nodes, tets = _kuhn_tets(cells, origin, spacing)
    return nodes, tets, notes


def _occupied_cells(v: np.ndarray, f: np.ndarray, h: float):
    """(occupied cells (X, Y, Z) bool, the grid's origin (3,) mm, notes) at cell size h mm."""
    from scipy import ndimage

    used = np.unique(f)
    pad = 4  # room for the closing below and a free border for the outside's flood
    origin = v[used].min(0) - pad * h
    shape = np.ceil((v[used].max(0) - origin) / h).astype(int) + pad + 1
    if np.prod(shape.astype(float)) > 5e7:
        raise VolumeError(f"a lattice of {h:.3g} mm cells over this surface would be too large")
    shell = np.zeros(shape, bool)
    try:
        surface = dense_surface_points(v, f, 0.5 * h)
    except ValueError:
        raise VolumeError(f"the surface is too large for a lattice of {h:.3g} mm cells") from None
    idx = np.floor((surface - origin) / h).astype(int)
    shell[tuple(np.clip(idx, 0, shape - 1).T)] = True
    notes: tuple[str, ...] = ()
    cells = shell | _not_reached(shell)
    if not _closed(f):
        # an open surface: its holes closed (up to a few cells wide) before the outside floods in
        for k in (1, 2):
            closed = ndimage.binary_closing(shell, iterations=k) | shell
            inside = _not_reached(closed)
            if inside.any():
                break
        cells = closed | inside
        if not inside.any():
            notes = ("the preop surface is open and encloses nothing the lattice could close; its volume model is "
                     "the shell the surface passes through",)
    label, count = ndimage.label(cells)  # joined through faces
    if count > 1:
        sizes = np.bincount(label.ravel())[1:]
        main = 1 + int(np.argmax(sizes))
        notes += (f"the preop volume has {count} separate bodies; the largest ({sizes[main - 1]} of {sizes.sum()} "
                  f"cells) is modelled, the others move with the nearest part of it",)
        cells = label == main
    return cells, origin, notes


def _not_reached(shell: np.ndarray) -> np.ndarray:
    """Free cells that the outside (the grid's border) cannot reach through free cells."""
    from scipy import ndimage

    label, _ = ndimage.label(~shell)
    border = np.unique(np.concatenate([label[[0, -1]].ravel(), label[:, [0, -1]].ravel(),
                                       label[:, :, [0, -1]].ravel()]))
    return ~shell & ~np.isin(label, border)


def _closed(f: np.ndarray) -> bool:
    """Every edge shared by an even number of faces (a closed surface, soups and folds aside)."""
    e = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool((counts % 2 == 0).all())


def _corner_count(cells: np.ndarray) -> int:
    c = np.zeros(np.array(cells.shape) + 1, bool)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                c[dx:dx + cells.shape[0], dy:dy + cells.shape[1], dz:dz + cells.shape[2]] |= cells
    return int(c.sum())


def _kuhn_tets(cells: np.ndarray, origin: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Six tets per occupied cell, nodes numbered over the used corners."""
    ijk = np.argwhere(cells)  # (C, 3)
    if not len(ijk):
        raise VolumeError("the surface encloses no lattice cell")
    corner = ijk[:, None, None, :] + _KUHN[None]  # (C, 6, 4, 3)
    dims = np.array(cells.shape) + 1
    flat = np.ravel_multi_index(corner.reshape(-1, 3).T, dims)
    used, inv = np.unique(flat, return_inverse=True)
    nodes = origin + h * np.stack(np.unravel_index(used, dims), 1).astype(np.float64)
    tets = inv.reshape(-1, 4).astype(np.int64)
    tets, _ = _oriented(nodes, tets)
    return nodes, tets
