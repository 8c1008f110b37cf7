"""Stage 2's objective: the six visibility-aware losses, as TTO computes them, and, where
the training cases keep their ground truth, a supervised term on the field.

For one case and its rigid seed, the network's Δ warps the preop surface samples; each view
is rendered by the differentiable rasterizer, its visible domain back-projected, and the
terms combined by :func:`v2r.nonrigid.losses.registration_loss`, with the same functions and the
same settings (:class:`v2r.tto.TTOSettings`: samples, resolution, splats, gate, data term,
robust scale, weights, kNN) as :func:`v2r.tto.fit_tto`'s loop (:func:`v2r.tto.view_terms`).
TTO's per-case extras (per-view depth calibration, the elastic prior, the rigid anchoring
of Δ) are per-case parameters or priors and are not part of the network's objective.

The supervised term (:func:`field_loss`'s ``truth_weight``; off in the paper's recipe) is
the mean distance, mm, from the warped surface samples to their true world positions, the
surface TRE the benchmarks report. The self-supervised losses see only what a registration
sees; only this term reads the ground truth, given to :func:`prepare_objective` apart from
the case. Lengths in mm.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from ..nonrigid.field import remove_rigid_part, rigid_part, warp
from ..nonrigid.losses import knn_graph, registration_loss
from ..render.points import point_spacing
from ..geometry.transform import Similarity, turned_about
from ..geometry.sampling import surface_samples
from ..tto import TTOSettings, ViewTarget, prepare_views, sample_normals, view_terms
from .inputs import NetworkInputs, interpolation_weights
from .network import TensorInputs, Vis2RegNet, as_tensors


@dataclass(frozen=True, eq=False)
class CaseObjective:
    """Everything the objective of one case needs, computed once.

    tensors: the network inputs. pose: the rigid seed (preop → world) and its tensors
    scale (), rotation (3, 3), translation (3,). points: (N, 3) preop surface samples, mm;
    normals: (N, 3) their outward unit normals posed by the seed's rotation (world); knn:
    (N, k) their graph; spacing: their spacing at the seed's scale, mm; interp: P → points
    inverse-distance weights; targets: the views at the working resolution. truth: (N, 3)
    the samples' true world positions, mm, or None (no ground truth given).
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
    truth: torch.Tensor | None = None


def prepare_objective(case, inputs: NetworkInputs, pose: Similarity, k: int, tto: TTOSettings,
                      seed: int = 0, gt=None) -> CaseObjective:
    """The objective of ``case`` at the seed ``pose``; ``seed`` draws the surface samples and
    the observed points kept per view exactly as :func:`v2r.tto.fit_tto` does. gt: the
    case's :class:`v2r.io.case.GroundTruth`, for the supervised term (None: none)."""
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
        (torch.from_numpy(idx), torch.from_numpy(w)), targets,
        None if gt is None else torch.as_tensor(bary @ np.asarray(gt.deformed, dtype=np.float64), dtype=torch.float32))


def jittered(obj: CaseObjective, rng: np.random.Generator, max_deg: float, max_mm: float) -> CaseObjective:
    """``obj`` at a seed pose turned about the posed liver's centre by a random rotation (a
    uniform axis, an angle uniform in [0, max_deg]) and shifted by a random translation
    (uniform in the ball of radius max_mm). The views and the truth stay: training on it
    teaches the field to undo a pose error from the data rather than to remember the case."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    shift = rng.normal(size=3)
    shift *= max_mm * rng.random() ** (1 / 3) / np.linalg.norm(shift)
    turned = turned_about(obj.pose, axis * np.radians(max_deg) * rng.random(), obj.tensors.centre.double().numpy())
    pose = Similarity(turned.scale, turned.rotation, turned.translation + shift)
    rotation = torch.as_tensor(pose.rotation, dtype=torch.float32)
    turn = rotation @ obj.rotation.T
    return dataclasses.replace(obj, pose=pose, rotation=rotation,
                               translation=torch.as_tensor(pose.translation, dtype=torch.float32),
                               normals=obj.normals @ turn.T)


def rigid_displacement(delta: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """The best-fitting small rigid motion of a displacement field, as a field: (N, 3) mm
    ``t + ω × (x − c)`` (see :func:`v2r.nonrigid.field.rigid_part`)."""
    return delta - remove_rigid_part(delta, x, *rigid_part(delta, x))


def field_loss(net: Vis2RegNet, obj: CaseObjective, tto: TTOSettings, rigid_only: bool = False,
               self_weight: float = 1.0, truth_weight: float = 0.0):
    """(total, {term: value}, Δ (N, 3) mm) of the network's field on one case.

    total = self_weight × the six losses + truth_weight × ``truth_mm``, the mean distance
    (mm) of the warped samples to ``obj.truth``. The six are not rendered when self_weight
    is 0; ``truth_mm`` is a term wherever ``obj.truth`` is known, and needs it when
    truth_weight > 0.
    rigid_only: Δ replaced by its best-fitting rigid motion (the rigid warm-up: the network
    first learns to correct the seed's pose, as TTO's warm-up moves the pose before the field).
    """
    f = net.registration_features(obj.tensors, obj.pose)
    delta = net.displacement(obj.tensors, f, obj.points, obj.interp, obj.pose)
    if rigid_only:
        delta = rigid_displacement(delta, obj.points)
    world = warp(obj.points, delta, obj.scale, obj.rotation, obj.translation)
    total, terms = world.sum() * 0.0, {}
    if self_weight > 0:
        views = view_terms(world, obj.targets, tto, obj.spacing, obj.normals)
        six, terms = registration_loss(views, obj.points, delta, obj.knn, tto.weights, tto.symmetric_l3d,
                                       tto.data_term, tto.robust_mm)
        total = total + self_weight * six
    if obj.truth is not None:
        terms["truth_mm"] = (world - obj.truth).norm(dim=1).mean()
        if truth_weight > 0:
            total = total + truth_weight * terms["truth_mm"]
    elif truth_weight > 0:
        raise ValueError("truth_weight > 0 needs the case's ground truth (prepare_objective(gt=...))")
    return total, terms, delta
