"""Large-deformation synthetic deformations (``v2r synth --deform neohookean``).

The same supports as :mod:`v2r.synth.fem` (the posterior side held, one or two instrument
patches on the anterior side), but the instruments are displacement-driven indenters (a
rounded tip pressed in or lifted out by a drawn depth) and the material is neo-Hookean,
solved at finite strain: the stable neo-Hookean energy (Smith, de Goes and Kim 2018),

    W(F) = μ/2 (tr FᵀF − 3) + λ'/2 (J − α)²,   J = det F,  λ' = λ + μ,  α = 1 + μ/λ',

per linear tetrahedron of the FEM module's volume mesh (its Hessian at rest is linear
elasticity's with Lamé μ, λ; it stays defined where a sliver at the surface inverts, which
the log-J form of the energy is not). At this size of push (tens of mm on
a 200 mm liver) the response is no longer linear in the load: it stiffens, and the elements
turn as they bend, which a linear-elastic prior (:mod:`v2r.nonrigid.elastic`) does not model.
Deliberately independent of the registration's prior, which this module does not import.

The energy is minimised over the free nodes by L-BFGS whose initial inverse Hessian is the
linear-elastic stiffness at rest (exactly the energy's Hessian there, so the first step is
the linear solution), in load steps of the indentation depth, each from the last. Lengths mm,
moduli kPa (the displacement does not depend on the modulus under displacement loads; the
Poisson ratio matters).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.transform import without_rigid_motion
from .fem import FemDeformation, FemSettings, _at_points, _at_vertices, _volume, draw_supports


@dataclass(frozen=True)
class NeoHookeanSettings:
    """How :func:`neo_hookean_deformation` loads and solves.

    supports: the material, held fraction and patches, drawn as the linear FEM draws them
      (its pressure fields are not used: the loads are the indenters alone).
    load_steps: increments of the indentation depth, each solved from the last.
    iterations: L-BFGS iterations per step at most; tolerance: the stop, the free nodes'
    largest residual force below tolerance × μ h² (h the mesh's lattice step), a strain;
    history: the L-BFGS memory, in (step, gradient change) pairs.
    """

    supports: FemSettings = FemSettings()
    load_steps: int = 6
    iterations: int = 300
    tolerance: float = 1e-4
    history: int = 10
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {"load_steps": "[1, 1000]", "iterations": "[0, 100000]", "tolerance": "(0, 1)", "history": "[1, 100]"}


class _Tets:
    """The rest geometry of the tetrahedra: Bm = Dm⁻¹ (T, 3, 3) and the rest volumes (T,) mm³."""

    def __init__(self, nodes: np.ndarray, tets: np.ndarray):
        t = np.array(tets, dtype=np.int64)
        dm = np.transpose(nodes[t[:, 1:]] - nodes[t[:, :1]], (0, 2, 1))  # columns x_j - x_0
        det = np.linalg.det(dm)
        flip = det < 0  # a positive orientation for every tet: J > 0 at rest
        t[flip, 1], t[flip, 2] = t[flip, 2].copy(), t[flip, 1].copy()
        dm[flip] = dm[flip][:, :, [1, 0, 2]]
        self.tets = t
        self.bm = np.linalg.inv(dm)
        self.volume = np.abs(det) / 6.0
        self.n = len(nodes)

    def energy_and_gradient(self, x: np.ndarray, mu: float, lam: float) -> tuple[float, np.ndarray, int]:
        """x: (n, 3) current node positions, mm -> (energy mN mm, (n, 3) gradient mN, inverted tets).

        The stable neo-Hookean energy of Smith, de Goes and Kim (2018), without its
        collapse term: W = μ/2 (tr FᵀF − 3) + λ'/2 ((J − α)² − (1 − α)²), λ' = λ + μ,
        α = 1 + μ/λ' (zero and stress-free at rest).
        Its Hessian at rest is linear elasticity's with Lamé μ and λ, and unlike the log-J
        form it stays finite when a sliver at the surface inverts.
        """
        t = self.tets
        ds = np.transpose(x[t[:, 1:]] - x[t[:, :1]], (0, 2, 1))
        f = ds @ self.bm
        c0, c1, c2 = f[:, :, 0], f[:, :, 1], f[:, :, 2]
        cof = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=2)  # J F^-T
        j = (c0 * cof[:, :, 0]).sum(1)
        lam_s = lam + mu
        alpha = 1.0 + mu / lam_s
        energy = self.volume * (0.5 * mu * ((f * f).sum((1, 2)) - 3.0) + 0.5 * lam_s * ((j - alpha) ** 2 - (1 - alpha) ** 2))
        p = mu * f + (lam_s * (j - alpha))[:, None, None] * cof
        h = self.volume[:, None, None] * p @ np.transpose(self.bm, (0, 2, 1))  # column k: node k + 1
        grad = np.zeros((self.n, 3))
        for k in range(3):
            np.add.at(grad, t[:, k + 1], h[:, :, k])
        np.add.at(grad, t[:, 0], -h.sum(2))
        return float(energy.sum()), grad, int((j <= 0).sum())


def _lbfgs(fun, x0: np.ndarray, precondition, iterations: int, tolerance: float, history: int,
           scale: float) -> tuple[np.ndarray, int, float]:
    """Minimise fun(x) -> (value, gradient) from x0 (m,), L-BFGS with ``precondition(g)`` as its
    initial inverse Hessian and a backtracking (Armijo) line search.
    Stops when the largest |gradient| is below tolerance × scale. Returns (x, iterations,
    largest |gradient|)."""
    x = x0.copy()
    value, g = fun(x)
    s_hist, y_hist = [], []
    it = 0
    for it in range(1, iterations + 1):
        if np.abs(g).max() <= tolerance * scale:
            break
        q = g.copy()
        alphas = []
        for s_k, y_k in reversed(list(zip(s_hist, y_hist))):
            a = (s_k @ q) / (y_k @ s_k)
            alphas.append(a)
            q -= a * y_k
        r = precondition(q)
        for (s_k, y_k), a in zip(zip(s_hist, y_hist), reversed(alphas)):
            b = (y_k @ r) / (y_k @ s_k)
            r += (a - b) * s_k
        d = -r
        slope = g @ d
        if slope >= 0:  # not a descent direction: restart from the preconditioned gradient
            s_hist, y_hist = [], []
            d = -precondition(g)
            slope = g @ d
        step = 1.0
        for _ in range(40):
            new_value, new_g = fun(x + step * d)
            if np.isfinite(new_value) and new_value <= value + 1e-4 * step * slope:
                break
            step *= 0.5
        else:
            break  # no decrease along d: as converged as the line search can tell
        s_k, y_k = step * d, new_g - g
        if y_k @ s_k > 1e-12 * (s_k @ s_k):
            s_hist.append(s_k)
            y_hist.append(y_k)
            if len(s_hist) > history:
                s_hist.pop(0)
                y_hist.pop(0)
        x, value, g = x + s_k, new_value, new_g
    return x, it, float(np.abs(g).max())


def neo_hookean_deformation(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, depth_mm: float,
                            settings: NeoHookeanSettings = NeoHookeanSettings(),
                            targets: np.ndarray | None = None) -> FemDeformation:
    """Draw the supports and a material, press the instruments ``depth_mm`` in (or lift them
    out), solve the neo-Hookean equilibrium, and return the vertex displacement.

    vertices: (V, 3) float64 preop frame, mm; faces: (F, 3). Each patch's surface nodes are
    moved along its (tilted) direction by depth × its share × (1 − r²/R²)², a rounded tip
    bonded to the surface; the held posterior nodes stay. Unlike the linear FEM, the field
    is not rescaled: ``depth_mm`` is the deepest indentation, and the largest displacement,
    rigid part removed, is what the solution gives (``meta['max_displacement_mm']``).
    targets: (T, 3) points inside the volume, preop mm: the solution there, rigid part
    removed as the vertices', as ``target_displacement``. Deterministic for a generator state.
    """
    import scipy.sparse.linalg as sla

    s = settings.supports
    x = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    vol = _volume(x, f, s.spacing)
    young, nu, anterior, q_fix, fixed, patch, patches, on, diag = draw_supports(x, f, rng, s)
    if not patches:
        raise ValueError("no room for an instrument clear of the held posterior side")
    mu = young / (2 * (1 + nu))
    lam = young * nu / ((1 + nu) * (1 - 2 * nu))

    n = len(vol.nodes)
    target_u = np.zeros((n, 3))  # the prescribed displacement at full depth
    prescribed = np.zeros(n, bool)
    for k, p in enumerate(patches):
        tip = np.nonzero((patch == k + 1) & (vol.vertex_node >= 0))[0]
        r2 = ((x[tip] - p.centre) ** 2).sum(1) / p.radius**2
        target_u[vol.vertex_node[tip]] = (depth_mm * p.share * np.clip(1 - r2, 0, None) ** 2)[:, None] * p.direction
        prescribed[vol.vertex_node[tip]] = True
    held = np.zeros(n, bool)
    held_nodes = vol.vertex_node[fixed]
    held[held_nodes[held_nodes >= 0]] = True
    held[~vol.in_tets] = True  # no stiffness: filled in from neighbours below
    prescribed &= ~held
    free_node = ~(held | prescribed)

    nodal = np.asarray(vol.basis.nodal_dofs)  # (3, n): the DOF of (component, node)
    k_lin = (mu * vol.k_mu + lam * vol.k_lam).tocsr()
    free = np.sort(nodal[:, free_node].ravel())
    bound = np.sort(nodal[:, prescribed].ravel())
    lu = sla.splu(k_lin[free][:, free].tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
    k_fb = k_lin[free][:, bound]

    tets = _Tets(vol.nodes, vol.tets[np.all(vol.in_tets[vol.tets], 1)])
    dof_of = nodal.T  # (n, 3)

    def to_dofs(a: np.ndarray) -> np.ndarray:
        out = np.zeros(3 * n)
        out[dof_of.ravel()] = a.ravel()
        return out

    def to_nodes(v: np.ndarray) -> np.ndarray:
        return v[dof_of]

    u = np.zeros(3 * n)
    solved = []
    force_scale = mu * (s.spacing * diag) ** 2  # a node's force for a unit strain, mN
    for step in range(1, settings.load_steps + 1):
        u_b = to_dofs(target_u * (step / settings.load_steps))[bound]
        # Linear predictor for the boundary's increment, then the nonlinear solve.
        u[free] -= lu.solve(k_fb @ (u_b - u[bound]))
        u[bound] = u_b

        def fun(v_free):
            w = u.copy()
            w[free] = v_free
            e, g, _ = tets.energy_and_gradient(vol.nodes + to_nodes(w), mu, lam)
            return e, to_dofs(g)[free]

        u[free], iters, res = _lbfgs(fun, u[free], lu.solve, settings.iterations, settings.tolerance,
                                     settings.history, force_scale)
        inverted = tets.energy_and_gradient(vol.nodes + to_nodes(u), mu, lam)[2]
        solved.append({"depth_mm": depth_mm * step / settings.load_steps, "iterations": iters,
                       "residual": res / force_scale, "inverted_tets": inverted})
    u_nodes = to_nodes(u)
    raw = _at_vertices(vol, u_nodes)
    raw_t = None if targets is None else _at_points(vol, u_nodes, targets)
    if targets is None:
        disp, disp_t = without_rigid_motion(x, raw, fit_on=on), None
    else:
        disp, disp_t = without_rigid_motion(x, raw, np.asarray(targets, dtype=np.float64), raw_t, on)
    patch_meta = [{"kind": p.kind, "radius_mm": p.radius, "depth_mm": depth_mm * p.share,
                   "displacement_mm": float(np.linalg.norm(raw[patch == k + 1], axis=1).max())}
                  for k, p in enumerate(patches)]
    meta = {"material": "neo-Hookean", "young_kpa": young, "poisson": nu, "fixed_fraction": q_fix,
            "fixed_vertices": int(fixed.sum()), "patches": patch_meta,
            "max_displacement_mm": float(np.linalg.norm(disp[on], axis=1).max()),
            "volume_nodes": int(n), "volume_tets": int(len(tets.tets)), "load_steps": solved}
    return FemDeformation(disp, raw, fixed, patch, meta, disp_t, -anterior)
