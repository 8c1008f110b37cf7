"""Registering a case with its patient's network (:mod:`v2r.amortized.patient`).

From the FPFH seed's distinct candidate poses, each made metric about the part the views see
(:func:`v2r.rigid.seed.metric_pose`, as the default does), the network corrects the pose and
deforms the liver in one forward pass; the data pick the candidate (the observed points'
trimmed mean distance to the deformed liver) among those the network corrected within its
training range (:func:`candidate_order`). A result the data do not back is flagged, not
returned silently: a candidate that fits about as well tens of degrees away, a correction
beyond what the network was trained on, or a fit that leaves the views far from the surface.
Lengths in mm; deterministic (no randomness beyond ``seed``'s subsampling of the clouds).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..geometry.transform import Similarity
from .patient import PatientNetwork

# The data's trimmed mean distance (mm) beyond which the result is doubtful: a 10-degree
# pose error on a liver leaves its seen patch ~5-10 mm off the views (benchmarks/results/patient-network.md).
DOUBTFUL_FIT_MM = 4.0
# Candidates this far apart (deg) that fit within this ratio of each other: ambiguous.
DISTINCT_DEG = 10.0
AMBIGUOUS_RATIO = 1.15
TRIM = 0.8


@dataclass(frozen=True, eq=False)
class PatientFit:
    """transform: the registered rigid part (metric); u_nodes: (n, 3) the deformation at the
    elastic model's nodes, mm; displacement: (V, 3) at the preop vertices, mm; warped: (V, 3)
    world mm; seconds: the network stage's; record: JSON-ready (candidates' fits, the chosen
    one, the correction); doubts: why the result may be wrong."""

    transform: Similarity
    u_nodes: np.ndarray
    displacement: np.ndarray
    warped: np.ndarray
    seconds: float
    record: dict = field(default_factory=dict)
    doubts: tuple[str, ...] = ()
    displacement_at: Callable | None = None


def observed_points(case, count: int, seed: int = 0) -> np.ndarray:
    """(M, 3) world mm: every view's cloud, subsampled to ``count`` as training did."""
    obs = np.concatenate([v.points_world for v in case.views if len(v.points)] or [np.zeros((0, 3))])
    if len(obs) > count:
        obs = obs[np.sort(np.random.default_rng(seed).choice(len(obs), count, replace=False))]
    return obs


def _fit_score(warped: np.ndarray, obs: np.ndarray) -> float:
    """The observed points' trimmed (``TRIM``) mean distance to the nearest warped vertex, mm."""
    from scipy.spatial import cKDTree

    d = np.sort(cKDTree(warped).query(obs)[0])
    return float(d[: max(1, int(TRIM * len(d)))].mean())


def distinct_poses(seed_result, limit: int = 3) -> list[Similarity]:
    """The seed's pose and its candidates at least DISTINCT_DEG from every one kept, at most ``limit``."""
    from ..geometry.transform import rotation_angle_deg

    poses = [seed_result.transform]
    for c in getattr(seed_result, "candidates", ()):
        if len(poses) >= limit:
            break
        if all(rotation_angle_deg(c.transform.rotation, p.rotation) >= DISTINCT_DEG for p in poses):
            poses.append(c.transform)
    return poses


def candidate_order(fits_mm: list[float], turned_deg: list[float], max_deg: float) -> list[int]:
    """The candidates best first: those the network turned by at most ``max_deg`` (the seed
    error it was trained to correct) before the others, then by the data's fit (mm).

    Beyond its training range the network extrapolates, and its deformation can take up a
    wrong pose: from an FPFH candidate flipped 176° on a sofa-liver2 test case it turned 17°
    and deformed the liver by 26 mm to fit the views better (2.4 mm) than from the sound seed,
    which it turned 10° (3.1 mm), ending 173° off."""
    return sorted(range(len(fits_mm)), key=lambda i: (turned_deg[i] > max_deg, fits_mm[i]))


def patient_fit(case, pn: PatientNetwork, seed_result, seed: int = 0, passes: int = 2,
                refine_iters: int = 4) -> PatientFit:
    """The network's pose and deformation of ``case`` from the seed's candidates (see the
    module doc). passes: forward passes per candidate, each from the previous pass's pose
    (the deformation is the last pass's); refine_iters: Gauss-Newton steps of the data on
    the pose and the modes under this liver's prior after them (:func:`v2r.amortized.patient.modal_refine`)."""
    from scipy.spatial import cKDTree

    from ..geometry.transform import rotation_angle_deg
    from ..rigid.seed import metric_pose

    t0 = time.perf_counter()
    obs = observed_points(case, int(pn.meta["settings"]["obs_points"]), seed)
    tree = cKDTree(obs)
    x = pn.preop.vertices
    tried = []
    for start in distinct_poses(seed_result):
        pose = metric_pose(case, start)
        for _ in range(passes):
            pose, alpha = pn.predict(obs, tree, pose)
        pose, alpha = pn.refine(obs, pose, alpha, refine_iters)
        u, disp = pn.deformation(alpha)
        warped = pose.apply(x + disp)
        tried.append((_fit_score(warped, obs), pose, u, disp, warped, start,
                      float(rotation_angle_deg(pose.rotation, start.rotation))))
    max_deg = float(pn.meta["settings"]["max_deg"])  # the seed error it was trained to correct
    order = candidate_order([t[0] for t in tried], [t[6] for t in tried], max_deg)
    score, pose, u, disp, warped, start, turned = tried[order[0]]
    doubts = []
    if turned > max_deg:
        doubts.append(f"the patient network turned the seed by {turned:.0f} deg, beyond the "
                      f"{max_deg:g} deg it was trained to correct")
    if score > DOUBTFUL_FIT_MM:
        doubts.append(f"the views lie {score:.1f} mm (trimmed mean) from the liver the patient network "
                      f"registered (doubtful beyond {DOUBTFUL_FIT_MM:g} mm)")
    if len(order) > 1:
        other = tried[order[1]]
        apart = float(rotation_angle_deg(other[1].rotation, pose.rotation))
        if apart >= DISTINCT_DEG and other[0] <= AMBIGUOUS_RATIO * score:
            doubts.append(f"another seed candidate {apart:.0f} deg away fits the views about as well "
                          f"({other[0]:.2f} mm against {score:.2f} mm)")
    record = {"candidates": [{"fit_mm": t[0], "turned_deg": t[6]} for t in tried],
              "chosen": int(order[0]), "fit_mm": score, "turned_deg": turned,
              "max_displacement_mm": float(np.linalg.norm(disp, axis=1).max()), "passes": passes,
              "refine_iters": refine_iters}
    field_at = None
    if pn.model is not None:
        from ..nonrigid.elastic import node_field

        field_at = node_field(pn.model, u)
    return PatientFit(pose, u, disp, warped, time.perf_counter() - t0, record, tuple(doubts), field_at)
