"""v2r: visibility-aware, landmark-free 3D-2D liver registration (Vis2Reg). Lengths in mm.

The public names below are imported lazily, so ``import v2r`` stays light (no torch,
open3d or scipy until a name that needs them is used).
"""

from __future__ import annotations

from .lazy import lazy_attributes

_LAZY = {
    # v2r.render: differentiable point rasterizer, compositing, visible domain
    "PointFragments": "render", "rasterize_points": "render", "render_points": "render",
    "soft_silhouette": "render", "front_depth": "render", "alpha_depth": "render",
    "splat_alpha": "render", "splat_radius": "render", "point_spacing": "render",
    "downsample_mask": "render", "visible_domain": "render",
    # v2r.losses: the six Vis2Reg losses
    "LossWeights": "losses", "ViewTerms": "losses", "registration_loss": "losses",
    "chamfer_one_way": "losses", "chamfer_symmetric": "losses", "nearest_neighbors": "losses",
    "silhouette_loss": "losses", "deformation_loss": "losses", "smoothness_loss": "losses",
    "distance_preservation_loss": "losses", "knn_graph": "losses",
}

__all__ = sorted(_LAZY)


__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)
