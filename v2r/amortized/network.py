"""The amortized Vis2Reg network: matching encoder, matcher, registration encoder, field.

- E_m (:class:`MatchingEncoder`): a Siamese DGCNN on rotation-invariant point-pair edge
  attributes, applied to P and to Q with the same weights.
- :class:`Matcher`: node features (max over each coarse node's points) → GeoTransformer
  block (geometric self-attention, cross-attention) → per-point features f̃ (P), g̃ (Q),
  unit length → A_ij = ⟨f̃_i, g̃_j⟩ / τ → log-domain Sinkhorn with a dustbin.
  Mutual nearest neighbours of the assignment (``correspondences.py``) go to the rigid
  seed's PROSAC + trimmed ICP (``register.py``).
- E_r (:class:`RegistrationEncoder`): given the seed pose, P is posed into the world
  frame beside Q; a DGCNN on coordinates and normals of each cloud, then cross-attention
  from P to Q that returns attended features and offsets, then one EdgeConv on P: f(x) at
  the points of P, carried to any query point by inverse-distance weights.
- The field: :class:`v2r.nonrigid.field.DisplacementField` with ``feature_dim`` = E_r's width, on
  coordinates already normalised per case (centre 0, half-extent 1), so one set of
  weights serves every liver; its output, times the case's half-extent, is the world
  displacement, rotated back into the preop frame.

Lengths: the inputs are mm (``inputs.py``); E_m works in voxels (distances / voxel_mm),
E_r and the field in the world frame normalised about the posed preop box, s R (x − c) / h.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from ..nonrigid.field import DisplacementField, FieldSettings
from ..geometry.transform import Similarity
from .attention import GeometricStructureEmbedding, GeometricTransformer, PositionalCrossAttention
from .edgeconv import DGCNN, EdgeConv, ppf_attributes
from .inputs import InputSettings, NetworkInputs
from .sinkhorn import log_optimal_transport


def _default_field() -> FieldSettings:
    # Low first-layer frequency and few PE octaves: one field for every liver has to be
    # smooth, and the per-case detail comes from the features.
    return FieldSettings(hidden=64, layers=3, omega0=30.0, first_omega0=10.0, pe_frequencies=2, feature_dim=32)


@dataclass(frozen=True)
class NetworkSettings:
    """Architecture of :class:`Vis2RegNet` (stored in every checkpoint).

    inputs: how P and Q are sampled. k: neighbours of the EdgeConv graphs.
    match_widths / dim: EdgeConv widths of E_m and the matching feature width.
    heads, transformer_layers: the GeoTransformer block. geo_dim: width of its geometric
    structure embedding. angle_k: neighbours of its angle embedding; sigma_d_voxels: voxels per radian of its distance embedding; sigma_a_deg:
    degrees per radian of its angle embedding. dynamic_graph: DGCNN's feature-space graphs
    after the first layer. sinkhorn_iters: iterations of the assignment, the last
    sinkhorn_grad_iters of them differentiated in training. temperature: the
    initial τ (learned). reg_widths / reg_dim: E_r's EdgeConv widths and width.
    field: the displacement field (its feature_dim is E_r's output width).
    """

    inputs: InputSettings = field(default_factory=InputSettings)
    k: int = 16
    match_widths: tuple[int, ...] = (32, 32, 64, 64)
    dim: int = 64
    heads: int = 4
    transformer_layers: int = 2
    geo_dim: int = 16
    angle_k: int = 3
    sigma_d_voxels: float = 4.0
    sigma_a_deg: float = 15.0
    dynamic_graph: bool = False
    sinkhorn_iters: int = 10
    sinkhorn_grad_iters: int = 3
    temperature: float = 0.1
    reg_widths: tuple[int, ...] = (32, 32, 64)
    reg_dim: int = 64
    field: FieldSettings = field(default_factory=_default_field)
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "k": "[1, 128]", "match_widths": "[1, 4096]", "dim": "[1, 4096]", "heads": "[1, 64]",
        "transformer_layers": "[0, 32]", "geo_dim": "[1, 4096]", "angle_k": "[1, 64]",
        "sigma_d_voxels": "(0, inf)", "sigma_a_deg": "(0, 180]", "sinkhorn_iters": "[1, 1000]",
        "sinkhorn_grad_iters": "[0, 1000]", "temperature": "(0, inf)", "reg_widths": "[1, 4096]",
        "reg_dim": "[1, 4096]"
    }

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "NetworkSettings":
        """Inverse of :meth:`to_dict`; raises TypeError / ValueError on unknown or bad keys."""
        d = dict(d)
        inputs = InputSettings(**d.pop("inputs", {}))
        fld = FieldSettings(**d.pop("field", {}))
        for key in ("match_widths", "reg_widths"):
            if key in d:
                d[key] = tuple(int(x) for x in d[key])
        return NetworkSettings(inputs=inputs, field=fld, **d)


@dataclass(frozen=True, eq=False)
class TensorInputs:
    """:class:`NetworkInputs` as float32 tensors, with the kNN graphs (built per forward pass).

    model_points, obs_points: (N_P, 3), (N_Q, 3) mm in their own frames; *_normals unit;
    model_knn, obs_knn: (N, k) int64; nodes / to_node as in NetworkInputs; voxel_mm,
    centre (3,) and half_extent: the case's lengths.
    """

    model_points: torch.Tensor
    model_normals: torch.Tensor
    obs_points: torch.Tensor
    obs_normals: torch.Tensor
    model_knn: torch.Tensor
    obs_knn: torch.Tensor
    model_nodes: torch.Tensor
    model_to_node: torch.Tensor
    obs_nodes: torch.Tensor
    obs_to_node: torch.Tensor
    model_features: torch.Tensor
    obs_features: torch.Tensor
    centre: torch.Tensor
    half_extent: float
    voxel_mm: float


def as_tensors(x: NetworkInputs, k: int, device="cpu") -> TensorInputs:
    """The network's tensors for one case on ``device``; the kNN graphs are built here (part
    of the forward cost)."""
    def t(a, dtype=torch.float32):
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)

    p, q = t(x.model_points), t(x.obs_points)
    return TensorInputs(p, t(x.model_normals), q, t(x.obs_normals), spatial_knn(x.model_points, k).to(device),
                        spatial_knn(x.obs_points, k).to(device),
                        t(x.model_nodes, torch.long), t(x.model_to_node, torch.long), t(x.obs_nodes, torch.long),
                        t(x.obs_to_node, torch.long), t(x.model_features), t(x.obs_features), t(x.centre),
                        float(x.half_extent), float(x.voxel_mm))


def spatial_knn(points: np.ndarray, k: int) -> torch.Tensor:
    """(N, k) int64 kNN graph of points (N, 3) mm, self excluded, nearest first: a k-d tree,
    ~10x faster than :func:`v2r.amortized.edgeconv.knn_indices` and the same neighbours
    (ties aside)."""
    from ..nonrigid.losses import knn_graph

    return knn_graph(points, k)


def node_pool(features: torch.Tensor, to_node: torch.Tensor, n_nodes: int) -> torch.Tensor:
    """(n_nodes, C): the max of each node's points' features. features: (N, C); to_node: (N,)."""
    out = features.new_zeros(n_nodes, features.shape[1])
    return out.scatter_reduce(0, to_node[:, None].expand_as(features), features, reduce="amax", include_self=False)


class MatchingEncoder(nn.Module):
    """E_m: (N, 3) points, (N, 3) normals, (N, F) input features, (N, k) graph -> (N, dim)
    rotation-invariant features (the edges see point-pair features, the points their FPFH)."""

    def __init__(self, s: NetworkSettings):
        super().__init__()
        self.dgcnn = DGCNN(s.match_widths, s.dim, s.k, in_channels=s.inputs.feature_dim, attr_channels=4,
                           dynamic=s.dynamic_graph)

    def forward(self, points: torch.Tensor, normals: torch.Tensor, features: torch.Tensor, knn: torch.Tensor,
                voxel_mm: float):
        return self.dgcnn(features if features.shape[1] else None, knn,
                          ppf_attributes(points, normals, knn, 2.0 * voxel_mm))


class Matcher(nn.Module):
    """Node context by the GeoTransformer block, per-point matching features, Sinkhorn.

    forward(h_p (N_P, d), h_q (N_Q, d), t: TensorInputs) -> (N_P + 1, N_Q + 1) log assignment.
    """

    def __init__(self, s: NetworkSettings):
        super().__init__()
        self.s = s
        self.embed = GeometricStructureEmbedding(s.geo_dim, s.sigma_d_voxels, s.sigma_a_deg, s.angle_k)
        self.transformer = GeometricTransformer(s.dim, s.heads, s.transformer_layers, s.geo_dim)
        self.head = nn.Linear(2 * s.dim, s.dim)
        self.log_tau = nn.Parameter(torch.tensor(float(np.log(s.temperature))))
        self.dustbin = nn.Parameter(torch.tensor(1.0))

    def features(self, h: torch.Tensor, points: torch.Tensor, nodes: torch.Tensor, to_node: torch.Tensor,
                 voxel_mm: float):
        """One cloud's transformer inputs: (node features (M, d), the max of each node's point
        features; geometric structure embedding (M, M, geo_dim) of the nodes in voxels)."""
        x = node_pool(h, to_node, len(nodes))
        r = self.embed(points[nodes] / voxel_mm)
        return x, r

    def forward(self, h_p: torch.Tensor, h_q: torch.Tensor, t: TensorInputs) -> torch.Tensor:
        x_p, r_p = self.features(h_p, t.model_points, t.model_nodes, t.model_to_node, t.voxel_mm)
        x_q, r_q = self.features(h_q, t.obs_points, t.obs_nodes, t.obs_to_node, t.voxel_mm)
        x_p, x_q = self.transformer(x_p, r_p, x_q, r_q)
        f = nn.functional.normalize(self.head(torch.cat([h_p, x_p[t.model_to_node]], -1)), dim=-1)
        g = nn.functional.normalize(self.head(torch.cat([h_q, x_q[t.obs_to_node]], -1)), dim=-1)
        scores = f @ g.T / torch.exp(self.log_tau)
        return log_optimal_transport(scores, self.dustbin, self.s.sinkhorn_iters, self.s.sinkhorn_grad_iters)


class RegistrationEncoder(nn.Module):
    """E_r(P, Q): per-point features of P (N_P, feature_dim) given Q.

    Inputs in the same normalised frame: xp (N_P, 3), np_ (N_P, 3) normals, graph (N_P, k)
    of P posed by the seed; xq, nq, graph of Q.
    """

    def __init__(self, s: NetworkSettings):
        super().__init__()
        self.dgcnn = DGCNN(s.reg_widths, s.reg_dim, s.k, in_channels=6)
        self.cross = PositionalCrossAttention(s.reg_dim, s.heads, s.reg_dim)
        self.mix = EdgeConv(2 * s.reg_dim, s.reg_dim)
        self.out = nn.Linear(s.reg_dim, s.field.feature_dim)

    def forward(self, xp, np_, knn_p, xq, nq, knn_q) -> torch.Tensor:
        hp = self.dgcnn(torch.cat([xp, np_], -1), knn_p)
        hq = self.dgcnn(torch.cat([xq, nq], -1), knn_q)
        c = self.cross(hp, xp, hq, xq)
        return torch.tanh(self.out(self.mix(torch.cat([hp, c], -1), knn_p)))


class Vis2RegNet(nn.Module):
    """The amortized network. Seeded: the same settings and seed give the same initial weights."""

    def __init__(self, settings: NetworkSettings = NetworkSettings(), seed: int = 0):
        super().__init__()
        if settings.field.feature_dim <= 0:
            raise ValueError("the amortized field needs feature_dim > 0 (f(x) = E_r features)")
        self.settings = settings
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.matching_encoder = MatchingEncoder(settings)
            self.matcher = Matcher(settings)
            self.registration_encoder = RegistrationEncoder(settings)
        # The field draws its own initialisation from its seed (SIREN init, Δ ≡ 0 at the start).
        self.field = DisplacementField(np.zeros(3), 1.0, settings.field, seed)

    # ------------------------------------------------------------ matching

    def match(self, t: TensorInputs) -> torch.Tensor:
        """(N_P + 1, N_Q + 1) log assignment probabilities between P and Q (dustbins last)."""
        h_p = self.matching_encoder(t.model_points, t.model_normals, t.model_features, t.model_knn, t.voxel_mm)
        h_q = self.matching_encoder(t.obs_points, t.obs_normals, t.obs_features, t.obs_knn, t.voxel_mm)
        return self.matcher(h_p, h_q, t)

    # ------------------------------------------------------------ registration

    @staticmethod
    def posed(points_preop: torch.Tensor, t: TensorInputs, pose: Similarity) -> torch.Tensor:
        """(N, 3) preop mm -> the world frame of the seed pose, normalised about the posed box
        centre: s R (x − c) / h."""
        r = torch.as_tensor(pose.rotation, dtype=points_preop.dtype, device=points_preop.device)
        return pose.scale * (points_preop - t.centre.to(points_preop.dtype)) @ r.T / t.half_extent

    def registration_features(self, t: TensorInputs, pose: Similarity) -> torch.Tensor:
        """(N_P, feature_dim) f at the points of P, P posed by ``pose`` (preop → world).

        E_r and the field work in the world frame (view0's camera), normalised about the
        posed preop box: unlike a liver's own preop frame, which is arbitrary per patient,
        the camera frame means the same to every case (depth is +z), so what the network
        learns about "towards the observations" carries over to livers it never saw.
        """
        dev = t.obs_points.device
        r = torch.as_tensor(pose.rotation, dtype=torch.float32, device=dev)
        c_world = torch.as_tensor(pose.apply(t.centre.double().cpu().numpy()[None])[0], dtype=torch.float32,
                                  device=dev)
        xq = (t.obs_points - c_world) / t.half_extent
        return self.registration_encoder(self.posed(t.model_points, t, pose), t.model_normals @ r.T, t.model_knn,
                                         xq, t.obs_normals, t.obs_knn)

    def displacement(self, t: TensorInputs, features: torch.Tensor, queries: torch.Tensor,
                     interp: tuple[torch.Tensor, torch.Tensor], pose: Similarity) -> torch.Tensor:
        """Δ (V, 3) mm, preop frame, at query points (V, 3) preop mm.

        features: (N_P, F) from :meth:`registration_features`; interp: (indices (V, k),
        weights (V, k)) from :func:`v2r.amortized.inputs.interpolation_weights` (P → queries).
        The field gives the world displacement s R Δ (in half-extents); Δ = Rᵀ (s R Δ) / s.
        """
        idx, w = interp
        f = (features[idx] * w[..., None]).sum(1)
        d_world = self.field(self.posed(queries, t, pose), f) * t.half_extent
        r = torch.as_tensor(pose.rotation, dtype=d_world.dtype, device=d_world.device)
        return d_world @ r / pose.scale
