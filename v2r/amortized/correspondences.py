"""Correspondences from a soft assignment: mutual nearest neighbours with confidence weights.

The matches feed the rigid seed (:func:`v2r.rigid.seed.rigid_seed` with external matches):
ranked best first, as PROSAC wants, each with its assignment probability as confidence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True, eq=False)
class SoftMatches:
    """Putative correspondences, most confident first.

    model: (K,) int64 indices into P; obs: (K,) int64 indices into Q; confidence: (K,)
    float64 assignment probabilities exp(Z_ij) in (0, 1], non-increasing.
    """

    model: np.ndarray
    obs: np.ndarray
    confidence: np.ndarray

    def __len__(self) -> int:
        return len(self.model)


def mutual_matches(log_assignment: torch.Tensor, min_confidence: float = 0.0,
                   max_matches: int | None = None, dustbin: bool = True) -> SoftMatches:
    """Mutual nearest neighbours of a (M + 1, N + 1) log assignment with dustbins.

    (i, j) is kept when j is the most probable partner of i over the N + 1 columns (the
    dustbin included), i is the most probable partner of j over the M + 1 rows, neither
    is a dustbin, and exp(Z_ij) ≥ min_confidence. Sorted by confidence (stable, so ties
    keep the order of P); at most ``max_matches``. dustbin=False: the argmaxes run over
    the real rows and columns only, so a pair the dustbin outbids is still proposed, at
    its (low) confidence: more matches for PROSAC, ranked behind the confident ones.
    """
    z = log_assignment.detach().cpu()
    m, n = z.shape[0] - 1, z.shape[1] - 1
    best_col = (z[:m] if dustbin else z[:m, :n]).argmax(dim=1)  # (M,) in [0, N]
    best_row = (z[:, :n] if dustbin else z[:m, :n]).argmax(dim=0)  # (N,) in [0, M]
    rows = torch.arange(m)
    real = best_col < n
    mutual = real.clone()
    mutual[real] = best_row[best_col[real]] == rows[real]
    i = rows[mutual]
    j = best_col[mutual]
    conf = torch.exp(z[i, j]).double()
    keep = conf >= min_confidence
    i, j, conf = i[keep], j[keep], conf[keep]
    order = torch.sort(-conf, stable=True).indices
    if max_matches is not None:
        order = order[:max_matches]
    return SoftMatches(i[order].numpy().astype(np.int64), j[order].numpy().astype(np.int64),
                       conf[order].numpy())
