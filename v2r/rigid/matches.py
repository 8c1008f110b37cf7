"""Putative correspondences: mutual nearest neighbours in FPFH space, ranked by quality.

Open3D's ``mutual_filter`` silently falls back to all matches when few are mutual; here
the mutual set is exact and may be small, and the caller decides what is too few.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Matches:
    """Putative pairs, best first.

    obs: (M,) int indices into Q's feature cloud; model: (M,) int indices into P's;
    ratio: (M,) float in [0, 1], Lowe's ratio d1 / d2 of the observation's two nearest
    model descriptors (lower = more distinctive); ``ratio`` is non-decreasing.
    """

    obs: np.ndarray
    model: np.ndarray
    ratio: np.ndarray

    def __len__(self) -> int:
        return len(self.obs)


def feature_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) squared Euclidean distances between descriptors a (N, D) and b (M, D).

    Exact brute force: FPFH is 33-dimensional, where k-d trees do no better."""
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2.0 * a @ b.T
    return np.maximum(d2, 0.0)


def mutual_matches(obs_features: np.ndarray, model_features: np.ndarray) -> Matches:
    """Mutual nearest neighbours between observation (N, D) and model (M, D) descriptors.

    A pair (i, j) is kept when j is i's nearest model descriptor and i is j's nearest
    observation descriptor; pairs are ranked by Lowe's ratio (stable, so ties keep Q order).
    """
    if len(obs_features) == 0 or len(model_features) == 0:
        e = np.zeros(0, np.int64)
        return Matches(e, e, np.zeros(0))
    d2 = feature_distances(obs_features, model_features)
    rows = np.arange(len(obs_features))
    fwd = np.argmin(d2, axis=1)
    back = np.argmin(d2, axis=0)
    mutual = back[fwd] == rows
    first = d2[rows, fwd]
    if d2.shape[1] > 1:
        d2[rows, fwd] = np.inf
        second = d2.min(axis=1)
    else:
        second = np.full(len(rows), np.inf)
    ratio = np.sqrt(first) / np.maximum(np.sqrt(second), 1e-12)
    obs = np.nonzero(mutual)[0]
    order = np.argsort(ratio[obs], kind="stable")
    obs = obs[order]
    return Matches(obs, fwd[obs], np.clip(ratio[obs], 0.0, 1.0))
