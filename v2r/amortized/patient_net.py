"""The patient network as a torch module, for training (:mod:`v2r.amortized.patient_training`);
inference runs its weights in numpy (:func:`v2r.amortized.patient.forward`). Shapes in the
docstrings; lengths in mm.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .patient import FEATURES, MODE_SCALE, ROTATION_SCALE, TRANSLATION_SCALE, PatientNetSettings


class PatientNet(nn.Module):
    """A shared per-sample encoder (features -> point_out) then an MLP over the N samples in
    their fixed order (the preop is this patient's) -> (6 + K): rotation ω (3), translation
    τ (3), mode coefficients α (K), each scaled to order one."""

    def __init__(self, s: PatientNetSettings):
        super().__init__()
        self.s = s
        self.point = nn.Sequential(nn.Linear(FEATURES, s.point_hidden), nn.ReLU(),
                                   nn.Linear(s.point_hidden, s.point_out), nn.ReLU())
        self.head = nn.Sequential(nn.Dropout(s.dropout), nn.Linear(s.samples * s.point_out, s.hidden), nn.ReLU(),
                                  nn.Linear(s.hidden, s.hidden), nn.ReLU(),
                                  nn.Linear(s.hidden, 6 + s.modes))
        nn.init.zeros_(self.head[-1].weight)  # starts at "no correction": the seed itself
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """features: (B, N, FEATURES) float32 -> (B, 6 + K) raw outputs."""
        b = features.shape[0]
        return self.head(self.point(features).reshape(b, -1))


class Outputs(NamedTuple):
    """The network's answer in physical units. omega: (B, 3) rad, tau: (B, 3) mm, alpha: (B, K) mm."""

    omega: torch.Tensor
    tau: torch.Tensor
    alpha: torch.Tensor


def split_outputs(raw: torch.Tensor) -> Outputs:
    """(B, 6 + K) raw -> :class:`Outputs`."""
    return Outputs(raw[:, :3] * ROTATION_SCALE, raw[:, 3:6] * TRANSLATION_SCALE, raw[:, 6:] * MODE_SCALE)


def predicted_offsets(out: Outputs, points: torch.Tensor, centre: torch.Tensor, modes: torch.Tensor) -> torch.Tensor:
    """The linearised displacement the outputs give at preop points, seed frame:
    ω × (x - c) + τ + Σ α_k φ_k(x). points: (P, 3); centre: (3,); modes: (K, P, 3) mm per unit
    α -> (B, P, 3) mm."""
    rel = (points - centre)[None].expand(out.omega.shape[0], -1, -1)
    rot = torch.cross(out.omega[:, None, :].expand_as(rel), rel, dim=2)
    return rot + out.tau[:, None, :] + torch.einsum("bk,kpd->bpd", out.alpha, modes)
