"""GeoTransformer-style attention (Qin et al. 2022), kept small for CPU.

- :func:`sinusoidal_embedding` and :func:`geometric_structure_embedding`: the geometric
  positional encoding r_ij of a cloud's nodes from their pairwise distances and the angles
  their offsets make with each node's nearest neighbours; invariant to rigid motions, so
  the matching needs no rotation augmentation.
- :class:`GeometricSelfAttention`: ``e_ij = q_i · k_j / √d + w · r_ij`` per head (GeoTransformer
  puts r_ij in the keys; a per-head bias is the CPU-sized form).
- :class:`CrossAttention`: plain multi-head attention from one cloud to the other.
- :class:`GeometricTransformer`: L × (self-attention in each cloud, cross-attention both ways).
- :class:`PositionalCrossAttention`: cross-attention from P to Q with a learned locality
  bias that also returns the attention-weighted offsets ``Σ_j a_ij q_j − x_i`` (the
  registration encoder's view of where the observations lie).

Shapes: nodes (M, 3) in units of the cloud's normalisation (see ``inputs.py``), features
(M, d).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def sinusoidal_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """t: (...,) scalars -> (..., dim) [sin(ω_k t), cos(ω_k t)] with ω_k = 10000^(−2k/dim) (dim even)."""
    if dim % 2:
        raise ValueError(f"sinusoidal_embedding needs an even dim, got {dim}")
    omega = torch.exp(torch.arange(0, dim, 2, dtype=t.dtype, device=t.device) * (-math.log(10000.0) / dim))
    a = t[..., None] * omega
    return torch.stack([torch.sin(a), torch.cos(a)], -1).flatten(-2)


class GeometricStructureEmbedding(nn.Module):
    """r_ij = W_D φ(ρ_ij / σ_d) + max_x W_A φ(α_ij^x / σ_a): (M, 3) nodes -> (M, M, dim).

    ρ_ij = ‖p_j − p_i‖; α_ij^x the angle between p_j − p_i and p_x − p_i for the
    ``angle_k`` nearest neighbours x of p_i; φ the sinusoidal embedding (``dim`` wide).
    sigma_d: length (in the nodes' units) per radian of the distance embedding;
    sigma_a_deg: degrees per radian of the angle embedding. No gradient reaches the nodes.
    """

    def __init__(self, dim: int, sigma_d: float, sigma_a_deg: float, angle_k: int):
        super().__init__()
        self.dim, self.sigma_d, self.angle_k = dim, sigma_d, angle_k
        self.sigma_a = math.radians(sigma_a_deg)
        self.w_d = nn.Linear(dim, dim)
        self.w_a = nn.Linear(dim, dim)

    def forward(self, nodes: torch.Tensor) -> torch.Tensor:
        p = nodes.detach()
        m = len(p)
        off = p[None, :, :] - p[:, None, :]  # (M, M, 3): p_j - p_i
        rho = off.norm(dim=-1)
        r = self.w_d(sinusoidal_embedding(rho / self.sigma_d, self.dim))
        k = min(self.angle_k, m - 1)
        if k > 0:
            far = rho + torch.diag(torch.full((m,), float("inf"), dtype=rho.dtype, device=rho.device))
            nn_idx = torch.topk(far, k, dim=1, largest=False).indices  # (M, k)
            ref = torch.gather(off, 1, nn_idx[..., None].expand(-1, -1, 3))  # (M, k, 3): p_x - p_i
            a, b = ref[:, None, :, :], off[:, :, None, :]
            angle = torch.atan2(torch.linalg.cross(a.expand(-1, m, -1, -1), b.expand(-1, -1, k, -1)).norm(dim=-1),
                                (a * b).sum(-1))  # (M, M, k)
            r = r + self.w_a(sinusoidal_embedding(angle / self.sigma_a, self.dim)).amax(dim=2)
        return r


class FeedForward(nn.Module):
    """Residual two-layer MLP with post-LayerNorm (the Transformer's FFN)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, dim))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x + self.mlp(x))


class GeometricSelfAttention(nn.Module):
    """Multi-head self-attention with the geometric structure embedding as a per-head bias.

    ``e_ij^h = q_i^h · k_j^h / √d_h + w_h · r_ij``. GeoTransformer puts r_ij W_R in the keys,
    which costs an (M, M, d) × (d, d) product per layer; a per-head bias keeps the
    geometry in every attention weight for (M, M, geo_dim) × (geo_dim, heads), the
    difference between seconds and milliseconds on a CPU.
    x: (M, dim) node features; r: (M, M, geo_dim). Returns (M, dim): LayerNorm(x + attention),
    then the feed-forward block.
    """

    def __init__(self, dim: int, heads: int, geo_dim: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not a multiple of heads {heads}")
        self.heads, self.dh = heads, dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.bias = nn.Linear(geo_dim, heads, bias=False)
        self.out = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, 2 * dim)

    def forward(self, x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        m = len(x)
        q, k, v = self.qkv(x).view(m, 3, self.heads, self.dh).unbind(1)
        logits = torch.einsum("ihd,jhd->hij", q, k) / math.sqrt(self.dh) + self.bias(r).permute(2, 0, 1)
        a = torch.softmax(logits, dim=-1)
        y = torch.einsum("hij,jhd->ihd", a, v).reshape(m, -1)
        return self.ffn(self.norm(x + self.out(y)))


class CrossAttention(nn.Module):
    """Multi-head attention from x (M, d) to y (N, d): LayerNorm(x + attn(x, y, y)), then FFN."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, 2 * dim)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        out, _ = self.attn(x[None], y[None], y[None], need_weights=False)
        return self.ffn(self.norm(x + out[0]))


class GeometricTransformer(nn.Module):
    """``layers`` × [self-attention in P and in Q (shared weights), cross-attention P ↔ Q
    (shared weights, both updated from the previous features)].

    x_p: (M, d), r_p: (M, M, geo_dim); x_q: (N, d), r_q: (N, N, geo_dim). Returns the new (x_p, x_q).
    """

    def __init__(self, dim: int, heads: int, layers: int, geo_dim: int):
        super().__init__()
        self.self_attn = nn.ModuleList(GeometricSelfAttention(dim, heads, geo_dim) for _ in range(layers))
        self.cross_attn = nn.ModuleList(CrossAttention(dim, heads) for _ in range(layers))

    def forward(self, x_p, r_p, x_q, r_q):
        for sa, ca in zip(self.self_attn, self.cross_attn):
            x_p, x_q = sa(x_p, r_p), sa(x_q, r_q)
            x_p, x_q = ca(x_p, x_q), ca(x_q, x_p)
        return x_p, x_q


class PositionalCrossAttention(nn.Module):
    """Cross-attention from P to Q that knows where Q lies relative to each point of P.

    Per head h: ``a_ij ∝ exp(q_i · k_j / √d − β_h ‖x_i − y_j‖²)`` with a learned locality
    β_h > 0; returns, per point of P, the attended values and the attended offsets
    ``Σ_j a_ij y_j − x_i`` of every head, projected: (M, out_dim).

    x: (M, d) features of P at positions px (M, 3); y: (N, d) features of Q at py (N, 3),
    both in the same frame and units.
    """

    def __init__(self, dim: int, heads: int, out_dim: int, locality: float = 4.0):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not a multiple of heads {heads}")
        self.heads, self.dh = heads, dim // heads
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        # Heads start at different reaches (β spread over a factor 16) so some see far.
        init = torch.log(torch.expm1(torch.tensor(locality) * 2.0 ** -torch.arange(heads, dtype=torch.float32)))
        self.beta = nn.Parameter(init)
        self.out = nn.Linear(dim + 4 * heads, out_dim)

    def forward(self, x: torch.Tensor, px: torch.Tensor, y: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
        m, n = len(x), len(y)
        q = self.q(x).view(m, self.heads, self.dh)
        k = self.k(y).view(n, self.heads, self.dh)
        v = self.v(y).view(n, self.heads, self.dh)
        d2 = torch.cdist(px, py) ** 2  # (M, N)
        beta = nn.functional.softplus(self.beta)
        logits = torch.einsum("ihd,jhd->hij", q, k) / math.sqrt(self.dh) - beta[:, None, None] * d2[None]
        a = torch.softmax(logits, dim=-1)  # (H, M, N)
        vals = torch.einsum("hij,jhd->ihd", a, v).reshape(m, -1)
        offs = torch.einsum("hij,jc->ihc", a, py) - px[:, None]  # (M, H, 3)
        geo = torch.cat([offs, offs.norm(dim=-1, keepdim=True)], -1).reshape(m, -1)
        return self.out(torch.cat([vals, geo], -1))
