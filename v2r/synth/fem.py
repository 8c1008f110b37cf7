"""Biomechanical synthetic deformations (``v2r synth --deform fem``).

An instrument pressing or lifting one or two surface patches, optionally the
pneumoperitoneum pressing on the anterior surface, and the posterior side held in place
(bare area, vessels, ligaments), solved as a linear-elastic problem with scikit-fem.

Deliberately independent of the registration prior (:mod:`v2r.nonrigid.elastic`, which this module
does not import), so a benchmark does not grade the method by its own model: another
volume mesh (a Delaunay tetrahedralisation of the surface vertices and a jittered
interior lattice, carved by inside tests; finer, with the surface vertices as nodes and no
TetGen, so self-intersecting surfaces work too), a material drawn per case, and boundary
conditions the prior never sees.

Lengths in mm, moduli and pressures in kPa (= mN/mm²), forces in N. Linear elasticity is
linear in its loads, so the field rescaled to the drawn amplitude is the exact solution
for the loads rescaled by the same factor; those equivalent loads are what ``meta`` reports.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.spatial import Delaunay, cKDTree

from ..geometry.mesh import outward_vertex_normals, referenced_vertices
from ..geometry.transform import without_rigid_motion


@dataclass(frozen=True)
class FemSettings:
    """How :func:`fem_deformation` draws the loads. Ranges (low, high) are drawn uniformly.

    spacing: interior lattice spacing as a fraction of the liver's bounding-box diagonal.
    young_kpa / poisson: the material, one draw per case.
    patches: number of instrument patches; patch_radius: a fraction of the diagonal.
    fixed_fraction: the most posterior fraction of the vertices held in place (the bare
      area and the vessels: the liver rests and hangs on its posterior side).
    pull_probability: an instrument lifts (else presses); tilt_deg: how far an
      instrument's direction leans off the patch normal.
    pressure_probability: chance of a pneumoperitoneum-like pressure on the anterior
      surface. Each load's response is normalised to a unit maximum, then weighted by a
      share drawn in [0.5, 1] for an instrument and in ``pressure_share`` for the pressure.
    """

    spacing: float = 0.03
    young_kpa: tuple[float, float] = (2.0, 8.0)
    poisson: tuple[float, float] = (0.40, 0.49)
    patches: tuple[int, int] = (1, 2)
    patch_radius: tuple[float, float] = (0.10, 0.16)
    fixed_fraction: tuple[float, float] = (0.10, 0.25)
    pull_probability: float = 0.4
    tilt_deg: float = 30.0
    pressure_probability: float = 0.5
    pressure_share: tuple[float, float] = (0.3, 1.0)
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "spacing": "(0, 0.5]", "young_kpa": "(0, inf)", "poisson": "[0, 0.5)", "patches": "[0, 10]",
        "patch_radius": "(0, 1]", "fixed_fraction": "(0, 1)", "pull_probability": "[0, 1]",
        "tilt_deg": "[0, 90]", "pressure_probability": "[0, 1]", "pressure_share": "[0, inf)"
    }


@dataclass(frozen=True, eq=False)
class FemDeformation:
    """A drawn biomechanical deformation of the preop vertices.

    displacement: (V, 3) mm, rigid part removed, max norm = the amplitude.
    raw: (V, 3) mm, the elastic solution before rigid-part removal, same scale.
    fixed: (V,) bool, vertices held in place (raw is zero there).
    patch: (V,) int, 0 = free, k = on instrument patch k (1-based).
    meta: what was drawn (JSON-ready): the material, the fixed fraction, per patch its kind,
      radius, equivalent force (N) and largest displacement before rigid-part removal (mm),
      the equivalent pressure (kPa, 0 = none) and the volume mesh's size.
    posterior: (3,) unit vector, preop frame: the direction along which the held vertices are
      the most posterior (a case records it as its preop frame, as a CT-space mesh would).
    """

    displacement: np.ndarray
    raw: np.ndarray
    fixed: np.ndarray
    patch: np.ndarray
    meta: dict
    target_displacement: np.ndarray | None = None
    posterior: np.ndarray | None = None


# ---------------------------------------------------------------- the volume mesh

@dataclass(frozen=True, eq=False)
class _Volume:
    nodes: np.ndarray  # (n, 3) mm; the first V are the surface vertices
    tets: np.ndarray  # (T, 4)
    vertex_node: np.ndarray  # (V,) the node of each vertex, or -1 (carved away: see vertex_from)
    vertex_from: tuple  # (idx (V, k), w (V, k)) inverse-distance weights over nodes in tets
    in_tets: np.ndarray  # (n,) bool: the node belongs to a tet (has stiffness)
    k_mu: sp.csr_matrix  # ∫ 2 ε(u):ε(v), skfem DOF order
    k_lam: sp.csr_matrix  # ∫ div u div v
    mesh: object  # skfem.MeshTet
    basis: object  # skfem.Basis (vector P1)


_CACHE: OrderedDict[str, _Volume] = OrderedDict()


def _inside(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) bool: points inside the closed surface (majority of 3 rays, open3d)."""
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    occ = scene.compute_occupancy(o3d.core.Tensor(points.astype(np.float32)), nsamples=3)
    return occ.numpy().astype(bool)


def _surface_distance(vertices, faces, points) -> np.ndarray:
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


def volume_mesh(vertices: np.ndarray, faces: np.ndarray, spacing: float = FemSettings.spacing):
    """Delaunay tetrahedralisation of the surface vertices plus an interior lattice.

    vertices: (V, 3) mm; faces: (F, 3); spacing: lattice step / bounding-box diagonal.
    Returns nodes (n, 3) mm (the first V are the vertices), tets (T, 4), and vertex_node (V,)
    (-1 for a vertex no kept tet uses). Tets whose centroid lies outside the surface are
    carved away; only the largest connected piece is kept. Self-intersecting surfaces are
    fine (inside = majority of ray parities), which TetGen refuses.
    """
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    used = np.unique(f)  # far unreferenced vertices neither size the lattice nor take part
    lo, hi = v[used].min(0), v[used].max(0)
    h = spacing * float(np.linalg.norm(hi - lo))
    axes = [np.arange(a + 0.5 * h, b, h) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    # A fixed jitter keeps Delaunay away from the lattice's co-spherical degeneracy; it is
    # a property of the mesh, not of a case, so it does not take the case's generator.
    grid = grid + np.random.default_rng(0).uniform(-0.15 * h, 0.15 * h, grid.shape)
    grid = grid[_inside(v, f, grid)]
    grid = grid[_surface_distance(v, f, grid) > 0.5 * h]  # no slivers against the surface
    pts = np.concatenate([v, grid])
    keep_pts = np.concatenate([np.isin(np.arange(len(v)), used), np.ones(len(grid), bool)])
    tets = np.nonzero(keep_pts)[0][Delaunay(pts[keep_pts]).simplices].astype(np.int64)
    tets = tets[_inside(v, f, pts[tets].mean(1))]
    # Flat tets across the surface (four nearly coplanar vertices) carry no volume.
    e = pts[tets[:, 1:]] - pts[tets[:, :1]]
    vol = np.abs(np.linalg.det(e)) / 6.0
    tets = tets[vol > 1e-3 * h**3]
    n = len(pts)
    rows = np.repeat(tets, 4, axis=1).ravel()
    cols = np.tile(tets, (1, 4)).ravel()
    _, label = connected_components(sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n)), directed=False)
    in_tet = np.zeros(n, bool)
    in_tet[tets.ravel()] = True
    if not in_tet.any():
        raise ValueError("the surface encloses no volume for the FEM mesh")
    main = np.bincount(label[in_tet]).argmax()
    tets = tets[label[tets[:, 0]] == main]
    keep = np.zeros(n, bool)
    keep[tets.ravel()] = True
    # Renumber so unused lattice points go; the surface vertices keep their indices.
    keep[: len(v)] = True
    new = -np.ones(n, np.int64)
    new[keep] = np.arange(keep.sum())
    nodes, tets = pts[keep], new[tets]
    in_tets = np.zeros(len(nodes), bool)
    in_tets[tets.ravel()] = True
    vertex_node = np.where(in_tets[: len(v)], np.arange(len(v)), -1)
    return nodes, tets, vertex_node


def _volume(vertices, faces, spacing) -> _Volume:
    import skfem
    from skfem.helpers import ddot, div, sym_grad

    h = hashlib.sha1()
    h.update(np.ascontiguousarray(vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, dtype=np.int64).tobytes())
    h.update(repr(float(spacing)).encode())
    key = h.hexdigest()
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    nodes, tets, vertex_node = volume_mesh(vertices, faces, spacing)
    mesh = skfem.MeshTet(np.ascontiguousarray(nodes.T), np.ascontiguousarray(tets.T))
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()), intorder=1)

    @skfem.BilinearForm
    def shear(u, w, _):
        return 2.0 * ddot(sym_grad(u), sym_grad(w))

    @skfem.BilinearForm
    def bulk(u, w, _):
        return div(u) * div(w)

    k_mu = shear.assemble(basis).tocsr()
    k_lam = bulk.assemble(basis).tocsr()
    # Vertices no kept tet uses take an inverse-distance average of the nearest nodes that are.
    in_tets = np.zeros(len(nodes), bool)
    in_tets[tets.ravel()] = True
    live = np.nonzero(in_tets)[0]
    d, j = cKDTree(nodes[live]).query(np.asarray(vertices, dtype=np.float64), k=4)
    w = 1.0 / np.maximum(d, 1e-9)
    vol = _Volume(nodes, tets, vertex_node, (live[j], w / w.sum(1, keepdims=True)), in_tets, k_mu, k_lam,
                  mesh, basis)
    _CACHE[key] = vol
    while len(_CACHE) > 4:
        _CACHE.popitem(last=False)
    return vol


# ---------------------------------------------------------------- the loads

def _unit(a: np.ndarray) -> np.ndarray:
    return a / max(float(np.linalg.norm(a)), 1e-12)


def _tilted(rng: np.random.Generator, d: np.ndarray, max_deg: float) -> np.ndarray:
    """A unit vector within ``max_deg`` of unit ``d``."""
    perp = _unit(np.cross(d, rng.normal(size=3)))
    ang = np.deg2rad(rng.uniform(0.0, max_deg))
    return np.cos(ang) * d + np.sin(ang) * perp


def _boundary_facets(vol: _Volume) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boundary facet ids (nb,), centroids (nb, 3) mm and outward unit normals (nb, 3)."""
    mesh = vol.mesh
    fb = mesh.boundary_facets()
    tri = mesh.p[:, mesh.facets[:, fb]].transpose(2, 1, 0)  # (nb, 3 corners, 3 coords)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    mid = tri.mean(1)
    inner = mesh.p[:, mesh.t[:, mesh.f2t[0, fb]]].mean(1).T  # centroid of the tet behind
    n *= np.sign(((mid - inner) * n).sum(1))[:, None]
    return fb, mid, n / np.linalg.norm(n, axis=1, keepdims=True)


def _traction_load(vol: _Volume, facets: np.ndarray, centre: np.ndarray, radius: float,
                   direction: np.ndarray) -> np.ndarray:
    """Load vector (skfem DOF order) of 1 N (1000 mN) spread over a disc of the surface with
    the profile (1 − r²/R²)², pointing along ``direction``: a rounded instrument tip."""
    import skfem
    from skfem.helpers import dot

    fb = skfem.FacetBasis(vol.mesh, vol.basis.elem, facets=facets, intorder=3)

    def profile(x):
        r2 = sum((x[i] - centre[i]) ** 2 for i in range(3)) / radius**2
        return np.clip(1.0 - r2, 0.0, None) ** 2

    total = skfem.Functional(lambda w: profile(w.x)).assemble(skfem.FacetBasis(vol.mesh, skfem.ElementTetP1(),
                                                                                facets=facets, intorder=3))

    @skfem.LinearForm
    def tip(v, w):
        return profile(w.x) * dot(np.asarray(direction)[:, None, None] * np.ones_like(w.x[0]), v)

    return tip.assemble(fb) * (1000.0 / max(float(total), 1e-12))


def _pressure_load(vol: _Volume, facets: np.ndarray) -> np.ndarray:
    """Load vector of a uniform 1 kPa (1 mN/mm²) pressure pushing into the given boundary facets."""
    import skfem
    from skfem.helpers import dot

    fb = skfem.FacetBasis(vol.mesh, vol.basis.elem, facets=facets, intorder=1)

    @skfem.LinearForm
    def press(v, w):
        return -dot(w.n, v)

    return press.assemble(fb)


class Patch(NamedTuple):
    """One instrument patch: centre (3,) mm on the surface, radius mm, the patch's outward
    unit normal (3,), the load's unit direction (3,), its share of the response in [0.5, 1]
    and its kind, ``push`` or ``pull``."""

    centre: np.ndarray
    radius: float
    normal: np.ndarray
    direction: np.ndarray
    share: float
    kind: str


class Supports(NamedTuple):
    """What :func:`draw_supports` draws. young_kpa, poisson: the material; anterior: (3,) unit;
    held_fraction: the posterior fraction held; fixed: (V,) bool, the held vertices; patch:
    (V,) int, 0 = free, k = on patch k; patches: the instruments. surface: the vertices some
    face uses (an index array, or ``slice(None)`` when every one is), the only ones that size,
    centre or anchor a deformation; diag: their bounding-box diagonal, mm."""

    young_kpa: float
    poisson: float
    anterior: np.ndarray
    held_fraction: float
    fixed: np.ndarray
    patch: np.ndarray
    patches: list[Patch]
    surface: object
    diag: float


def draw_supports(x: np.ndarray, faces: np.ndarray, rng: np.random.Generator, s: FemSettings) -> Supports:
    """Draw the material, the held posterior side and the instrument patches of the preop
    x (V, 3) mm, faces (F, 3): :class:`Supports`. The linear and the neo-Hookean deformations
    draw them alike; vertices on no face are neither held nor let size the liver."""
    used = referenced_vertices(faces, len(x))
    on = slice(None) if used is None else used
    diag = float(np.linalg.norm(np.ptp(x[on], 0)))
    normals = outward_vertex_normals(x, faces)
    young = float(rng.uniform(*s.young_kpa))
    nu = float(rng.uniform(*s.poisson))
    anterior = _unit(rng.normal(size=3))
    height = (x - x[on].mean(0)) @ anterior
    q_fix = float(rng.uniform(*s.fixed_fraction))
    fixed = height <= np.quantile(height[on], q_fix)
    if used is not None:
        fixed &= np.isin(np.arange(len(x)), used)
    to_fixed = cKDTree(x[fixed]).query(x)[0]

    patch = np.zeros(len(x), np.int64)
    patches: list[Patch] = []
    candidates = (normals @ anterior > 0.3) & (height > 0)
    for k in range(int(rng.integers(s.patches[0], s.patches[1] + 1))):
        r_p = diag * float(rng.uniform(*s.patch_radius))
        clear = candidates & (to_fixed > r_p + 0.05 * diag)
        for c, r_c, *_ in patches:
            clear &= np.linalg.norm(x - c, axis=1) > r_p + r_c
        if not clear.any():
            break
        i = np.nonzero(clear)[0][rng.integers(clear.sum())]
        centre = x[i]
        # The same side of the surface only: a ball across a thin lobe reaches its far face.
        tip = (np.linalg.norm(x - centre, axis=1) < r_p) & (normals @ normals[i] > 0) & (patch == 0)
        pull = bool(rng.random() < s.pull_probability)
        n_patch = _unit(normals[tip].mean(0))
        direction = _tilted(rng, n_patch if pull else -n_patch, s.tilt_deg)
        patch[tip] = k + 1
        patches.append(Patch(centre, r_p, n_patch, direction, float(rng.uniform(0.5, 1.0)), "pull" if pull else "push"))
    return Supports(young, nu, anterior, q_fix, fixed, patch, patches, on, diag)


def fem_deformation(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, amplitude_mm: float,
                    settings: FemSettings = FemSettings(), targets: np.ndarray | None = None) -> FemDeformation:
    """Draw loads and a material, solve linear elasticity, and return the vertex displacement.

    vertices: (V, 3) float64 preop frame, mm; faces: (F, 3). The anterior direction is drawn
    at random; the most posterior vertices are held (Dirichlet, zero), one or two
    instrument patches lie on anterior-facing vertices clear of them, each pressing in or
    lifting out along its normal (tilted). Each load's response is solved once (one
    factorisation) and the responses are mixed with drawn shares; the mix, its rigid part
    removed, is scaled to ``amplitude_mm``. Deterministic for a generator state.
    targets: (T, 3) points inside the volume, preop mm: the volume solution is interpolated
    there (P1 in the tetrahedra) and returned, rigid part and scale treated as the
    vertices', as ``target_displacement``.
    """
    import scipy.sparse.linalg as sla

    s = settings
    x = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    vol = _volume(x, f, s.spacing)
    fb, fmid, fnormal = _boundary_facets(vol)
    nodal = np.asarray(vol.basis.nodal_dofs)  # (3, n) skfem DOF of (component, node)

    young, nu, anterior, q_fix, fixed, patch, patches, on, _ = draw_supports(x, f, rng, s)
    pressure_share = float(rng.uniform(*s.pressure_share)) if rng.random() < s.pressure_probability else 0.0

    # Loads, one response each: instruments as 1 N tractions, the pneumoperitoneum as 1 kPa.
    loads, shares = [], []
    for centre, r_p, n_patch, direction, share, _ in patches:
        near = (np.linalg.norm(fmid - centre, axis=1) < r_p) & (fnormal @ n_patch > 0)
        loads.append(_traction_load(vol, fb[near], centre, r_p, direction))
        shares.append(share)
    front = (fnormal @ anterior > 0.5) & ((fmid - x[on].mean(0)) @ anterior > 0)
    if not loads:  # no room for an instrument: the pressure alone deforms the liver
        pressure_share = max(pressure_share, 1.0)
    if pressure_share > 0 and front.any():
        loads.append(_pressure_load(vol, fb[front]))
        shares.append(pressure_share)
    if not loads:
        raise ValueError("no surface left to load: the posterior fixed region covers the liver")

    lam = young * nu / ((1 + nu) * (1 - 2 * nu))
    mu = young / (2 * (1 + nu))
    k = (mu * vol.k_mu + lam * vol.k_lam).tocsr()
    held_nodes = vol.vertex_node[fixed]
    held = np.zeros(len(vol.nodes), bool)
    held[held_nodes[held_nodes >= 0]] = True
    held[~vol.in_tets] = True  # no stiffness: filled in from neighbours below
    free = np.setdiff1d(np.arange(k.shape[0]), nodal[:, held].ravel())
    # SPD system: symmetric-mode SuperLU on a minimum-degree order of A + Aᵀ fills in least.
    lu = sla.splu(k[free][:, free].tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
    responses, at_targets = [], []
    for load in loads:
        u = np.zeros(k.shape[0])
        u[free] = lu.solve(load[free])
        responses.append(_at_vertices(vol, u[nodal].T))
        if targets is not None:
            at_targets.append(_at_points(vol, u[nodal].T, targets))
    raw = np.zeros_like(x)
    raw_t = None if targets is None else np.zeros_like(targets, dtype=np.float64)
    coef = []
    for j, (r, share) in enumerate(zip(responses, shares)):
        c = share / max(float(np.linalg.norm(r, axis=1).max()), 1e-12)
        raw += c * r
        if targets is not None:
            raw_t += c * at_targets[j]
        coef.append(c)
    if targets is None:
        disp, disp_t = without_rigid_motion(x, raw, fit_on=on), None
    else:
        disp, disp_t = without_rigid_motion(x, raw, np.asarray(targets, dtype=np.float64), raw_t, on)
    scale = amplitude_mm / max(float(np.linalg.norm(disp[on], axis=1).max()), 1e-12)
    # The equivalent physical loads: linear elasticity scales its displacement with them.
    patch_meta = [{"kind": kind, "radius_mm": r_p, "force_n": scale * c,
                   "displacement_mm": float(np.linalg.norm(raw[patch == j + 1], axis=1).max() * scale)}
                  for j, ((_, r_p, _, _, _, kind), c) in enumerate(zip(patches, coef))]
    meta = {"young_kpa": young, "poisson": nu, "fixed_fraction": q_fix, "fixed_vertices": int(fixed.sum()),
            "patches": patch_meta,
            "pressure_kpa": scale * coef[len(patches)] if len(coef) > len(patches) else 0.0,
            "volume_nodes": int(len(vol.nodes)), "volume_tets": int(len(vol.tets))}
    return FemDeformation(disp * scale, raw * scale, fixed, patch, meta,
                          None if disp_t is None else disp_t * scale, -anterior)


def _at_points(vol: _Volume, u_nodes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(T, 3) the P1 interpolation of the nodal field (n, 3) at points inside the tetrahedra
    (barycentric in the containing tet; a point in no tet takes its nearest node's value)."""
    from scipy.spatial import cKDTree as _Tree

    p = np.asarray(points, dtype=np.float64)
    try:
        elem = np.asarray(vol.mesh.element_finder()(*p.T), dtype=np.int64)
    except ValueError:  # skfem raises when a point lies in no element
        elem = np.full(len(p), -1)
    out = u_nodes[_Tree(vol.nodes).query(p)[1]].copy()
    ok = elem >= 0
    if ok.any():
        t = np.asarray(vol.mesh.t)[:, elem[ok]].T  # (k, 4) node indices of skfem's elements
        a = vol.nodes[t]  # (k, 4, 3)
        m = np.transpose(a[:, 1:] - a[:, :1], (0, 2, 1))  # (k, 3, 3)
        lam = np.linalg.solve(m, (p[ok] - a[:, 0])[..., None])[..., 0]
        w = np.concatenate([1 - lam.sum(1, keepdims=True), lam], axis=1)
        out[ok] = (u_nodes[t] * w[..., None]).sum(1)
    return out


def _at_vertices(vol: _Volume, u_nodes: np.ndarray) -> np.ndarray:
    """(V, 3) from (n, 3): the vertex's own node, or its neighbours' average where carved away."""
    idx, w = vol.vertex_from
    interp = (u_nodes[idx] * w[..., None]).sum(1)
    return np.where((vol.vertex_node >= 0)[:, None], u_nodes[np.maximum(vol.vertex_node, 0)], interp)
