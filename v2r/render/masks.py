"""Which pixels of a view's mask to trust, and the mask grown: image-space operations on (H, W)
bool masks (OpenCV, no torch), shared by the rigid warm-up's silhouettes
(:mod:`v2r.tto.problem`) and elastic ICP's (:mod:`v2r.render.contour`).
"""

from __future__ import annotations

import numpy as np


def robust_valid(mask: np.ndarray, closing_fraction: float) -> np.ndarray:
    """(H, W) bool: pixels whose silhouette is trusted when no ignore mask is given.

    Outside the mask, the pixels that a closing with a disk of ``closing_fraction`` of the
    image width adds (holes and narrow notches, where an instrument may hide the liver)
    are not trusted; everything else is. The mask's own pixels always count, so missing
    coverage inside the mask is penalised fully.
    """
    import cv2

    m = np.asarray(mask, np.uint8)
    d = max(3, int(round(closing_fraction * m.shape[1])) | 1)
    closed = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d)))
    return ~((closed > 0) & (m == 0))


def dilate_mask(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """(H, W) bool: ``mask`` grown by ``radius_px`` pixels (Euclidean distance transform)."""
    import cv2

    if radius_px <= 0:
        return np.asarray(mask, bool)
    outside = cv2.distanceTransform((~np.asarray(mask, bool)).astype(np.uint8), cv2.DIST_L2, 5)
    return outside <= radius_px
