"""Test-time optimisation (TTO): the deformation fitted to one case.

One home per piece: :mod:`.settings` (``TTOSettings``, no torch), :mod:`.parts` (what is
optimised), :mod:`.problem` (the views, the surface samples and the loss), :mod:`.fit`
(the loop, ``fit_tto`` → ``TTOResult``).

Starting at the rigid seed, a bounded rigid refinement (rotation, translation, log-scale),
optional per-view depth corrections and the deformation Δ are optimised against the
visibility-aware losses, views rendered at a low working resolution:

1. rigid warm-up: deformation and its regularisers frozen, the data terms move the pose
   (and the depth corrections);
2. joint: everything, AdamW with a cosine schedule, gradient clipping (SIREN with
   ω₀ = 30 can diverge without it), early stopping on a loss plateau.

The paper's configuration is one point of :class:`TTOSettings` (``pipelines/research/vis2reg-paper.toml``).
Beyond it, measured on realistic partial views (``docs/tto.md``):

- ``deformation = "nodes"``: Δ is the displacement of the nodes of a coarse linear-elastic
  model of the preop liver (:mod:`v2r.nonrigid.elastic`), interpolated to the surface, penalised
  by its elastic energy, so the unseen liver follows the seen part physically;
- ``data_term = "plane"``: observation → model distances along the model's normals with
  a robust kernel (``robust_mm``), free of the point-to-point Chamfer's floor at the
  vertex spacing, which drags vertices tangentially;
- ``depth_scale`` / ``depth_tilt``: each view's cloud gets a bounded scale (relative to the others:
  the liver's scale carries the common part) and optionally a tilt, so biased monocular
  depth stops pulling the surface;
- ``silhouette = "robust"``: pixels that may hide the liver (``ignore.png``, or without it
  the holes and notches that a morphological closing fills) are left out of Lsil.

The best iterate is kept; a NaN loss or an exploding Δ stops the fit at the best iterate
and says so. Everything is seeded: the same case, settings and seed give the same result
(bit-identical with ``torch.set_num_threads(1)``). Lengths in mm.
"""

from ..runtime.lazy import lazy_attributes
from .settings import (DATA_TERMS, DEFORMATIONS, DEPTH_SCALES, POSE_FROM, POSE_PRIOR_FROM, SILHOUETTES,
                       TTOSettings)

__getattr__, __dir__ = lazy_attributes(__name__, {
    "fit_tto": "fit", "TTOResult": "fit",
    "Problem": "problem", "ViewTarget": "problem", "prepare_views": "problem", "view_terms": "problem",
    "elastic_settings": "problem",
    "sample_normals": "problem",
    "rank_poses": "start", "PoseRanking": "start", "choose_start": "start",
    "RigidRefinement": "parts", "DepthCalibration": "parts", "Deformation": "parts",
    "axis_angle_to_matrix": "parts", "to_camera": "parts", "sparse_torch": "parts",
})

__all__ = ["TTOSettings", "DEFORMATIONS", "DATA_TERMS", "DEPTH_SCALES", "SILHOUETTES", "POSE_FROM",
           "POSE_PRIOR_FROM", "fit_tto", "TTOResult", "Problem", "ViewTarget", "prepare_views", "view_terms",
           "elastic_settings", "sample_normals", "rank_poses", "PoseRanking", "choose_start", "RigidRefinement",
           "DepthCalibration", "Deformation", "axis_angle_to_matrix", "to_camera", "sparse_torch"]
