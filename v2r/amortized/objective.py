"""Stage 2's self-supervised objective: the six visibility-aware losses, as TTO computes them.

For one case and its rigid seed, the network's Δ warps the preop surface samples; each view
is rendered by the differentiable rasterizer, its visible domain back-projected, and the
terms combined by :func:`v2r.losses.registration_loss`, with the same functions and the
same settings (:class:`v2r.tto.TTOSettings`: samples, resolution, splats, gate, data term,
robust scale, weights, kNN) as :func:`v2r.tto.fit_tto`'s loop (:func:`v2r.tto.view_terms`).
TTO's per-case extras (per-view depth calibration, the elastic prior, the rigid anchoring
of Δ) are per-case parameters or priors and are not part of the network's objective.
Nothing here reads ground truth. Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..field import remove_rigid_part, rigid_part, warp
from ..losses import knn_graph, registration_loss
from ..render import point_spacing
from ..transform import Similarity
from ..tto import TTOSettings, ViewTarget, prepare_views, sample_normals, surface_samples, view_terms
from .inputs import NetworkInputs, interpolation_weights
from .network import TensorInputs, Vis2RegNet, as_tensors


@dataclass(frozen=True, eq=False)
class CaseObjective:
    """Everything the objective of one case needs, computed once.

    tensors: the network inputs. pose: the rigid seed (preop → world) and its tensors
    scale (), rotation (3, 3), translation (3,). points: (N, 3) preop surface samples, mm;
    normals: (N, 3) their outward unit normals posed by the seed's rotation (world); knn:
    (N, k) their graph; spacing: their spacing at the seed's scale, mm; interp: P → points
    inverse-distance weights; targets: the views at the working resolution.
    """

    tensors: TensorInputs
    pose: Similarity
    scale: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    knn: torch.Tensor
    spacing: float
    interp: tuple[torch.Tensor, torch.Tensor]
    targets: list[ViewTarget]


def prepare_objective(case, inputs: NetworkInputs, pose: Similarity, k: int, tto: TTOSettings,
                      seed: int = 0) -> CaseObjective:
    """The objective of ``case`` at the seed ``pose``; ``seed`` draws the surface samples and
    the observed points kept per view exactly as :func:`v2r.tto.fit_tto` does."""
    rng = np.random.default_rng(seed)
    verts, faces = np.asarray(case.preop.vertices, dtype=np.float64), np.asarray(case.preop.faces)
    x_np, bary = surface_samples(verts, faces, tto.max_points, seed)
    spacing = point_spacing(x_np) * pose.scale
    targets = prepare_views(case, tto, rng, spacing * tto.splat_scale, pose.apply(x_np))
    idx, w = interpolation_weights(inputs.model_points, x_np)
    rotation = torch.as_tensor(pose.rotation, dtype=torch.float32)
    return CaseObjective(
        as_tensors(inputs, k), pose, torch.tensor(pose.scale, dtype=torch.float32), rotation,
        torch.as_tensor(pose.translation, dtype=torch.float32), torch.as_tensor(x_np, dtype=torch.float32),
        sample_normals(verts, faces, bary) @ rotation.T, knn_graph(x_np, tto.knn), spacing,
        (torch.from_numpy(idx), torch.from_numpy(w)), targets)


def rigid_displacement(delta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The best-fitting small rigid motion of a displacement field, as a field: (N, 3) mm
    ``t + ω × (x − c)`` (see :func:`v2r.field.rigid_part`)."""
    return delta - remove_rigid_part(delta, x, *rigid_part(delta, x))


def self_supervised_loss(net: Vis2RegNet, obj: CaseObjective, tto: TTOSettings, rigid_only: bool = False):
    """(total, {term: value}, Δ (N, 3) mm) of the network's field on one case.

    rigid_only: Δ replaced by its best-fitting rigid motion (the rigid warm-up: the network
    first learns to correct the seed's pose, as TTO's warm-up moves the pose before the field).
    """
    f = net.registration_features(obj.tensors, obj.pose)
    delta = net.displacement(obj.tensors, f, obj.points, obj.interp, obj.pose)
    if rigid_only:
        delta = rigid_displacement(delta, obj.points)
    world = warp(obj.points, delta, obj.scale, obj.rotation, obj.translation)
    views = view_terms(world, obj.targets, tto, obj.spacing, obj.normals)
    total, terms = registration_loss(views, obj.points, delta, obj.knn, tto.weights, tto.symmetric_l3d,
                                     tto.data_term, tto.robust_mm)
    return total, terms, delta
