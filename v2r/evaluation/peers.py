"""A peer a user would pick instead of v2r's TTO: non-rigid Coherent Point Drift (Myronenko &
Song 2010) from the same rigid seed, with the ``pycpd`` package (``pip install v2r[bench]``).

CPD moves the posed preop vertices (a Gaussian mixture) onto the merged observed cloud with
a motion-coherence (Gaussian-kernel) regulariser; it knows nothing of visibility, so the
unseen liver is carried only by the kernel. Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class CPDSettings:
    """pycpd's DeformableRegistration on the posed preop vertices.

    alpha: regularisation weight (λ in the paper); beta_mm: width of the coherence kernel,
    mm (pycpd works in the data's units); w: outlier weight of the uniform component;
    max_points: model vertices and observed points kept (CPD's memory is N x M);
    max_iterations, tolerance: pycpd's stopping rule.
    """

    alpha: float = 2.0
    beta_mm: float = 40.0
    w: float = 0.05
    max_points: int = 1200
    max_iterations: int = 60
    tolerance: float = 1e-4
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        # pycpd holds several N x M float64 matrices: 24000 x 4000 points took over 4 GB and 90 s
        # (the old bound, 100000, would be ~100 GB); 10000 is 8 x the default. A tolerance
        # never met runs max_iterations to the end: 1e9 would run for days, 10000 is 160 x the default
        "alpha": "(0, inf)", "beta_mm": "(0, inf)", "w": "[0, 1)", "max_points": "[3, 10000]",
        "max_iterations": "[1, 10000]", "tolerance": "(0, inf)"
    }


class CPDFit(NamedTuple):
    """warped: (V, 3) world mm. displacement_at: Δ at any preop points, (N, 3) mm -> (N, 3)
    mm, preop frame: CPD's kernel interpolant G(T(x), Y) W (a world-frame motion) taken back
    through the seed's rotation and scale, so ``T(x + Δ(x)) = T(x) + G W``."""

    warped: np.ndarray
    displacement_at: Callable[[np.ndarray], np.ndarray]


def fit_cpd(case, seed_transform, settings: CPDSettings = CPDSettings(), seed: int = 0) -> np.ndarray:
    """(V, 3) world mm: the seed-posed preop vertices moved by CPD onto ∪ Q_v (:func:`fit_cpd_field`)."""
    return fit_cpd_field(case, seed_transform, settings, seed).warped


def fit_cpd_field(case, seed_transform, settings: CPDSettings = CPDSettings(), seed: int = 0) -> CPDFit:
    """CPD from the seed: the warped vertices and the displacement anywhere.

    The displacement found at a subset of vertices is carried to the others (and to any
    point inside the liver) by the same Gaussian kernel CPD uses (its own interpolant,
    G(x, y) W).
    """
    try:
        from pycpd import DeformableRegistration
    except ImportError:
        raise InputError(None, "the CPD peer needs pycpd: pip install 'v2r[bench]'") from None
    rng = np.random.default_rng(seed)
    posed = seed_transform.apply(case.preop.vertices)
    obs = np.concatenate([v.points_world for v in case.views])
    if len(obs) > settings.max_points:
        obs = obs[np.sort(rng.choice(len(obs), settings.max_points, replace=False))]
    idx = np.arange(len(posed))
    if len(idx) > settings.max_points:
        idx = np.sort(rng.choice(len(idx), settings.max_points, replace=False))
    y = posed[idx]
    reg = DeformableRegistration(X=obs, Y=y, alpha=settings.alpha, beta=settings.beta_mm, w=settings.w,
                                 max_iterations=settings.max_iterations, tolerance=settings.tolerance)
    reg.register()
    # pycpd's own transform_point_cloud(Y) reuses G(Y, Y) and so only serves the fitted
    # points; the other vertices get the same kernel's interpolant G(x, Y) W.
    from scipy.spatial.distance import cdist

    w = np.asarray(reg.W)
    tf = seed_transform

    def motion(world: np.ndarray) -> np.ndarray:
        return np.exp(-cdist(world, y, "sqeuclidean") / (2.0 * settings.beta_mm**2)) @ w

    def displacement_at(points: np.ndarray) -> np.ndarray:
        return motion(tf.apply(points)) @ tf.rotation / tf.scale

    return CPDFit(posed + motion(posed), displacement_at)
