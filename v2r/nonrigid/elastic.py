"""The linear-elastic prior: a coarse tetrahedral model of the preop liver and its stiffness.

Registration sees 12-40 % of the liver; this is what carries the seen displacement into
the unseen part. The preop surface is tetrahedralised (TetGen), the P1 linear-elastic
stiffness ``K`` is assembled with scikit-fem, and every preop surface vertex is tied to the
volume mesh by an interpolation matrix ``P`` (surface displacement = ``P @ u_nodes``).

Units. Lengths in mm and Young's modulus in kPa (= mN/mm²), so ``K`` is in mN/mm and the
energy ``½ uᵀ K u`` of a displacement in mm is in mN·mm = µJ. The default modulus, 4 kPa
with ν = 0.45, is a healthy liver's order of magnitude; only ratios of ``K`` to the
constraint weights matter to :func:`extrapolate`, which is why its weights are relative.

DOF order. A displacement at the nodes is an (n, 3) array; flattened node-major, row
``3 i + c`` of ``K`` is component ``c`` of node ``i``.

Rigid modes. Linear elasticity gives translations and infinitesimal rotations zero
energy, so ``energy`` alone never anchors a field: a field with free output biases drifts
rigidly under it. Let a separate rigid stage carry all rigid motion and pass node
displacements through :func:`remove_rigid_modes` before (or while) penalising them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, NamedTuple

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.spatial import cKDTree

from ..runtime.lazy import is_tensor
from ..io.cache import Kind, clear_memory, content_key, fetch, remember, sparse_from_arrays, sparse_to_arrays
from ..geometry.volume import VolumeMesh, coarse_mesh

if TYPE_CHECKING:
    import torch

YOUNG_KPA = 4.0
POISSON = 0.45


@dataclass(frozen=True)
class ElasticSettings:
    """How :func:`elastic_model` builds the volume mesh and its material.

    young_kpa: Young's modulus, kPa (= mN/mm²). poisson: Poisson ratio.
    max_surface_vertices: a surface up to this size is tetrahedralised as it is, its
      vertices becoming nodes (exact surface link, hard constraints possible).
    coarse_vertices: otherwise (or when TetGen refuses the surface, e.g. for
      self-intersections) the surface is first decimated to about this many vertices and
      the preop vertices are linked barycentrically.
    radius_edge_ratio: TetGen's quality bound (``-q``); 2.0 adds few interior nodes.
    """

    young_kpa: float = YOUNG_KPA
    poisson: float = POISSON
    max_surface_vertices: int = 5000
    coarse_vertices: int = 2000
    radius_edge_ratio: float = 2.0

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "young_kpa": "(0, inf)", "poisson": "[0, 0.5)", "max_surface_vertices": "[4, inf)",
        "coarse_vertices": "[4, inf)", "radius_edge_ratio": "(0, inf)"
    }

    def __post_init__(self):
        if not 0.0 <= self.poisson < 0.5:
            raise ValueError(f"poisson must be in [0, 0.5), got {self.poisson}")
        if self.young_kpa <= 0:
            raise ValueError(f"young_kpa must be > 0, got {self.young_kpa}")


# ---------------------------------------------------------------- the model

@dataclass(frozen=True, eq=False)
class ElasticModel:
    """A tetrahedral linear-elastic body tied to a preop surface.

    nodes: (n, 3) float64, preop frame, mm. tets: (T, 4) int64 node indices.
    stiffness: (3n, 3n) scipy CSR, mN/mm, node-major DOFs (see the module doc).
    interp: (V, n) scipy CSR, rows sum to 1: preop vertex displacement = interp @ u_nodes.
    node_volumes: (n,) mm³, a quarter of the volume of the tets around each node
      (lumped mass up to density), the natural weights of :func:`remove_rigid_modes`.
    surface_nodes: (V,) int64, the node each preop vertex coincides with, or -1 where
      the vertex is linked barycentrically (a decimated surface).
    key: content hash of (vertices, faces, settings), the cache key.
    method, notes, why: how the volume mesh was made, the doubts about the geometry it
      shows, and why a lattice serves (:class:`v2r.geometry.volume.VolumeMesh`).
    """

    nodes: np.ndarray
    tets: np.ndarray
    stiffness: sp.csr_matrix
    interp: sp.csr_matrix
    node_volumes: np.ndarray
    surface_nodes: np.ndarray
    settings: ElasticSettings
    key: str
    method: str = "tetgen"
    notes: tuple[str, ...] = ()
    why: str = ""
    _torch: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_vertices(self) -> int:
        return self.interp.shape[0]

    def stiffness_torch(self, dtype: torch.dtype | None = None, device="cpu") -> torch.Tensor:
        """(3n, 3n) ``K`` as a coalesced torch sparse COO tensor (converted once per dtype/device)."""
        return self._cached("K", self.stiffness, dtype, device)

    def interp_torch(self, dtype: torch.dtype | None = None, device="cpu") -> torch.Tensor:
        """(V, n) ``P`` as a coalesced torch sparse COO tensor."""
        return self._cached("P", self.interp, dtype, device)

    def _cached(self, name, mat, dtype, device):
        import torch

        dtype = torch.float64 if dtype is None else dtype
        k = (name, dtype, str(device))
        if k not in self._torch:
            self._torch[k] = _to_torch_sparse(mat, dtype, device)
        return self._torch[k]

    def energy(self, u_nodes: torch.Tensor) -> torch.Tensor:
        """Elastic energy ½ uᵀ K u, µJ; differentiable in ``u_nodes``.

        u_nodes: (n, 3) or (B, n, 3) displacement at the nodes, mm -> () or (B,).
        Zero for translations and infinitesimal rotations (see the module doc). The product
        K u runs in scipy (CSR, float64) and is reused as the gradient (K is symmetric):
        about 40x faster on CPU than torch's sparse mm forward and backward.
        """
        import torch

        u = torch.as_tensor(u_nodes)
        batched = u.dim() == 3
        flat = u.reshape(-1, 3 * self.n_nodes).T if batched else u.reshape(-1, 1)  # (3n, B)
        e = _quadratic_form().apply(flat, self._csr())
        return e if batched else e[0]

    def _csr(self) -> sp.csr_matrix:
        if "csr" not in self._torch:
            self._torch["csr"] = sp.csr_matrix(self.stiffness, dtype=np.float64)
        return self._torch["csr"]

    def surface_displacement(self, u_nodes):
        """Displacement of every preop vertex, (V, 3) or (B, V, 3) mm, from node displacements
        (n, 3) or (B, n, 3) mm. numpy in, numpy out; torch in, torch out (differentiable)."""
        if is_tensor(u_nodes):
            import torch

            p = self.interp_torch(u_nodes.dtype, u_nodes.device)
            if u_nodes.dim() == 2:
                return torch.sparse.mm(p, u_nodes)
            b = u_nodes.shape[0]
            out = torch.sparse.mm(p, u_nodes.permute(1, 0, 2).reshape(self.n_nodes, 3 * b))
            return out.reshape(-1, b, 3).permute(1, 0, 2)
        u = np.asarray(u_nodes, dtype=np.float64)
        return np.asarray(self.interp @ u) if u.ndim == 2 else np.stack([self.interp @ ui for ui in u])


@functools.cache
def _quadratic_form():
    """The autograd function e_b = ½ u_bᵀ K u_b for the columns of u (3n, B), K symmetric
    scipy CSR; grad = K u. Made on first use: the model's numpy users (elastic ICP, the
    patient network) never import torch."""
    import torch

    class QuadraticForm(torch.autograd.Function):
        @staticmethod
        def forward(ctx, u, k):
            un = u.detach().cpu().numpy().astype(np.float64)
            ku = k @ un
            ctx.save_for_backward(torch.from_numpy(ku).to(u.dtype).to(u.device))
            return torch.from_numpy(0.5 * (un * ku).sum(0)).to(u.dtype).to(u.device)

        @staticmethod
        def backward(ctx, grad):
            (ku,) = ctx.saved_tensors
            return ku * grad[None, :], None

    return QuadraticForm


def _to_torch_sparse(mat: sp.spmatrix, dtype, device) -> torch.Tensor:
    import torch

    c = mat.tocoo()
    idx = torch.from_numpy(np.vstack([c.row, c.col]).astype(np.int64))
    t = torch.sparse_coo_tensor(idx, torch.from_numpy(c.data), c.shape, check_invariants=True)
    return t.coalesce().to(dtype=dtype, device=device)


# ---------------------------------------------------------------- building it

def mesh_key(vertices: np.ndarray, faces: np.ndarray, settings: ElasticSettings) -> str:
    """Content hash of a surface and the settings (``ElasticModel.key``)."""
    return content_key(np.ascontiguousarray(vertices, dtype=np.float64),
                       np.ascontiguousarray(faces, dtype=np.int64), settings)


def elastic_model(vertices: np.ndarray, faces: np.ndarray,
                  settings: ElasticSettings = ElasticSettings()) -> ElasticModel:
    """The elastic model of a preop surface, built once per content hash.

    vertices: (V, 3) float64, preop frame, mm; faces: (F, 3) int. Kept in memory and in
    the active patient cache (:mod:`v2r.io.cache`, kind ``elastic``).
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    return fetch(ELASTIC, (v, f, settings), lambda: _build(v, f, settings, mesh_key(v, f, settings)))


def clear_cache() -> None:
    """Forget the in-memory preop items (the on-disk cache is left alone)."""
    clear_memory()


def _build(v: np.ndarray, f: np.ndarray, s: ElasticSettings, key: str) -> ElasticModel:
    mesh = tetrahedralize(v, f, s)
    stiffness, vols = assemble_stiffness(mesh.nodes, mesh.tets, s.young_kpa, s.poisson)
    interp, surface_nodes = surface_link(v, mesh.nodes, mesh.tets)
    return ElasticModel(mesh.nodes, mesh.tets, stiffness, interp, vols, surface_nodes, s, key, mesh.method,
                        mesh.notes, mesh.why)


def _encode(m: ElasticModel) -> dict[str, np.ndarray]:
    s = m.settings
    return {"nodes": m.nodes, "tets": m.tets, "node_volumes": m.node_volumes, "surface_nodes": m.surface_nodes,
            "material": np.array([s.young_kpa, s.poisson, s.radius_edge_ratio]),
            "sizes": np.array([s.max_surface_vertices, s.coarse_vertices]), "key": np.array(m.key),
            "method": np.array(m.method), "notes": np.array(m.notes, dtype=str).reshape(-1), "why": np.array(m.why),
            **sparse_to_arrays("k", m.stiffness), **sparse_to_arrays("p", m.interp)}


def _decode(d: dict[str, np.ndarray]) -> ElasticModel:
    e, nu, ratio = (float(x) for x in d["material"])
    s = ElasticSettings(e, nu, int(d["sizes"][0]), int(d["sizes"][1]), ratio)
    return ElasticModel(d["nodes"], d["tets"], sparse_from_arrays("k", d), sparse_from_arrays("p", d),
                        d["node_volumes"], d["surface_nodes"], s, str(d["key"]), str(d["method"]),
                        tuple(str(n) for n in d["notes"]), str(d["why"]))


ELASTIC = Kind("elastic", 3, _encode, _decode)  # 3: the lattice fallback, method and notes


def tetrahedralize(vertices: np.ndarray, faces: np.ndarray,
                   settings: ElasticSettings = ElasticSettings()) -> VolumeMesh:
    """The elastic model's coarse tetrahedral mesh of the preop volume (:func:`v2r.geometry.volume.coarse_mesh`).

    vertices: (V, 3) mm; faces: (F, 3). A surface of up to ``max_surface_vertices`` is
    kept as it is; a larger one, or one TetGen refuses (self-intersections), is decimated
    to ``coarse_vertices`` first, then to 2, 1/2, 4 and 1/4 times as many; where TetGen
    refuses every one, or aborts, a lattice of tetrahedra of about as many nodes serves.
    Returns the :class:`v2r.geometry.volume.VolumeMesh` (nodes mm, tets, how it was made, notes).
    """
    return coarse_mesh(vertices, faces, settings.coarse_vertices, settings.radius_edge_ratio,
                       settings.max_surface_vertices)


def assemble_stiffness(nodes: np.ndarray, tets: np.ndarray, young_kpa: float = YOUNG_KPA,
                       poisson: float = POISSON) -> tuple[sp.csr_matrix, np.ndarray]:
    """P1 linear-elastic stiffness (scikit-fem) of a tet mesh, and the lumped node volumes.

    nodes: (n, 3) mm; tets: (T, 4). Returns K (3n, 3n) CSR in mN/mm (kPa · mm), node-major
    DOFs, and node_volumes (n,) mm³.
    """
    import skfem
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    mesh = skfem.MeshTet(np.ascontiguousarray(nodes.T), np.ascontiguousarray(tets.T))
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()), intorder=1)
    k = linear_elasticity(*lame_parameters(young_kpa, poisson)).assemble(basis).tocsr()
    # skfem numbers DOFs its own way; reorder to node-major (row 3 i + c = node i, component c).
    order = np.asarray(basis.nodal_dofs).T.reshape(-1)
    k = k[order][:, order].tocsr()
    k = 0.5 * (k + k.T)  # exact symmetry, so energy gradients are K u to round-off
    vol = np.abs(np.linalg.det(nodes[tets[:, 1:]] - nodes[tets[:, :1]])) / 6.0
    nv = np.zeros(len(nodes))
    np.add.at(nv, tets.ravel(), np.repeat(vol / 4.0, 4))
    return k.tocsr(), nv


def node_field(model, u: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Δ anywhere in the preop volume from the model's node displacements: a function of
    points (N, 3) preop mm -> (N, 3) mm, P1 in the model's tets (:func:`surface_link`).
    model: an :class:`ElasticModel` (its ``nodes`` and ``tets``); u: (n, 3) mm. The link of a
    set of points is kept in this process's memory: the outputs ask at the patient's
    volume-mesh nodes, case after case of a batch."""
    def displacement_at(points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        link = remember("surface-link", (p, model.nodes, model.tets),
                        lambda: surface_link(p, model.nodes, model.tets)[0])
        return np.asarray(link @ u)
    return displacement_at


def surface_link(vertices: np.ndarray, nodes: np.ndarray, tets: np.ndarray,
                 k: int = 32) -> tuple[sp.csr_matrix, np.ndarray]:
    """Interpolation from nodes to surface vertices: (V, n) CSR and the coinciding node per vertex.

    A vertex that is a node (within 1e-9 of the mesh's size) takes that node's displacement;
    any other one the barycentric interpolation in the tet that contains it, or, outside
    the volume (a decimated surface), in the nearest of ``k`` candidate tets, extrapolated
    linearly (exact for affine fields) up to 0.1 outside and clipped beyond.
    """
    v = np.asarray(vertices, dtype=np.float64)
    n = len(nodes)
    scale = float(np.linalg.norm(np.ptp(nodes, 0)))
    used = np.zeros(n, bool)
    used[tets.ravel()] = True
    idx_used = np.nonzero(used)[0]
    d, j = cKDTree(nodes[idx_used]).query(v)
    snap = d <= 1e-9 * scale
    surface_nodes = np.where(snap, idx_used[j], -1).astype(np.int64)
    rows = [np.nonzero(snap)[0]]
    cols = [surface_nodes[snap]]
    vals = [np.ones(int(snap.sum()))]
    rest = np.nonzero(~snap)[0]
    if len(rest):
        x = nodes[tets]
        centroids = x.mean(1)
        kk = min(k, len(tets))
        _, cand = cKDTree(centroids).query(v[rest], k=kk)
        cand = cand.reshape(len(rest), kk)
        e = x[:, 1:] - x[:, :1]
        inv = np.linalg.inv(e.transpose(0, 2, 1))  # maps p - x0 to barycentrics 1..3
        p = v[rest][:, None, :] - x[cand, 0]
        b123 = np.einsum("mkij,mkj->mki", inv[cand], p)
        b = np.concatenate([1 - b123.sum(-1, keepdims=True), b123], -1)  # (m, k, 4)
        best = b.min(-1).argmax(1)
        bb = b[np.arange(len(rest)), best]
        far = bb.min(1) < -0.1
        bb[far] = np.clip(bb[far], 0, None)
        bb /= bb.sum(1, keepdims=True)
        rows.append(np.repeat(rest, 4))
        cols.append(tets[cand[np.arange(len(rest)), best]].ravel())
        vals.append(bb.ravel())
    interp = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(len(v), n))
    return interp, surface_nodes


# ---------------------------------------------------------------- rigid modes

def remove_rigid_modes(u_nodes, nodes, weights=None):
    """A displacement with its best-fit translation and infinitesimal rotation projected out.

    u_nodes: (n, 3) or (B, n, 3) mm; nodes: (n, 3) mm, the points u acts on; weights: (n,)
    or None (uniform; ``ElasticModel.node_volumes`` weighs by volume). numpy in, numpy out;
    torch in, torch out (differentiable). The fit is :func:`v2r.nonrigid.field.rigid_part`'s weighted
    least squares of ``u ≈ t + ω × (x − c)``, so it removes exactly any translation plus
    infinitesimal rotation; a finite rotation leaves its second-order part.

    When: on a field whose rigid motion is carried elsewhere (the rigid refinement), before
    or inside ``ElasticModel.energy``. The energy cannot see rigid drift, so nothing else
    holds it; a SIREN with free output biases drifts rigidly under an elastic loss alone.
    """
    import torch

    from .field import remove_rigid_part, rigid_part

    as_numpy = not is_tensor(u_nodes)
    u = torch.from_numpy(np.asarray(u_nodes, dtype=np.float64)) if as_numpy else u_nodes
    x = torch.as_tensor(np.asarray(nodes), dtype=u.dtype, device=u.device)
    w = None if weights is None else torch.as_tensor(np.asarray(weights), dtype=u.dtype, device=u.device)

    def one(ui):
        return remove_rigid_part(ui, x, *rigid_part(ui, x, w))

    out = torch.stack([one(ui) for ui in u]) if u.dim() == 3 else one(u)
    return out.numpy() if as_numpy else out


# ---------------------------------------------------------------- extrapolation

# Every solve adds EPS · k0 · I (k0 = mean diagonal of K): it leaves any mode the data or
# the elasticity determine alone (their stiffness is orders of magnitude above) and gives rigid modes that
# nothing observes (a tangential slide under normal-only data) their least-norm value
# instead of a singular system.
RIDGE = 1e-9


def regularised_stiffness(model: ElasticModel) -> tuple[sp.csr_matrix, float]:
    """(K + RIDGE k0 I, k0): the stiffness every solve factorises, and k0, a typical node's
    own stiffness (the mean of K's diagonal, mN/mm), the unit of the constraints' springs."""
    k = model.stiffness
    k0 = float(k.diagonal().mean())
    return (k + RIDGE * k0 * sp.identity(k.shape[0], format="csr")).tocsr(), k0


def _constraint_rows(model: ElasticModel, vertex_ids: np.ndarray, directions: np.ndarray | None) -> sp.csr_matrix:
    """C with C @ u_flat = the constrained quantities: (3m, 3n) full, (m, 3n) along directions."""
    p = model.interp[vertex_ids]  # (m, n)
    if directions is None:
        return sp.kron(p, sp.identity(3), format="csr")
    d = np.asarray(directions, dtype=np.float64)
    blocks = [sp.diags(d[:, c]) @ p for c in range(3)]  # (m, n) each: n_c P
    return node_major_columns(sp.hstack(blocks, format="csr"), model.n_nodes)


def node_major_columns(c: sp.csr_matrix, n: int) -> sp.csr_matrix:
    """Columns ``comp * n + j`` -> ``3 j + comp`` (component-major to node-major)."""
    coo = c.tocoo()
    comp, j = np.divmod(coo.col, n)
    return sp.csr_matrix((coo.data, (coo.row, 3 * j + comp)), shape=c.shape)


def rigid_rows(model: ElasticModel) -> sp.csr_matrix:
    """G (6, 3n): G @ u_flat = the linearised rigid part of the preop-vertex displacement
    P u (uniform vertex weights): its sum and its moment Σ (x_i − c) × (P u)_i, rows scaled
    to unit norm (the constraint G u = 0 is unchanged; its Schur complement is better
    conditioned)."""
    p = model.interp
    ones = np.asarray(p.sum(0)).ravel()  # (n,) = 1ᵀ P
    r = p @ model.nodes - rigid_centre(model)  # the vertices as the model sees them, centred
    pr = np.asarray(p.T @ r)  # (n, 3): column b = Pᵀ r_b
    g = np.zeros((6, model.n_nodes, 3))
    for comp in range(3):
        g[comp, :, comp] = ones
    # (r × v)_a = r_b v_c − r_c v_b for (a, b, c) cyclic
    for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
        g[3 + a, :, c] = pr[:, b]
        g[3 + a, :, b] = -pr[:, c]
    g = g.reshape(6, -1)
    return sp.csr_matrix(g / np.linalg.norm(g, axis=1, keepdims=True))


def rigid_centre(model: ElasticModel) -> np.ndarray:
    """(3,) mm: the centroid of the preop vertices as the model sees them (P x_nodes), about
    which :func:`rigid_rows` and :func:`rigid_basis` measure rotations."""
    return np.asarray(model.interp @ model.nodes).mean(0)


def rigid_basis(model: ElasticModel) -> np.ndarray:
    """B (3n, 6), node-major: the node displacement ``τ + ω × (x − c)`` of a small rigid
    motion p = (τ mm, ω rad), c = :func:`rigid_centre` (so G B is invertible and a
    displacement splits into B p plus a part with G u = 0)."""
    return rigid_motions(model.nodes, rigid_centre(model))


def rigid_motions(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(3m, 6), point-major: the displacement ``τ + ω × (x − centre)`` of (m, 3) ``points``
    (mm) under a small rigid motion p = (τ mm, ω rad)."""
    r = np.asarray(points, dtype=np.float64) - centre
    b = np.zeros((len(r), 3, 6))
    b[:, :, :3] = np.eye(3)
    # ω × r = −[r]× ω
    b[:, 0, 4], b[:, 0, 5] = r[:, 2], -r[:, 1]
    b[:, 1, 3], b[:, 1, 5] = -r[:, 2], r[:, 0]
    b[:, 2, 3], b[:, 2, 4] = r[:, 1], -r[:, 0]
    return b.reshape(-1, 6)


def _spd_factor(a: sp.spmatrix):
    """SuperLU of a symmetric positive definite matrix: symmetric mode on a minimum-degree
    order of A + Aᵀ, no pivoting (2-3x less fill than the default COLAMD here)."""
    return sp.linalg.splu(a.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                          options={"SymmetricMode": True})


def spd_solver(a: sp.spmatrix, g: sp.spmatrix | None = None):
    """The solver of min ½ xᵀ a x − bᵀ x, a SPD, optionally subject to a few rows g x = d:
    one factorisation, then ``solve(b (N,) or (N, k), d=None)`` for any right-hand sides
    (Schur complement on the factor: r + 1 solves for r rows)."""
    lu = _spd_factor(a)
    if g is None:
        return lambda b, d=None: lu.solve(b)
    ag = lu.solve(np.asarray(g.T.todense()))  # (N, r)
    schur = np.asarray(g @ ag)

    def solve(b: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        x = lu.solve(b)
        r = g @ x if d is None else g @ x - (d if x.ndim == 1 else d[:, None])
        return x - ag @ np.linalg.solve(schur, r)
    return solve


def solve_spd(a: sp.spmatrix, b: np.ndarray, g: sp.spmatrix | None = None, d: np.ndarray | None = None) -> np.ndarray:
    """u of min ½ uᵀ a u − bᵀ u, a SPD, optionally subject to a few rows g u = d
    (:func:`spd_solver` for one right-hand side)."""
    return spd_solver(a, g)(b, d)


def _kkt(a: sp.spmatrix, b: np.ndarray, c: sp.spmatrix, d: np.ndarray) -> np.ndarray:
    """u of min ½ uᵀ a u − bᵀ u subject to c u = d, many rows: the saddle-point system
    [[a, cᵀ], [c, 0]] (indefinite: SuperLU with pivoting)."""
    m = sp.bmat([[a, c.T], [c, None]], format="csc")
    return sp.linalg.spsolve(m, np.concatenate([b, d]))[: a.shape[0]]


def elastic_solve(model: ElasticModel, vertex_ids, values, directions=None, weight=100.0,
                  hard: bool = False, rigid_free: bool = False) -> np.ndarray:
    """Node displacements (n, 3) mm of least elastic energy that meet constraints at vertices.

    vertex_ids: (m,) preop vertex indices. values: (m, 3) mm displacements, or (m,) mm
    along ``directions`` (m, 3) unit vectors. Soft (default): minimise
    ``½ uᵀKu + ½ Σ w_i k0 |C_i u − values_i|²`` with k0 the mean diagonal of K, so
    ``weight`` (scalar or (m,)) is a spring stiffness in units of a typical node's own.
    Hard: the constraints hold exactly; needs distinct vertices that are nodes of the model
    (``surface_nodes >= 0``).

    rigid_free: also require that the displacement of the preop vertices has no
    (linearised) rigid part, the convention of a field whose rigid motion is carried by
    the rigid pose (``v2r synth`` ground truth; TTO with :func:`remove_rigid_modes`).
    Without it, the least-energy body follows the seen patch rigidly, so a local rotation
    of the patch swings the unseen liver with it. Rigid motion nothing constrains (too
    few vertices, or a tangential slide under normal-only data) comes out of least norm.
    """
    ids = np.asarray(vertex_ids, dtype=np.int64).reshape(-1)
    vals = np.asarray(values, dtype=np.float64)
    if directions is None and vals.shape != (len(ids), 3):
        raise ValueError(f"values must be (m, 3) = ({len(ids)}, 3), got {vals.shape}")
    if directions is not None and (vals.shape != (len(ids),) or np.shape(directions) != (len(ids), 3)):
        raise ValueError(f"normal constraints need values (m,) and directions (m, 3), m = {len(ids)}")
    if len(ids) == 0:
        return np.zeros((model.n_nodes, 3))
    rhs = vals.reshape(-1)
    if not hard:
        return soft_solver(model, ids, directions, weight, rigid_free).solve(rhs).reshape(-1, 3)
    kr, k0 = regularised_stiffness(model)
    n3 = kr.shape[0]
    c = _constraint_rows(model, ids, directions)
    g = rigid_rows(model) if rigid_free else None
    if len(np.unique(ids)) != len(ids) or (model.surface_nodes[ids] < 0).any():
        raise ValueError("hard constraints need distinct vertices that are nodes of the model; "
                         "use soft constraints (hard=False) on a decimated model")
    if directions is None:
        # Dirichlet: eliminate the known DOFs, a smaller SPD system.
        fixed = (3 * model.surface_nodes[ids][:, None] + np.arange(3)).reshape(-1)
        free = np.setdiff1d(np.arange(n3), fixed)
        u = np.zeros(n3)
        u[fixed] = rhs
        a = kr[free][:, free].tocsc()
        b = -(kr[free][:, fixed] @ rhs)
        u[free] = solve_spd(a, b) if g is None else solve_spd(a, b, g[:, free], -(g[:, fixed] @ rhs))
    else:
        rows, d = (c, rhs) if g is None else (sp.vstack([c, g]), np.concatenate([rhs, np.zeros(6)]))
        u = _kkt(kr, np.zeros(n3), rows, d)
    return np.asarray(u).reshape(-1, 3)


class SoftSolver(NamedTuple):
    """:func:`elastic_solve`'s soft problem factorised once, for many right-hand sides.

    solve: values (3m,) vertex-major or (m,) along the directions, mm (or (·, k), k at once)
    -> node displacements u_flat (3n,) node-major, mm (or (3n, k)). rows: C (3m or m, 3n),
    the constrained quantities of u_flat. stiffness: (3m or m,) the constraints' springs,
    weight × k0; the force left at the constraints is ``stiffness * (values − rows @ u_flat)``.
    """

    solve: Callable
    rows: sp.csr_matrix
    stiffness: np.ndarray


def soft_solver(model: ElasticModel, vertex_ids, directions=None, weight=100.0, rigid_free: bool = False) -> SoftSolver:
    """The factorised soft problem of :func:`elastic_solve` for vertex_ids (m,) and, for
    normal-only constraints, their directions (m, 3) unit (see there for the rest)."""
    ids = np.asarray(vertex_ids, dtype=np.int64).reshape(-1)
    kr, k0 = regularised_stiffness(model)
    c = _constraint_rows(model, ids, directions)
    w = np.broadcast_to(np.asarray(weight, dtype=np.float64), (len(ids),))
    w_rows = (np.repeat(w, 3) if directions is None else w) * k0
    factor = spd_solver((kr + c.T @ sp.diags(w_rows) @ c).tocsc(), rigid_rows(model) if rigid_free else None)
    d = np.zeros(6) if rigid_free else None

    def solve(values: np.ndarray) -> np.ndarray:
        v = np.asarray(values, dtype=np.float64)
        return factor(c.T @ (w_rows[:, None] * v if v.ndim == 2 else w_rows * v), d)
    return SoftSolver(solve, c, w_rows)


def extrapolate_nodes(model: ElasticModel, vertex_ids, displacements, weight=100.0, hard: bool = False,
                      rigid_free: bool = False) -> np.ndarray:
    """(n, 3) mm: :func:`elastic_solve` with full 3-D displacements (m, 3) mm at the vertices."""
    return elastic_solve(model, vertex_ids, displacements, None, weight, hard, rigid_free)


def extrapolate(model: ElasticModel, vertex_ids, displacements, weight=100.0, hard: bool = False,
                rigid_free: bool = False) -> np.ndarray:
    """The elastic displacement of every preop vertex, (V, 3) mm, from that of some of them.

    vertex_ids: (m,) int; displacements: (m, 3) mm, preop frame. See :func:`elastic_solve`
    for ``weight``, ``hard`` and ``rigid_free``.
    """
    return model.surface_displacement(extrapolate_nodes(model, vertex_ids, displacements, weight, hard, rigid_free))


def extrapolate_normal(model: ElasticModel, vertex_ids, normals, normal_displacements, weight=100.0,
                       hard: bool = False, rigid_free: bool = False) -> np.ndarray:
    """(V, 3) mm from the displacement *along the surface normal* only at some vertices.

    normals: (m, 3) unit, preop frame; normal_displacements: (m,) mm = n · d. The tangential
    components are left to the elastic energy: this is all that surface-distance terms can
    observe (issue 8's normal-only bound).
    """
    nrm = np.asarray(normals, dtype=np.float64)
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    u = elastic_solve(model, vertex_ids, normal_displacements, nrm, weight, hard, rigid_free)
    return model.surface_displacement(u)
