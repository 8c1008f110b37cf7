"""Silhouette agreement of a posed mesh with the views' masks, at a low working resolution.

Used to choose between near-tied rigid hypotheses: the masks are an independent cue from
the clouds the hypotheses were fitted to. Ray-cast (exact), ``view.ignore`` skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Camera
from ..evaluation.metrics import dice, silhouette


@dataclass(frozen=True, eq=False)
class LowResView:
    """A view's camera, mask and valid pixels resampled so its longer side is ``max_side`` px."""

    camera: Camera
    mask: np.ndarray
    valid: np.ndarray


def _resample(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool → area-averaged fraction (h, w) float in [0, 1]."""
    import cv2

    return cv2.resize(mask.astype(np.float32), (size[1], size[0]), interpolation=cv2.INTER_AREA)


def low_res_views(views, max_side: int) -> tuple[LowResView, ...]:
    """Masks at ``max_side`` px: liver where most of a pixel is liver; a pixel touched by
    ``ignore`` stays unknown, so instrument borders never count against a hypothesis."""
    out = []
    for v in views:
        cam = v.camera.scaled_to(max_side)
        size = cam.size
        mask = _resample(v.mask, size) >= 0.5
        valid = np.ones(size, bool) if v.ignore is None else _resample(v.ignore, size) <= 0.0
        out.append(LowResView(cam, mask, valid))
    return tuple(out)


def silhouette_agreement(vertices: np.ndarray, faces: np.ndarray, views: tuple[LowResView, ...]) -> list[float]:
    """Per-view Dice of the ray-cast silhouette of a world-frame mesh (vertices (V, 3) mm)
    against the low-resolution masks, ignored pixels skipped."""
    return [dice(silhouette(vertices, faces, v.camera), v.mask, v.valid) for v in views]
