"""Stage 1's supervision: ground-truth correspondences and the assignment loss.

Only synthetic cases with ``gt/`` are used here. A point of P goes to the world by the
true similarity and the true deformation (interpolated from the vertices); a pair (i, j)
is a positive when p_i and q_j are mutual nearest neighbours closer than ``pos_radius``;
a point of P with no observation within ``neg_radius`` (the unseen liver) belongs to the
dustbin, and so does an observation with no model point within it (an outlier); points in
between are left out of the loss. The loss is SuperGlue's negative log-likelihood of the
log assignment: the mean over positives plus the means over the two dustbin sets.
Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from .inputs import NetworkInputs, interpolation_weights


@dataclass(frozen=True, eq=False)
class Correspondences:
    """pairs: (K, 2) int64 (index into P, index into Q); model_unmatched: (N_P,) bool;
    obs_unmatched: (N_Q,) bool; model_world: (N_P, 3) P under the ground truth, world mm."""

    pairs: np.ndarray
    model_unmatched: np.ndarray
    obs_unmatched: np.ndarray
    model_world: np.ndarray


def model_points_world(x: NetworkInputs, preop_vertices: np.ndarray, gt) -> np.ndarray:
    """(N_P, 3) P under the true similarity and deformation, world mm. gt: :class:`v2r.io.case.GroundTruth`."""
    tf = gt.transform
    verts = np.asarray(preop_vertices, dtype=np.float64)
    # The deformation in the preop frame at the vertices, carried to P by inverse distances.
    disp = tf.inverse().apply(gt.deformed) - verts
    idx, w = interpolation_weights(verts, x.model_points, k=3)
    return tf.apply(x.model_points + (disp[idx] * w[..., None]).sum(1))


def gt_correspondences(x: NetworkInputs, preop_vertices: np.ndarray, gt, pos_radius: float,
                       neg_radius: float) -> Correspondences:
    """Positives and dustbin sets of one case (radii in mm, pos_radius <= neg_radius)."""
    w = model_points_world(x, preop_vertices, gt)
    q = x.obs_points
    d_q, near_p = cKDTree(w).query(q)  # each observation's nearest model point
    d_p, near_q = cKDTree(q).query(w)  # each model point's nearest observation
    j = np.arange(len(q))
    mutual = (near_q[near_p] == j) & (d_q < pos_radius)
    pairs = np.stack([near_p[mutual], j[mutual]], 1).astype(np.int64)
    return Correspondences(pairs, d_p > neg_radius, d_q > neg_radius, w)


def assignment_loss(log_assignment: torch.Tensor, pairs: torch.Tensor, model_unmatched: torch.Tensor,
                    obs_unmatched: torch.Tensor) -> torch.Tensor:
    """SuperGlue's loss on a (N_P + 1, N_Q + 1) log assignment (scalar, nats).

    −mean log Z_ij over the positive pairs (K, 2) − mean log Z_i,dustbin over
    model_unmatched (N_P,) bool − mean log Z_dustbin,j over obs_unmatched (N_Q,) bool;
    an empty set contributes nothing.
    """
    terms = []
    if len(pairs):
        terms.append(-log_assignment[pairs[:, 0], pairs[:, 1]].mean())
    if model_unmatched.any():
        terms.append(-log_assignment[:-1, -1][model_unmatched].mean())
    if obs_unmatched.any():
        terms.append(-log_assignment[-1, :-1][obs_unmatched].mean())
    if not terms:
        return log_assignment.sum() * 0.0
    return torch.stack(terms).sum()


def match_precision(model_world: np.ndarray, obs_points: np.ndarray, model_idx: np.ndarray,
                    obs_idx: np.ndarray, radius: float) -> float:
    """Fraction of matches (model_idx, obs_idx) whose two points lie within ``radius`` mm
    of each other under the ground truth (nan for no matches)."""
    if len(model_idx) == 0:
        return float("nan")
    d = np.linalg.norm(model_world[model_idx] - obs_points[obs_idx], axis=1)
    return float((d < radius).mean())
