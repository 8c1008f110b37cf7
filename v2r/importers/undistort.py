"""Lens undistortion of a captured frame to an ideal pinhole camera (OpenCV).

The ideal camera keeps the calibrated K and the image size, so its pixel (u, v) sees
the ray that K assigns to (u, v); each of its pixels takes the value of the captured
pixel where the lens put that ray (``cv2.initUndistortRectifyMap``). The image is
interpolated bilinearly; the mask and the depth nearest-neighbour, since blending a
liver edge or two depths invents values. Depth is along z, which undistortion leaves
unchanged (it moves pixels, not points). Ideal pixels whose ray falls outside the
captured image are unknown, and are returned as ``outside`` for ``ignore.png``; so are
those beyond the radius where the radial model folds back (a calibration with k3 < 0,
such as the P2ILF laparoscope's, maps rays past ~1.05 normalized radius onto pixels that
nearer rays already own; sampling them would mirror the image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import Camera


@dataclass(frozen=True, eq=False)
class UndistortMap:
    """For each ideal pixel (H, W), where to sample the captured image (float32 pixels),
    and which ideal pixels lie past the fold of the radial model (bool)."""

    map_u: np.ndarray
    map_v: np.ndarray
    folded: np.ndarray

    @property
    def outside(self) -> np.ndarray:
        """(H, W) bool: ideal pixels with no trustworthy source (off the captured image, or folded)."""
        h, w = self.map_u.shape
        inside = (self.map_u >= -0.5) & (self.map_u <= w - 0.5) & (self.map_v >= -0.5) & (self.map_v <= h - 0.5)
        return ~inside | self.folded


def _coefficients(distortion: np.ndarray) -> np.ndarray:
    """The 8 rational-model coefficients k1 k2 p1 p2 k3 k4 k5 k6 (missing ones 0)."""
    d = np.zeros(8)
    d[: min(8, len(distortion))] = np.asarray(distortion, dtype=np.float64)[:8]
    return d


def fold_radius(distortion: np.ndarray, r_max: float) -> float:
    """The normalized radius (unitless, <= r_max) up to which the radial distortion
    r -> r (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6) keeps increasing."""
    k1, k2, _, _, k3, k4, k5, k6 = _coefficients(distortion)
    r = np.linspace(0.0, r_max, 4097)
    r2 = r * r
    rd = r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    falling = np.nonzero(np.diff(rd) <= 0)[0]
    return float(r[falling[0]]) if len(falling) else float("inf")


def undistort_map(camera: Camera, distortion: np.ndarray) -> UndistortMap:
    """The map from the ideal pinhole ``camera`` (same K and size) to the captured pixels.

    distortion: (n,) OpenCV coefficients k1, k2, p1, p2[, k3[, k4, k5, k6]].
    """
    import cv2

    from ..geometry.camera import pixel_grid

    k = camera.K
    mu, mv = cv2.initUndistortRectifyMap(k, np.asarray(distortion, dtype=np.float64), None, k,
                                         (camera.width, camera.height), cv2.CV_32FC1)
    uv = pixel_grid(camera)
    r = np.hypot((uv[..., 0] - camera.cx) / camera.fx, (uv[..., 1] - camera.cy) / camera.fy)
    return UndistortMap(mu, mv, r >= fold_radius(distortion, float(r.max()) + 1e-6))


def remap(m: UndistortMap, img: np.ndarray, nearest: bool) -> np.ndarray:
    """Resample a captured image (H, W[, C]) onto the ideal pixels; 0 outside."""
    import cv2

    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    out = cv2.remap(np.ascontiguousarray(img), m.map_u, m.map_v, interp, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0)
    return out


def undistort_frame(m: UndistortMap, mask: np.ndarray, depth: np.ndarray, image: np.ndarray | None):
    """(mask (H, W) bool, depth (H, W) float32 mm, image (H, W, 3) uint8 or None) on the ideal pixels."""
    mask_u = remap(m, mask.astype(np.uint8), nearest=True) > 0
    depth_u = remap(m, depth.astype(np.float32), nearest=True)
    image_u = None if image is None else remap(m, image, nearest=False)
    return mask_u, depth_u, image_u
