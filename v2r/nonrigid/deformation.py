"""The registration's deformation inside the liver: one implementation for ``v2r warp``, the
exported volume mesh and the evaluation of subsurface targets.

A registration maps a preop point x (preop frame, mm) to the world (view0's camera frame,
mm) as ``x_world = s R (x + Δ(x)) + t``: Δ the deformation, in the preop frame, then the
similarity (s, R, t) of ``result.json``'s ``transform``. :class:`VolumeDeformation` holds Δ
on a tetrahedral mesh of the preop volume whose nodes include every preop surface vertex:

- **inside** the volume Δ is the P1 (barycentric) interpolation of the node values in the
  tetrahedron that holds the point;
- **on or outside** the surface Δ is that of the nearest surface point (barycentric on
  its triangle). The boundary triangles of the mesh are the preop triangles (TetGen with
  ``-Y``: no Steiner points on the surface), so both rules agree on the surface and Δ is
  continuous across it; a point outside moves with the surface beneath it. How many
  points lie outside, and how far, is reported (:meth:`Warped.warning`).

The node values come from the fit's own ``displacement_at(points (N, 3) preop mm) -> (N, 3)
Δ mm`` (:meth:`v2r.tto.problem.Problem.displacement_at` for TTO, the network's field for the amortized
modes, CPD's kernel interpolant; zero for the rigid pipeline), so a preop vertex is mapped
exactly as ``warped.ply`` maps it.

``deformation.npz`` (format ``v2r-deformation/1``; every length in mm, preop frame unless
named world): ``nodes`` (n, 3) float64, the first V being the preop vertices in order;
``tets`` (T, 4) int64 node indices; ``displacement`` (n, 3) float64 Δ at the nodes;
``faces`` (F, 3) int64, the preop triangles (indices into the first V nodes); ``scale``,
``rotation`` (3, 3), ``translation`` (3,) mm: the similarity preop -> world. Optional (files
written since the distance-to-data map, :mod:`v2r.geometry.confidence`; a file without them is read as
before): ``distance_to_data_mm`` (n,) and ``uncertainty_mm`` (n,) float64 at the nodes, mm,
the distance measured in the world frame at the nodes' registered positions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.confidence import NAMES as CONFIDENCE_NAMES
from ..geometry.confidence import Confidence
from ..errors import InputError
from ..geometry.transform import Similarity, checked_similarity

FORMAT = "v2r-deformation/1"
# Points farther than this outside the preop surface are counted in the warning (mm); closer
# ones are on the surface for any practical purpose (mesh files round to ~1e-3 mm).
OUTSIDE_WARN_MM = 0.01

DisplacementAt = Callable[[np.ndarray], np.ndarray]


class Warped(NamedTuple):
    """What :meth:`VolumeDeformation.warp` returns.

    points: (N, 3) world mm. displacement: (N, 3) Δ, preop frame, mm. outside_mm: (N,)
    distance outside the preop surface, mm (0 inside or on it). confidence: the nodes'
    distance to data and uncertainty carried to the points by the same rule as Δ
    (:class:`v2r.geometry.confidence.Confidence`), or None for a deformation written without them.
    """

    points: np.ndarray
    displacement: np.ndarray
    outside_mm: np.ndarray
    confidence: Confidence | None = None

    def warning(self) -> str | None:
        """One line when some points lie outside the preop volume, else None."""
        out = self.outside_mm[self.outside_mm > OUTSIDE_WARN_MM]
        if not len(out):
            return None
        return (f"{len(out)} of {len(self.outside_mm)} points lie outside the preop volume (by up to "
                f"{out.max():.2f} mm, median {np.median(out):.2f} mm); they move with the nearest surface point")


@dataclass(frozen=True, eq=False)
class VolumeDeformation:
    """Δ on a tetrahedral mesh of the preop volume, and the similarity after it.

    nodes: (n, 3) float64 preop mm, the first V the preop vertices. tets: (T, 4) int64.
    displacement: (n, 3) float64 Δ at the nodes, preop frame, mm. faces: (F, 3) int64 preop
    triangles. transform: the similarity preop -> world. confidence: the distance to data and
    uncertainty at the nodes (:meth:`with_confidence`), or None.
    """

    nodes: np.ndarray
    tets: np.ndarray
    displacement: np.ndarray
    faces: np.ndarray
    transform: Similarity
    confidence: Confidence | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_surface(self) -> int:
        return int(self.faces.max()) + 1

    # ------------------------------------------------------------ building

    @classmethod
    def build(cls, vertices: np.ndarray, faces: np.ndarray, transform: Similarity,
              displacement_at: DisplacementAt | None = None) -> "VolumeDeformation":
        """The deformation of a fit: vertices (V, 3) / faces (F, 3) of the preop surface, mm;
        ``displacement_at`` the fit's Δ (None: a rigid registration, Δ = 0)."""
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        nodes, tets = volume_mesh(v, f)
        disp = np.zeros_like(nodes) if displacement_at is None else np.asarray(displacement_at(nodes), np.float64)
        if disp.shape != nodes.shape or not np.isfinite(disp).all():
            raise ValueError(f"displacement_at returned {disp.shape} (finite: {np.isfinite(disp).all()}), "
                             f"expected finite {nodes.shape}")
        return cls(nodes, tets, disp, f, transform)

    def world_nodes(self) -> np.ndarray:
        """(n, 3) the nodes' registered positions ``s R (x + Δ) + t``, world mm."""
        return self.transform.apply(self.nodes + self.displacement)

    def with_confidence(self, confidence: Confidence) -> "VolumeDeformation":
        """The same deformation with the nodes' distance to data and uncertainty ((n,) each)."""
        if confidence.distance_mm.shape != (len(self.nodes),):
            raise ValueError(f"confidence of {confidence.distance_mm.shape} for {len(self.nodes)} nodes")
        return VolumeDeformation(self.nodes, self.tets, self.displacement, self.faces, self.transform, confidence)

    # ------------------------------------------------------------ evaluation

    def displacement_at(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Δ at preop points (N, 3) mm -> (Δ (N, 3) mm, outside distance (N,) mm)."""
        where = self._where(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return self._values(where, self.displacement), where.outside_mm

    def warp(self, points: np.ndarray) -> Warped:
        """Preop points (N, 3) mm -> :class:`Warped` (world points, Δ, how far outside, the
        confidence maps there when the deformation has them)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        where = self._where(p)
        d = self._values(where, self.displacement)
        conf = None
        if self.confidence is not None:
            c = self._values(where, np.stack(self.confidence, 1))
            conf = Confidence(c[:, 0], c[:, 1])
        return Warped(self.transform.apply(p + d), d, where.outside_mm, conf)

    def at_nodes(self, index) -> Warped:
        """:meth:`warp` of nodes themselves, read off the nodes' values without locating them:
        ``index`` (an int array or slice) into ``nodes``; ``slice(0, V)`` is the preop surface's
        vertices. Outside distances are 0 (a node lies in the volume or on its surface)."""
        p, d = self.nodes[index], self.displacement[index]
        conf = self.confidence.take(index) if self.confidence is not None else None
        return Warped(self.transform.apply(p + d), d, np.zeros(len(p)), conf)

    def _where(self, p: np.ndarray) -> "_Where":
        """Where each preop point (N, 3) mm takes its values from (the module doc's rules)."""
        surf = self._surface()
        dist, closest, tri, inside = surf.query(p)
        tol = 1e-6 * surf.diagonal
        on_or_out = (dist <= tol) | ~inside
        rest = np.nonzero(~on_or_out)[0]
        tet_idx, bary = self._locator().locate(p[rest]) if len(rest) else (np.zeros(0, np.int64), np.zeros((0, 4)))
        corners = self.faces[tri[on_or_out]]
        return _Where(on_or_out, corners, _triangle_barycentric(self.nodes[corners], closest[on_or_out]),
                      rest, self.tets[tet_idx], bary, np.where(inside, 0.0, dist))

    @staticmethod
    def _values(where: "_Where", values: np.ndarray) -> np.ndarray:
        """(n, k) node values -> (N, k) at the points of ``where``."""
        out = np.empty((len(where.on_or_out), values.shape[1]))
        if where.on_or_out.any():
            out[where.on_or_out] = np.einsum("nk,nkc->nc", where.tri_weights, values[where.tri_corners])
        if len(where.rest):
            out[where.rest] = np.einsum("nk,nkc->nc", where.tet_weights, values[where.tet_corners])
        return out

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Preop points (N, 3) mm -> world points (N, 3) mm, ``s R (x + Δ(x)) + t``."""
        return self.warp(points).points

    def _surface(self) -> "_Surface":
        if "surface" not in self._cache:
            self._cache["surface"] = _Surface(self.nodes[: self.n_surface], self.faces)
        return self._cache["surface"]

    def _locator(self) -> "_TetLocator":
        if "locator" not in self._cache:
            self._cache["locator"] = _TetLocator(self.nodes, self.tets)
        return self._cache["locator"]

    # ------------------------------------------------------------ files

    def save(self, path: str | Path) -> None:
        """``deformation.npz`` (the module doc gives the convention)."""
        tf = self.transform
        optional = {} if self.confidence is None else self.confidence.arrays()
        with open(path, "wb") as fh:
            np.savez_compressed(fh, format=np.array(FORMAT), nodes=self.nodes, tets=self.tets,
                                displacement=self.displacement, faces=self.faces, scale=np.array(tf.scale),
                                rotation=tf.rotation, translation=tf.translation, **optional)

    @classmethod
    def load(cls, path: str | Path) -> "VolumeDeformation":
        """Read ``deformation.npz``; InputError (one line) when missing or malformed."""
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "missing (a result folder of a v2r version that writes deformation.npz?)")
        try:
            with np.load(path, allow_pickle=False) as d:
                if str(d["format"]) != FORMAT:
                    raise InputError(path, f"format {str(d['format'])!r}, expected {FORMAT!r}")
                a = {k: d[k] for k in ("nodes", "tets", "displacement", "faces", "scale", "rotation", "translation")}
                a |= {k: d[k] for k in CONFIDENCE_NAMES if k in d.files}
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - zip, key and value errors alike
            raise InputError(path, f"not a v2r deformation file ({type(e).__name__}: {e})") from None
        _check_arrays(path, a)
        n = len(a["nodes"])
        for k in ("nodes", "displacement"):
            if not np.isfinite(a[k]).all():
                raise InputError(path, f"{k} holds NaN or inf ({int((~np.isfinite(a[k]).all(1)).sum())} rows)")
        transform = checked_similarity(a["scale"], a["rotation"], a["translation"], path)
        return cls(a["nodes"].astype(np.float64), a["tets"].astype(np.int64), a["displacement"].astype(np.float64),
                   a["faces"].astype(np.int64), transform, _checked_confidence(path, a, n))

    def write_vtu(self, path: str | Path) -> None:
        """The volume mesh as VTK XML unstructured grid (meshio): tetrahedra, points in the preop
        frame (mm), point data ``displacement_mm`` (Δ, preop frame) and its magnitude
        ``displacement_magnitude_mm``. ParaView's "Warp By Vector" on ``displacement_mm``
        gives the deformed liver before the similarity."""
        import meshio

        meshio.write(str(path), meshio.Mesh(self.nodes, [("tetra", self.tets)], point_data={
            "displacement_mm": self.displacement,
            "displacement_magnitude_mm": np.linalg.norm(self.displacement, axis=1),
            **({} if self.confidence is None else self.confidence.arrays())}), file_format="vtu")


def _check_arrays(path: Path, a: dict) -> None:
    """InputError unless the arrays of a ``deformation.npz`` make a volume mesh: real numbers
    for nodes (n, 3) and displacement (n, 3), integer tets (T, 4) and faces (F, 3) that index
    the nodes, none of them empty (a hand-edited or truncated file: no reduction on an empty
    array, no negative index wrapping to another node, no cast dropping a fraction)."""
    nodes = np.asarray(a["nodes"])
    n = len(nodes) if nodes.ndim else 0
    for k, cols, kinds in (("nodes", 3, "iuf"), ("displacement", 3, "iuf"), ("tets", 4, "iu"), ("faces", 3, "iu")):
        arr = np.asarray(a[k])
        if arr.dtype.kind not in kinds:
            raise InputError(path, f"{k} must be {'integer indices' if kinds == 'iu' else 'real numbers'}, "
                                   f"got {arr.dtype}")
        if k == "displacement" and arr.shape != nodes.shape:
            raise InputError(path, f"displacement must have the nodes' shape {nodes.shape}, got {arr.shape}")
        if arr.ndim != 2 or arr.shape[1] != cols or len(arr) == 0:
            raise InputError(path, f"{k} must be a non-empty (N, {cols}) array, got shape {arr.shape}")
        if kinds == "iu" and (arr.min() < 0 or arr.max() >= n):
            raise InputError(path, f"{k} refer to node {int(arr.min() if arr.min() < 0 else arr.max())}, but there "
                                   f"are {n} nodes (indices 0-{n - 1})")


def _checked_confidence(path: Path, a: dict, n: int) -> Confidence | None:
    """The optional maps of a ``deformation.npz`` (module doc): both or neither, (n,) each,
    not NaN and not negative (inf: a node with no data at all); InputError otherwise."""
    present = [k for k in CONFIDENCE_NAMES if k in a]
    if not present:
        return None
    if len(present) != len(CONFIDENCE_NAMES):
        raise InputError(path, f"holds {present[0]} without {[k for k in CONFIDENCE_NAMES if k not in a][0]}")
    for k in CONFIDENCE_NAMES:
        if a[k].shape != (n,) or np.isnan(a[k]).any() or (a[k] < 0).any():
            raise InputError(path, f"{k} must be {n} values, none NaN or negative")
    return Confidence(*(a[k].astype(np.float64) for k in CONFIDENCE_NAMES))


class _Where(NamedTuple):
    """Where N points take their values (:meth:`VolumeDeformation._where`). on_or_out: (N,)
    bool, on or outside the surface: tri_corners (S, 3) node indices of their nearest
    triangles and tri_weights (S, 3) the closest points' barycentrics; rest: (R,) indices of
    the inside points, tet_corners (R, 4) their tetrahedra's nodes, tet_weights (R, 4).
    outside_mm: (N,) distance outside the surface (0 inside)."""

    on_or_out: np.ndarray
    tri_corners: np.ndarray
    tri_weights: np.ndarray
    rest: np.ndarray
    tet_corners: np.ndarray
    tet_weights: np.ndarray
    outside_mm: np.ndarray


def _triangle_barycentric(corners: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) barycentric weights of points (N, 3) on triangles corners (N, 3, 3), clipped to
    the triangle (the points are closest points, so only round-off leaves it)."""
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 0, d00 * d11 - d01 * d01, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out = np.clip(np.stack([1.0 - v - w, v, w], 1), 0.0, None)
    return out / out.sum(1, keepdims=True).clip(1e-300)


class _Surface:
    """Closest points and inside tests on the preop surface (open3d ray casting, float32)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        from ..runtime.open3d_light import open3d_module
        o3d = open3d_module()

        self.diagonal = float(np.linalg.norm(np.ptp(vertices, 0)))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)),
                                 o3d.core.Tensor(faces.astype(np.uint32)))

    def query(self, points: np.ndarray):
        """(distance (N,), closest (N, 3), triangle (N,), inside (N,) bool) for points (N, 3) mm."""
        from ..runtime.open3d_light import open3d_module
        o3d = open3d_module()

        q = o3d.core.Tensor(points.astype(np.float32))
        r = self.scene.compute_closest_points(q)
        closest = r["points"].numpy().astype(np.float64)
        tri = r["primitive_ids"].numpy().astype(np.int64)
        # Majority of three ray parities: robust to a ray grazing an edge.
        inside = self.scene.compute_occupancy(q, nsamples=3).numpy().astype(bool)
        return np.linalg.norm(points - closest, axis=1), closest, tri, inside


class _TetLocator:
    """The tetrahedron holding each point, and its barycentric coordinates."""

    def __init__(self, nodes: np.ndarray, tets: np.ndarray):
        x = nodes[tets]
        self.origin = x[:, 0]
        e = (x[:, 1:] - x[:, :1]).transpose(0, 2, 1)  # columns: edges from corner 0
        det = np.linalg.det(e)
        ok = np.abs(det) > 1e-12 * np.abs(e).max() ** 3
        inv = np.zeros_like(e)
        inv[ok] = np.linalg.inv(e[ok])
        self.inv, self.ok = inv, ok
        self.tree = cKDTree(x.mean(1))
        self.n = len(tets)

    def _bary(self, points: np.ndarray, cand: np.ndarray) -> np.ndarray:
        b123 = np.einsum("mkij,mkj->mki", self.inv[cand], points[:, None, :] - self.origin[cand])
        b = np.concatenate([1.0 - b123.sum(-1, keepdims=True), b123], -1)
        b[~self.ok[cand]] = -np.inf
        return b

    def locate(self, points: np.ndarray, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
        """points (N, 3) mm -> (tet index (N,), barycentric (N, 4)). A point that no tet holds
        (round-off at a face, or a carved fallback mesh) takes the best candidate, its
        barycentrics clipped to the tet."""
        tet = np.zeros(len(points), np.int64)
        bary = np.zeros((len(points), 4))
        for s in range(0, len(points), chunk):
            p = points[s:s + chunk]
            todo = np.arange(len(p))
            for k in (16, 64, 256):
                kk = min(k, self.n)
                _, cand = self.tree.query(p[todo], k=kk)
                cand = cand.reshape(len(todo), kk)
                b = self._bary(p[todo], cand)
                best = b.min(-1).argmax(1)
                bb = b[np.arange(len(todo)), best]
                tet[s + todo] = cand[np.arange(len(todo)), best]
                bary[s + todo] = bb
                todo = todo[bb.min(1) < -1e-9]
                if not len(todo) or kk == self.n:
                    break
        bary = np.clip(bary, 0.0, None)
        return tet, bary / bary.sum(1, keepdims=True)


# ---------------------------------------------------------------- the volume mesh


# TetGen's bounds of the volume mesh: radius-edge ratio, and volume in h³ (h the mean edge)
MIN_RATIO = 1.5
MAX_VOLUME = 1.0


def volume_mesh(vertices: np.ndarray, faces: np.ndarray, min_ratio: float = MIN_RATIO,
                max_volume: float = MAX_VOLUME) -> tuple[np.ndarray, np.ndarray]:
    """A tetrahedral mesh of the volume inside a closed surface whose nodes start with its vertices.

    vertices: (V, 3) mm; faces: (F, 3). Returns nodes (n, 3) mm (``nodes[:V] == vertices``)
    and tets (T, 4) int64. TetGen with ``-Y`` (the surface kept as it is, no Steiner points
    on it), a radius-edge bound ``min_ratio`` and a volume bound of ``max_volume`` h³ (h the
    mean surface edge), so interior nodes are about two edges apart: on the shipped liver
    (4002 vertices) 7.4 k nodes, 34 k tets, ~1 s, and P1 reproduces a fitted SIREN inside
    within 0.1 mm on average (docs/outputs.md). TetGen runs in a forked child; a surface it
    refuses (self-intersections), aborts on or cannot keep exact gets a lattice of
    tetrahedra inside the surface after the V vertices, which its tets do not use
    (:func:`v2r.geometry.volume.exact_mesh`); the surface vertices stay exact either way
    (:class:`VolumeDeformation` maps surface points through the triangles). Through the
    patient cache (:mod:`v2r.io.cache`, kind ``volume-mesh``).
    """
    from ..io.cache import fetch

    v, f, key = _volume_key(vertices, faces, min_ratio, max_volume)
    return fetch(VOLUME_MESH, key, lambda: _build_volume_mesh(v, f, min_ratio, max_volume))


def _volume_key(vertices, faces, min_ratio: float, max_volume: float):
    """(vertices float64, faces int64, the patient-cache key parts of their volume mesh)."""
    from ..geometry.volume import INSIDE_VERTICES, filled_from_coarse

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if filled_from_coarse(len(v)):  # its own entry
        return v, f, (v, f, float(min_ratio), float(max_volume), f"coarse inside, {INSIDE_VERTICES}")
    return v, f, (v, f, float(min_ratio), float(max_volume))


def volume_mesh_ahead(vertices: np.ndarray, faces: np.ndarray):
    """:func:`volume_mesh` (default bounds) started in a forked child (:mod:`v2r.runtime.ahead`) when
    neither memory nor the patient cache holds it and a second core is free, so that TetGen
    (~0.6 s on the shipped liver) runs beside the work before :meth:`VolumeDeformation.build`
    (the outputs' metrics); None otherwise. Call its ``result()`` inside the
    :func:`v2r.io.cache.recording` block of the build: the mesh then comes from memory, and the
    record says what the child did."""
    from ..runtime import ahead
    from ..io import cache
    from ..runtime.threads import free_cores

    v, f, key = _volume_key(vertices, faces, MIN_RATIO, MAX_VOLUME)
    if cache.held(VOLUME_MESH, key) or free_cores() < 2:
        return None
    return ahead.start(volume_mesh, v, f)


def _build_volume_mesh(v: np.ndarray, f: np.ndarray, min_ratio: float, max_volume: float):
    from ..geometry.volume import exact_mesh

    mesh = exact_mesh(v, f, min_ratio, max_volume)
    return mesh.nodes, mesh.tets


def _volume_mesh_kind():
    from ..io.cache import Kind

    return Kind("volume-mesh", 2, lambda m: {"nodes": m[0], "tets": m[1]},  # 2: the lattice fallback
                lambda d: (np.asarray(d["nodes"], np.float64), np.asarray(d["tets"], np.int64)))


VOLUME_MESH = _volume_mesh_kind()


# ---------------------------------------------------------------- Δ of the fits
