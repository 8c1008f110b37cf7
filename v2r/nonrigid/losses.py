"""The six Vis2Reg losses, plain torch (autograd). Lengths in mm, squared terms in mm².

- L3D = mean_v CD→(Q_v, Ŵ_v): one-way Chamfer, each observed point to the nearest warped
  model point (squared distance).
- Lvis = mean_v CD(V_v, Q_v): symmetric Chamfer between the visible domain and the
  observation, as PyTorch3D's ``chamfer_distance``: the sum of the two one-way means of
  squared distances.
- Lsil = mean_v [BCE(Ŝ_v, M_v) + DiceLoss(Ŝ_v, M_v)], ignored pixels skipped.
- Ldef = mean_i ‖Δ_i‖²; Lsmooth = mean over kNN edges of ‖Δ_i − Δ_j‖²;
  Ltopo = mean over kNN edges of (‖x̂_i − x̂_j‖ − ‖x_i − x_j‖)², the neighbourhoods of the
  preop cloud built once with :func:`knn_graph`.

Nearest neighbours come from a KD-tree (scipy ``cKDTree``) on detached points; the
distances are recomputed from gathered tensors, so gradients reach both clouds. The
nearest neighbour is piecewise constant in the points, so this is the exact gradient of
the Chamfer distance wherever it is differentiable, and 20-50x faster on CPU than a
brute-force ``cdist`` (``benchmarks/render.py``).

:func:`registration_loss` combines the terms with :class:`LossWeights`, so the test-time
optimiser and the amortized trainer share one definition.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Sequence

import numpy as np
import torch

from .loss_weights import LossWeights
from ..runtime.threads import workers


TERMS = tuple(f.name for f in fields(LossWeights))


def _numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy().astype(np.float64, copy=False)


def nearest_neighbors(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """(N,) int64: index in dst (M, 3) of the nearest point to each of src (N, 3); no gradient."""
    from scipy.spatial import cKDTree

    if len(dst) == 0:
        raise ValueError("nearest_neighbors: dst is empty")
    _, j = cKDTree(_numpy(dst)).query(_numpy(src), k=1, workers=workers())
    return torch.from_numpy(np.asarray(j, dtype=np.int64)).to(src.device)


def geman_mcclure(r2: torch.Tensor, scale_mm: float) -> torch.Tensor:
    """Robust ρ of squared residuals r² (mm²): ``r² c² / (r² + c²)``, ≈ r² for r ≪ c and
    bounded by c², so an outlier pulls no harder than c. scale_mm = c; 0 returns r²."""
    if scale_mm <= 0:
        return r2
    c2 = float(scale_mm) ** 2
    return r2 * c2 / (r2 + c2)


def chamfer_one_way(src: torch.Tensor, dst: torch.Tensor, robust_mm: float = 0.0) -> torch.Tensor:
    """CD→(src, dst) = mean_i min_j ‖src_i − dst_j‖², mm² (scalar).

    src: (N, 3), dst: (M, 3), mm, same frame. Gradients reach both. An empty src gives 0.
    robust_mm > 0 replaces the square by :func:`geman_mcclure` of that scale.
    """
    if len(src) == 0:
        return (src.sum() + dst.sum()) * 0.0
    near = torch.index_select(dst, 0, nearest_neighbors(src, dst))
    return geman_mcclure(((src - near) ** 2).sum(-1), robust_mm).mean()


def point_to_plane_one_way(src: torch.Tensor, dst: torch.Tensor, dst_normals: torch.Tensor,
                           robust_mm: float = 0.0) -> torch.Tensor:
    """mean_i (n_j · (src_i − dst_j))² with j the nearest point of dst to src_i, mm².

    src: (N, 3) observed points; dst: (M, 3) model points; dst_normals: (M, 3) unit model
    normals (no gradient needed), all in one frame, mm. Unlike the point-to-point Chamfer,
    this has no floor at the model's point spacing, so it does not drag model points
    tangentially towards the observations. robust_mm as :func:`chamfer_one_way`.
    """
    if len(src) == 0:
        return (src.sum() + dst.sum()) * 0.0
    j = nearest_neighbors(src, dst)
    r = ((src - torch.index_select(dst, 0, j)) * torch.index_select(dst_normals, 0, j)).sum(-1)
    return geman_mcclure(r * r, robust_mm).mean()


def chamfer_symmetric(a: torch.Tensor, b: torch.Tensor, robust_mm: float = 0.0) -> torch.Tensor:
    """CD(a, b) = CD→(a, b) + CD→(b, a), mm² (PyTorch3D's ``chamfer_distance``, mean
    reduction). a: (N, 3), b: (M, 3), both non-empty. robust_mm as :func:`chamfer_one_way`."""
    return chamfer_one_way(a, b, robust_mm) + chamfer_one_way(b, a, robust_mm)


def silhouette_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None,
                    eps: float = 1e-6) -> torch.Tensor:
    """BCE(Ŝ, M) + DiceLoss(Ŝ, M) over the valid pixels (scalar).

    pred: (H, W) soft silhouette in [0, 1]. target: (H, W) mask, bool or float coverage in
    [0, 1] (a downsampled mask). valid: (H, W) bool or float weight in [0, 1], or None:
    pixels with weight 0 (the case's ignore mask) are skipped, fractional weights count
    fractionally. BCE is the weighted mean of −[M log Ŝ + (1 − M) log(1 − Ŝ)] with Ŝ
    clamped to [eps, 1 − eps]; DiceLoss = 1 − (2 Σ w Ŝ M + eps) / (Σ w Ŝ + Σ w M + eps).
    """
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    m = torch.as_tensor(target, device=pred.device).to(pred.dtype)
    w = torch.ones_like(pred) if valid is None else \
        torch.as_tensor(valid, device=pred.device).to(pred.dtype).reshape(pred.shape)
    s = pred.clamp(eps, 1.0 - eps)
    bce = -(m * torch.log(s) + (1.0 - m) * torch.log1p(-s))
    wsum = w.sum()
    if wsum <= 0:
        return pred.sum() * 0.0
    bce = (w * bce).sum() / wsum
    dice = 1.0 - (2.0 * (w * pred * m).sum() + eps) / ((w * pred).sum() + (w * m).sum() + eps)
    return bce + dice


def deformation_loss(delta: torch.Tensor) -> torch.Tensor:
    """Ldef = mean_i ‖Δ_i‖², mm². delta: (N, 3) displacements, mm."""
    return (delta**2).sum(-1).mean()


def knn_graph(points, k: int = 8) -> torch.Tensor:
    """(N, k) int64: the k nearest neighbours of each point, itself excluded, nearest first.

    points: (N, 3) mm (numpy or torch), N > k. Build it once on the preop cloud.
    """
    from scipy.spatial import cKDTree

    p = _numpy(points) if isinstance(points, torch.Tensor) else np.asarray(points, np.float64)
    if len(p) <= k:
        raise ValueError(f"knn_graph needs more than k = {k} points, got {len(p)}")
    # k + 1 with the point itself first; coincident points may swap with it, so drop
    # self explicitly rather than column 0.
    _, j = cKDTree(p).query(p, k=k + 1)
    j = np.asarray(j, np.int64)
    own = j == np.arange(len(p))[:, None]
    drop = np.where(own.any(1), own.argmax(1), k)
    keep = np.ones_like(j, bool)
    keep[np.arange(len(p)), drop] = False
    return torch.from_numpy(j[keep].reshape(len(p), k))


def _edges(x: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
    """(N, k, 3): x_j − x_i over the kNN edges."""
    knn = knn.to(x.device)
    return torch.index_select(x, 0, knn.reshape(-1)).view(*knn.shape, 3) - x[:, None, :]


def smoothness_loss(delta: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
    """Lsmooth = mean over kNN edges (i, j) of ‖Δ_i − Δ_j‖², mm².

    delta: (N, 3) mm; knn: (N, k) from :func:`knn_graph` on the preop cloud.
    """
    return (_edges(delta, knn) ** 2).sum(-1).mean()


def distance_preservation_loss(x: torch.Tensor, x_warped: torch.Tensor, knn: torch.Tensor,
                               eps: float = 1e-12) -> torch.Tensor:
    """Ltopo = mean over kNN edges of (‖x̂_i − x̂_j‖ − ‖x_i − x_j‖)², mm².

    x: (N, 3) preop points; x_warped: (N, 3) the same points deformed, in the same frame
    and scale (e.g. x + Δ, before the similarity); knn: (N, k) from :func:`knn_graph`.
    """
    ref = _edges(x, knn).norm(dim=-1)
    # sqrt with an eps: its gradient is infinite for coincident neighbours.
    cur = torch.sqrt((_edges(x_warped, knn) ** 2).sum(-1) + eps)
    return ((cur - ref) ** 2).mean()


@dataclass(frozen=True, eq=False)
class ViewTerms:
    """One view's inputs to the data terms, all in this view's camera frame (mm) and at
    the working resolution (h, w).

    model: (N, 3) the warped model cloud Ŵ_v. observed: (M, 3) the observed cloud Q_v.
    visible: (P, 3) the visible domain V_v (:func:`v2r.render.points.visible_domain`), may be empty.
    silhouette: (h, w) rendered soft silhouette Ŝ_v. mask: (h, w) the liver mask M_v
    (bool or float coverage). valid: (h, w) bool / float weight, or None (all pixels).
    model_normals: (N, 3) unit normals of ``model`` (for the point-to-plane data term), or None.
    """

    model: torch.Tensor
    observed: torch.Tensor
    visible: torch.Tensor
    silhouette: torch.Tensor
    mask: torch.Tensor
    valid: torch.Tensor | None = None
    model_normals: torch.Tensor | None = None


def registration_loss(views: Sequence[ViewTerms], points: torch.Tensor, delta: torch.Tensor,
                      knn: torch.Tensor, weights: LossWeights = LossWeights(),
                      symmetric_3d: bool = False, data_term: str = "point",
                      robust_mm: float = 0.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The Vis2Reg objective: (total, {term name: value}) with the names of :class:`LossWeights`.

    views: the F views' :class:`ViewTerms`. points: (N, 3) preop cloud x; delta: (N, 3)
    its displacement Δ(x), mm; knn: (N, k) :func:`knn_graph` of ``points``.
    symmetric_3d: L3D as the symmetric CD(Q_v, Ŵ_v) (the ``sym-3d`` ablation) instead of
    the one-way CD→(Q_v, Ŵ_v). data_term: "point" (the paper's CD→) or "plane"
    (:func:`point_to_plane_one_way`, needs ``model_normals``). robust_mm: the
    Geman-McClure scale of the residuals of L3D and Lvis (0 = squares, the paper): the
    splat renderer leaves small holes through which the back of the liver shows, and
    their back-projected points sit tens of mm behind Q.

    Lvis averages over the views whose visible domain is non-empty (0 if none is): a view
    that sees nothing of the model has no visible-domain term, and its silhouette term
    already pulls the model into view. The data terms (L3D, Lvis, Lsil) with weight 0 are
    not computed and are reported as 0; the regularisers are always reported.
    """
    if not views:
        raise ValueError("registration_loss needs at least one view")
    if data_term not in ("point", "plane"):
        raise ValueError(f"data_term must be 'point' or 'plane', got {data_term!r}")

    def data(v: ViewTerms) -> torch.Tensor:
        if symmetric_3d:
            return chamfer_symmetric(v.observed, v.model)
        if data_term == "plane":
            return point_to_plane_one_way(v.observed, v.model, v.model_normals, robust_mm)
        return chamfer_one_way(v.observed, v.model, robust_mm)

    zero = delta.sum() * 0.0
    # A data term with weight 0 is skipped (its nearest-neighbour queries and visible
    # domain are most of an iteration's cost) and reported as 0.
    l3d = torch.stack([data(v) for v in views]).mean() if weights.l3d else zero
    vis = [chamfer_symmetric(v.visible, v.observed, robust_mm) for v in views
           if weights.vis and len(v.visible) > 0]
    vis = torch.stack(vis).mean() if vis else zero
    sil = torch.stack([silhouette_loss(v.silhouette, v.mask, v.valid) for v in views]).mean() if weights.sil else zero
    terms = {
        "l3d": l3d,
        "vis": vis,
        "sil": sil,
        "deform": deformation_loss(delta),
        "smooth": smoothness_loss(delta, knn),
        "topo": distance_preservation_loss(points, points + delta, knn),
    }
    total = sum(getattr(weights, name) * terms[name] for name in TERMS)
    return total, terms
