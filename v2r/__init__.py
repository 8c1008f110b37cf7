"""v2r: visibility-aware, landmark-free 3D-2D liver registration (Vis2Reg). Lengths in mm.

The public names below are imported lazily, so ``import v2r`` stays light (no torch,
open3d or scipy until a name that needs them is used).
"""

from __future__ import annotations

from .runtime.lazy import lazy_attributes

_LAZY = {
    # v2r.render.points: differentiable point rasterizer, compositing, visible domain
    "PointFragments": "render.points", "rasterize_points": "render.points", "render_points": "render.points",
    "soft_silhouette": "render.points", "front_depth": "render.points", "alpha_depth": "render.points",
    "splat_alpha": "render.points", "splat_radius": "render.points", "point_spacing": "render.points",
    "downsample_mask": "render.points", "visible_domain": "render.points",
    # v2r.nonrigid.losses: the six Vis2Reg losses
    "LossWeights": "nonrigid.losses", "ViewTerms": "nonrigid.losses", "registration_loss": "nonrigid.losses",
    "chamfer_one_way": "nonrigid.losses", "chamfer_symmetric": "nonrigid.losses", "nearest_neighbors": "nonrigid.losses",
    "silhouette_loss": "nonrigid.losses", "deformation_loss": "nonrigid.losses", "smoothness_loss": "nonrigid.losses",
    "distance_preservation_loss": "nonrigid.losses", "knn_graph": "nonrigid.losses",
}

__all__ = sorted(_LAZY)


__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)
