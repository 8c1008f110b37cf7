"""What the per-case fit optimises: the rigid refinement, the per-view depth corrections and
the deformation Δ, each a small ``nn.Module``, plus the torch geometry they need. Lengths
in mm, angles in radians."""

from __future__ import annotations

import numpy as np
import torch

from ..nonrigid.field import DisplacementField, remove_rigid_part, rigid_part
from ..geometry.transform import Similarity
from .settings import TTOSettings


def axis_angle_to_matrix(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (3,) rotation vector, radians -> (3, 3); smooth at 0."""
    z = torch.zeros((), dtype=omega.dtype)
    k = torch.stack([torch.stack([z, -omega[2], omega[1]]),
                     torch.stack([omega[2], z, -omega[0]]),
                     torch.stack([-omega[1], omega[0], z])])
    theta2 = (omega * omega).sum()
    # sin θ / θ and (1 − cos θ) / θ² by their Taylor series near 0 keep the gradient finite.
    small = theta2 < 1e-8
    safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(safe)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / safe)
    return torch.eye(3, dtype=omega.dtype) + a * k + b * (k @ k)


def to_camera(points_world: torch.Tensor, camera_from_world: torch.Tensor) -> torch.Tensor:
    """(N, 3) world -> (N, 3) camera frame, mm."""
    return points_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]


def sparse_torch(m, dtype=torch.float32) -> torch.Tensor:
    """A scipy sparse matrix as a torch sparse COO tensor."""
    c = m.tocoo()
    idx = torch.from_numpy(np.vstack([c.row, c.col]).astype(np.int64))
    # indices from scipy are in range; checking them once is cheap and silences torch's warning
    return torch.sparse_coo_tensor(idx, torch.as_tensor(c.data, dtype=dtype), c.shape,
                                   check_invariants=True).coalesce()


class RigidRefinement(torch.nn.Module):
    """A bounded similarity correction applied after the seed, about the posed centroid c:
    ``y ↦ s R(ω) (y − c) + c + δ`` with ``s = exp(m · tanh(σ))``."""

    def __init__(self, centre: np.ndarray, max_scale_change: float):
        super().__init__()
        self.omega = torch.nn.Parameter(torch.zeros(3))
        self.delta = torch.nn.Parameter(torch.zeros(3))
        self.sigma = torch.nn.Parameter(torch.zeros(()))
        self.register_buffer("centre", torch.as_tensor(centre, dtype=torch.float32))
        self.max_scale_change = max_scale_change

    def parts(self):
        return torch.exp(self.max_scale_change * torch.tanh(self.sigma)), axis_angle_to_matrix(self.omega)

    def forward(self, y: torch.Tensor, detach: bool = False) -> torch.Tensor:
        """y: (N, 3) world mm. detach: apply the correction without letting gradients reach it."""
        s, r = self.parts()
        delta = self.delta
        if detach:
            s, r, delta = s.detach(), r.detach(), delta.detach()
        return s * (y - self.centre) @ r.T + self.centre + delta

    def similarity(self) -> Similarity:
        """The correction as a numpy Similarity (world -> world)."""
        with torch.no_grad():
            s, r = self.parts()
            c = self.centre.double().numpy()
            r = r.double().numpy()
            return Similarity(float(s), r, c + self.delta.double().numpy() - float(s) * r @ c)


class DepthCalibration(torch.nn.Module):
    """Per-view bounded depth corrections: ``q' = q · k_v (1 + a_v + b_v x/z + c_v y/z)``.

    k_v: a fixed base factor (1 unless given).
    a_v = A tanh(α_v), made mean-free over the views in the "relative" mode (a free common
    scale would duplicate the liver's). b_v, c_v = B tanh(·) with ``tilt``. A, B are
    fractions of the depth.
    """

    def __init__(self, n_views: int, mode: str, base: float, scale_bound: float, tilt_bound: float, tilt: bool):
        super().__init__()
        self.mode, self.base = mode, float(base)
        self.alpha = torch.nn.Parameter(torch.zeros(n_views))
        self.tilts = torch.nn.Parameter(torch.zeros(n_views, 2)) if tilt else None
        self.scale_bound, self.tilt_bound = scale_bound, tilt_bound

    def scales(self) -> torch.Tensor:
        if self.mode == "none":
            return torch.zeros_like(self.alpha)
        a = self.scale_bound * torch.tanh(self.alpha)
        return a - a.mean() if self.mode == "relative" else a

    def tilt(self) -> torch.Tensor:
        if self.tilts is None:
            return torch.zeros(len(self.alpha), 2)
        return self.tilt_bound * torch.tanh(self.tilts)

    def forward(self, v: int, points: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        f = self.base * (1.0 + self.scales()[v] + (rays * self.tilt()[v]).sum(-1))
        return points * f[:, None]

    def to_json(self) -> list[dict]:
        with torch.no_grad():
            a, t = self.scales(), self.tilt()
            return [{"scale": float(self.base * (1.0 + a[i])), "tilt_x": float(t[i, 0]), "tilt_y": float(t[i, 1])}
                    for i in range(len(a))]


class Deformation(torch.nn.Module):
    """Δ at a set of preop points (the surface samples, or the vertices at the end), mm,
    and the node displacement the elastic energy sees.

    "siren": Δ = DisplacementField(x) (and at the nodes for the energy).
    "nodes": Δ = P u with u (n, 3) free node displacements of the elastic model, P the
    interpolation from the nodes to the points (sparse).
    With ``anchor`` the best-fitting rigid motion (over the nodes, volume-weighted, or over
    ``anchor_points`` (N, 3) preop mm when there is no elastic model) is removed.
    """

    def __init__(self, kind: str, vertices: np.ndarray, settings: TTOSettings, elastic, seed: int,
                 anchor_points: torch.Tensor | None = None):
        super().__init__()
        self.kind, self.anchor, self.elastic = kind, settings.anchor_rigid, elastic
        self.anchor_points = anchor_points
        if kind == "nodes":
            self.u = torch.nn.Parameter(torch.zeros(elastic.n_nodes, 3))
        else:
            self.field = DisplacementField.for_points(vertices, settings.field, seed)
        if elastic is not None:
            self.register_buffer("nodes", torch.as_tensor(elastic.nodes, dtype=torch.float32))
            self.register_buffer("node_weights", torch.as_tensor(elastic.node_volumes, dtype=torch.float32))

    def forward(self, points: torch.Tensor, interp: torch.Tensor | None = None):
        """points: (N, 3) preop mm; interp: (N, n) sparse node -> point interpolation ("nodes").
        Returns (Δ (N, 3) mm, u (n, 3) at the nodes or None)."""
        if self.kind == "nodes":
            u = self.u
            if self.anchor:
                u = remove_rigid_part(u, self.nodes, *rigid_part(u, self.nodes, self.node_weights))
            return torch.sparse.mm(interp, u), u
        d = self.field(points)
        u = self.field(self.nodes) if self.elastic is not None else None
        if self.anchor:
            if u is not None:
                rp = rigid_part(u, self.nodes, self.node_weights)
                u = remove_rigid_part(u, self.nodes, *rp)
            else:
                rp = rigid_part(self.field(self.anchor_points), self.anchor_points)
            d = remove_rigid_part(d, points, *rp)
        return d, u


def plus(a: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """a + b, or a when b is None (an optional initial displacement)."""
    return a if b is None else a + b
