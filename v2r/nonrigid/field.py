"""The non-rigid displacement field Δ(x) of Vis2Reg: a SIREN over a positional encoding.

``Δ(x) = h · g(PE(x̄) ⊕ f(x))`` with ``x̄ = (x − c) / h`` the preop coordinates normalised
by the preop bounding box (centre c, half of its longest side h, mm), so SIREN sees inputs
in [−1, 1] and Δ comes back in mm. The warp is ``x̂ = sR(x + Δ(x)) + t``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .field_settings import FieldSettings


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """x: (N, D) in [−1, 1] -> (N, D (1 + 2 L)): [x, sin(2^k π x), cos(2^k π x)], k < L."""
    if frequencies <= 0:
        return x
    scales = (2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device)) * math.pi
    xs = x[..., None] * scales  # (N, D, L)
    return torch.cat([x, torch.sin(xs).flatten(-2), torch.cos(xs).flatten(-2)], -1)


class SineLayer(nn.Module):
    """``sin(ω₀ (W x + b))`` with the initialisation of the official SIREN code:
    first layer U(−1/n, 1/n), later layers U(±√(6/n)/ω₀), n = fan-in."""

    def __init__(self, n_in: int, n_out: int, omega0: float, first: bool, generator: torch.Generator):
        super().__init__()
        self.omega0 = omega0
        self.linear = nn.Linear(n_in, n_out)
        bound = 1.0 / n_in if first else math.sqrt(6.0 / n_in) / omega0
        with torch.no_grad():
            self.linear.weight.uniform_(-bound, bound, generator=generator)
            b = 1.0 / math.sqrt(n_in)  # nn.Linear's own bias range, drawn from our generator
            self.linear.bias.uniform_(-b, b, generator=generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sin(self.omega0 * self.linear(x))


class DisplacementField(nn.Module):
    """Δ(x): (N, 3) preop-frame points, mm [+ (N, F) features] -> (N, 3) displacement, mm.

    centre: (3,) and half_extent (scalar) of the preop bounding box, mm, fixed at creation.
    Seeded: the same ``seed`` gives the same initial weights.
    """

    def __init__(self, centre, half_extent: float, settings: FieldSettings = FieldSettings(), seed: int = 0):
        super().__init__()
        self.settings = settings
        self.register_buffer("centre", torch.as_tensor(np.asarray(centre, dtype=np.float32)).reshape(3))
        self.half_extent = float(half_extent)
        g = torch.Generator().manual_seed(int(seed))
        n_in = 3 * (1 + 2 * settings.pe_frequencies) + settings.feature_dim
        layers = []
        for i in range(settings.layers):
            first = i == 0
            layers.append(SineLayer(n_in if first else settings.hidden, settings.hidden,
                                    settings.first_omega0 if first else settings.omega0, first, g))
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(settings.hidden, 3)
        with torch.no_grad():
            bound = settings.out_scale * math.sqrt(6.0 / settings.hidden) / max(settings.omega0, 1.0)
            if bound > 0:
                self.head.weight.uniform_(-bound, bound, generator=g)
            else:
                self.head.weight.zero_()
            self.head.bias.zero_()

    @staticmethod
    def for_points(points: np.ndarray, settings: FieldSettings = FieldSettings(), seed: int = 0) -> "DisplacementField":
        """A field normalised by the bounding box of ``points`` (V, 3) mm (the preop vertices)."""
        lo, hi = np.min(points, 0), np.max(points, 0)
        return DisplacementField((lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-6), settings, seed)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.centre.to(x.dtype)) / self.half_extent

    def forward(self, x: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        h = positional_encoding(self.normalise(x), self.settings.pe_frequencies)
        if self.settings.feature_dim:
            if features is None or features.shape[-1] != self.settings.feature_dim:
                raise ValueError(f"this field expects ({len(x)}, {self.settings.feature_dim}) features")
            h = torch.cat([h, features.to(h.dtype)], -1)
        return self.head(self.body(h)) * self.half_extent


def warp(x: torch.Tensor, delta: torch.Tensor, scale: torch.Tensor, rotation: torch.Tensor,
         translation: torch.Tensor) -> torch.Tensor:
    """x̂ = s R (x + Δ) + t. x, delta: (N, 3) mm; scale: (); rotation: (3, 3); translation: (3,) mm."""
    return scale * (x + delta) @ rotation.T + translation


def rigid_part(delta: torch.Tensor, x: torch.Tensor, weights: torch.Tensor | None = None):
    """The best-fitting infinitesimal rigid motion of a displacement field.

    delta, x: (N, 3) mm; weights: (N,) or None. Returns (t (3,), ω (3,), c (3,)) with
    ``delta ≈ t + ω × (x − c)`` in the weighted least-squares sense, c the weighted centroid.
    Linear elasticity and the kNN regularisers are blind to such motion, so a field left
    free to carry it drifts: subtract it and let the explicit rigid refinement carry it.
    """
    w = torch.ones(len(x), dtype=x.dtype, device=x.device) if weights is None else weights
    w = w / w.sum()
    c = (w[:, None] * x).sum(0)
    t = (w[:, None] * delta).sum(0)
    r = x - c
    d = delta - t
    # ω × r = −[r]× ω: normal equations Σ w [r]×ᵀ[r]× ω = Σ w r × d
    rr = (w[:, None, None] * (torch.eye(3, dtype=x.dtype, device=x.device) * (r * r).sum(1)[:, None, None]
                              - r[:, :, None] * r[:, None, :])).sum(0)
    rhs = (w[:, None] * torch.linalg.cross(r, d)).sum(0)
    omega = torch.linalg.solve(rr + 1e-9 * torch.eye(3, dtype=x.dtype, device=x.device), rhs)
    return t, omega, c


def remove_rigid_part(delta: torch.Tensor, x: torch.Tensor, t: torch.Tensor, omega: torch.Tensor,
                      c: torch.Tensor) -> torch.Tensor:
    """delta − (t + ω × (x − c)) for (t, ω, c) from :func:`rigid_part` (possibly of other points)."""
    return delta - t - torch.linalg.cross(omega.expand_as(x), x - c)
