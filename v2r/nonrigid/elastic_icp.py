"""Elastic ICP: the deformation of the seen liver carried into the unseen one by the
linear-elastic model, solved by Gauss-Newton on the observed clouds (issue 12).

The pose and the per-view depth corrections come from the fit before it (the TTO's rigid
warm-up in the default pipeline: silhouettes and clouds); this stage then finds the node
displacements ``u`` of :class:`v2r.nonrigid.elastic.ElasticModel` that minimise

    ½ uᵀ K u  +  ½ β k0 Σ_i c_i ρ( n_i · (y_i − q_i) )  [ + ½ λ β k0 m |p − p₀|²_P ]

over the observed points q_i of every view (with the fit's per-view depth corrections;
c_i ≤ 1 scales a dense view's springs down so that it weighs as ``data_points`` points),
each against its nearest front-facing model point y_i = T(x_i + (S u)_i) with outward
normal n_i, ρ a Geman-McClure kernel (iteratively reweighted least squares), k0 the mean
diagonal of K and β the data stiffness relative to it. The displacement's rigid part over
the preop vertices is held at zero (the convention of the ground truth and of
:func:`v2r.nonrigid.elastic.elastic_solve`), so the pose alone carries rigid motion.

The pose. ``pose = "held"`` keeps it where the fit before left it. ``pose = "prior"`` moves
it too (the bracket above): a small rigid motion p of the liver is solved with ``u`` in each
step, under a prior centred on the start pose p₀ (the seed, or ``--init``) with precision P
(:func:`pose_prior_matrix`; m the matched points' total weight Σ c_i). A rigid motion costs the elastic energy
nothing, so with no prior at all the pose takes up the seen patch's own motion. The default
prior is weak and split about the views' mean line of sight: it holds a tilt out of the image
(which the partial surface cannot tell from deformation) more than a turn in it (which the
silhouettes show), holds a shift across it, and leaves the depth direction (where a depth
bias moves the liver) to the data (measured in ``docs/tto.md``). Each step is one sparse
symmetric positive-definite factorisation; the correspondences are re-found after every
step, like ICP. Lengths in mm. The solve is numpy and scipy; the module imports without
torch, so ``pipeline.py`` can hold its settings.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from ..runtime.threads import workers
from ..geometry.transform import Similarity, pose_change

DEPTH_FROM = ("fit", "none")
POSES = ("held", "prior")
PRIOR_CENTRES = ("start", "warmup")
DEPTH_MODELS = ("held", "solve")
ROBUST_SCALES = ("fixed", "view")
SILHOUETTE_SIDES = ("both", "outside")
SILHOUETTE_RIMS = ("samples", "outline")
SUPPORT_MOTIONS = ("held", "rigid")


@dataclass(frozen=True)
class ElasticICPSettings:
    """The elastic ICP stage (pipeline section ``[elastic_icp]``).

    iters: Gauss-Newton steps (0 = the stage is off); it stops earlier when no node moves
    more than ``tolerance_mm``. coarse_steps: steps before those with the model's stiffness
    times ``coarse_stiffness`` (a stiffness schedule, as non-rigid ICP's): the pose and the
    depth settle on matches that a barely bending model gives, and the ``iters`` steps then
    deform it from there; converged early, the rest of them are skipped (0 = none).
    searched_coarse_steps: the same count instead when the start was searched (0: as
    ``coarse_steps``): a seed's pose may be some way off, a given start's is a measurement.
    data_stiffness: β, the spring of one observed point in units
    of a typical node's own stiffness k0 (larger: the seen surface is followed more closely,
    noise too). robust_mm: Geman-McClure scale of the point-to-plane residuals, mm.
    normal_radius_mm: the model's normals, in the point-to-plane residuals and the occluding
    contour, are the surface's at this scale (:func:`v2r.geometry.mesh.smoothed_vertex_normals`;
    0: each vertex's own, which on a segmentation's staircase surface turn with its steps).
    max_distance_mm: observed points farther than this from the model are left out.
    elastic_vertices: the preop surface is decimated to about this many vertices before it
    is tetrahedralised. poisson: the model's Poisson ratio ν (Young's modulus only scales
    K, which β is relative to). samples: model points (even surface samples) the clouds are matched
    to. obs_points: observed points kept per view (a seeded subsample; fewer: sooner).
    data_points: a view's cloud weighs as this many points at most: with more kept, each
    spring is scaled down (a denser cloud of the same surface carries the same depth bias,
    not more information; more points only sample the surface better).
    depth_from: the observed depth as the fit before corrected it ("fit": its per-view scale
    and tilt, consistent with the pose it found with them) or as given ("none"). The clouds
    alone cannot tell a depth scale from a push of the seen surface along the line of sight
    (docs/tto.md), so this stage does not estimate it again.
    pose: "held" (the pose of the fit before stays) or "prior" (it moves with the
    deformation, under a prior centred on the start pose). pose_prior_weight: λ, the prior's
    weight relative to the matched points' total data weight. pose_prior_deg,
    pose_prior_roll_deg: σ of the rotation about the axes across the views' mean line of
    sight (a tilt out of the image, which the partial surface cannot tell from deformation)
    and about it (a turn in the image, which the silhouettes and the seen outline show);
    pose_prior_mm, pose_prior_axial_mm: σ of the translation across and along it, mm (any
    σ = 0: that part is free). given_axial_mm: σ along it instead when the start is a pose the
    fit was given (``--init``, a benchmark's true pose; :meth:`for_start`), not one a global
    search found: a searched seed's axial position carries the views' depth bias and must stay
    free, while a given pose's is itself a measurement that the depth cannot correct (a
    common depth scale and a move along the line of sight look alike to the clouds); 0: as
    ``pose_prior_axial_mm``. given_prior_weight: λ instead for a given start (0: as
    ``pose_prior_weight``): a start known to be good (a tracker's) can be held more firmly, at
    the cost of keeping a rough one where it is (``benchmarks/results/accuracy-issue34.md``).
    given_hold_deg: from a given start, when the stage turned the pose by no more than this
    (degrees; 0 = off), the clouds agree with the start's rotation, and the stage is run again
    from the same pose and depth with the prior's λ at ``given_hold_weight`` (:meth:`held`):
    a start the data confirm is kept, a start they turn away from is left to them (the pipeline
    decides, ``v2r.pipeline``).
    searched_prior_deg, searched_prior_roll_deg: σ of the rotation
    (across and about the line of sight) instead when the start was searched (FPFH's seed, a
    network's): its rotation error of a few degrees is the seed's to lose, not a drift the
    prior must stop; 0: as ``pose_prior_deg`` / ``pose_prior_roll_deg``. searched_prior_mm: σ
    of the translation across the line of sight instead, for the same start (0: as
    ``pose_prior_mm``). pose_prior_from: the
    prior's centre for a searched start: "start" (the start pose itself, the seed's candidate)
    or "warmup" (the pose the rigid warm-up reached from it, which the silhouettes have
    corrected); a given start is always the centre.
    depth_model: "held" (the depth corrections of ``depth_from`` stay) or "solve" (issue 34:
    each view's low-order depth error, z' = (scale + tilt · (x, y)/z) z + shift, is solved
    with the nodes and the pose in every Gauss-Newton step, under a prior centred on where
    ``depth_from`` left it: the warm-up's scale, which the silhouettes and the metric preop's
    size set, tilt as it left it, shift 0; :func:`depth_design`). The prior's weight
    (``depth_prior_weight``, relative to the view's matched data weight) prices a change of
    one σ (``depth_scale_sigma``, ``depth_tilt_sigma`` as fractions of the depth,
    ``depth_shift_mm``) like a 1 mm point-to-plane residual on each of the view's points;
    σ = 0: that part is held (unlike the pose prior: a free depth scale trades exactly
    against a push along the line of sight).
    robust_scale: "fixed" (every view's Geman-McClure scale is ``robust_mm``) or "view" (each
    view's is ``robust_view_factor`` × its residuals' robust spread, 1.4826 × their median
    absolute deviation, re-estimated every step and kept within [``robust_floor_mm``,
    ``robust_mm``]: a patch far off a view that otherwise fits well is trusted less).
    silhouette_weight: the silhouettes inside the stage (issue 34, item 2; 0 = off): in every
    step the model's outer occluding contour in each view is pulled toward the mask's
    boundary (:mod:`v2r.render.contour`: its signed distance, mm at the point's depth, where the
    boundary is the liver's rim and not an instrument's or the image's edge), the view's
    contour points together weighing as this fraction of its cloud (``data_points``), each
    under a Geman-McClure kernel of scale ``silhouette_robust_mm``. Without an ignore mask
    the trusted boundary is the warm-up's robust one (``silhouette_closing_fraction``, as
    ``[tto] closing_fraction``). silhouette_sides: "outside" (only a rim point outside the
    mask is pulled back: the surface samples' contour lies a little inside the true outline,
    and a rim inside the mask is the clouds' to place) or "both" (the rim pulled onto the
    boundary from either side; measured worse, benchmarks/results/accuracy-issue34.md).
    silhouette_rim: "samples" (a contour sample's residual is the mask's distance where it
    projects) or "outline" (the posed model's own outline is filled in each view at every
    step; a sample off it by more than 1.5 px is left out, and a kept one's distance to it
    is taken off its residual: :func:`v2r.render.contour.contour_term`'s ``outline``).
    unseen_prior_weight: a prior that shrinks the displacement where the data are absent
    (0 = off): each node's displacement costs ``unseen_prior_weight`` × k0 × ρ |u_n|², ρ
    rising from 0 at ``unseen_near_mm`` from the nearest observed point (at the start pose,
    :func:`v2r.geometry.confidence.data_points`) to 1 at ``unseen_ramp_mm`` beyond it: the unseen part
    is pulled toward the pose's solution instead of the elastic model's extrapolation.
    support_fraction: where the case says which way is posterior (case.json ``preop_frame``,
    :attr:`v2r.io.case.Case.posterior`), the liver is held there, as the posterior supports
    of BCF-FEM and LIBR (issue 34, item 2): the nodes beyond the plane that leaves this
    fraction of the preop vertices on its posterior side (:func:`support_nodes`) are held as
    ``support_motion`` says. 0, or a case without a posterior: off.
    support_motion: how the support holds them. "rigid" (the default): the held nodes move
    as one rigid body (no strain there), and the displacement's rigid part over the preop
    vertices stays zero, as without a support, so the pose is still the whole liver's and
    its prior still applies to it. "held": u = 0 there, which replaces the zero rigid part as
    the gauge, so the pose becomes the support's. A liver attached at its back does not move
    there in the world, but the pose a fit reports (and the ground truth's, the best rigid fit
    of the whole deformed liver) differs from the support's by the deformation's rigid part:
    "held" makes the pose prior fight it (``benchmarks/results/accuracy-issue34.md``).
    """

    iters: int = 0
    coarse_steps: int = 0
    coarse_stiffness: float = 10.0
    searched_coarse_steps: int = 0
    tolerance_mm: float = 0.05
    data_stiffness: float = 1.0
    robust_mm: float = 3.0
    normal_radius_mm: float = 0.0
    max_distance_mm: float = 20.0
    elastic_vertices: int = 1500
    poisson: float = 0.45
    samples: int = 6000
    obs_points: int = 3000
    data_points: int = 3000
    depth_from: str = "fit"
    pose: str = "held"
    pose_prior_weight: float = 1e-3
    pose_prior_deg: float = 2.0
    pose_prior_roll_deg: float = 4.0
    pose_prior_mm: float = 3.0
    pose_prior_axial_mm: float = 0.0
    given_axial_mm: float = 0.0
    given_prior_weight: float = 0.0
    given_hold_deg: float = 0.0
    given_hold_weight: float = 1e-2
    searched_prior_deg: float = 0.0
    searched_prior_roll_deg: float = 0.0
    searched_prior_mm: float = 0.0
    pose_prior_from: str = "start"
    depth_model: str = "held"
    depth_prior_weight: float = 1.0
    depth_scale_sigma: float = 0.02
    depth_tilt_sigma: float = 0.02
    depth_shift_mm: float = 0.0
    robust_scale: str = "fixed"
    robust_view_factor: float = 2.5
    robust_floor_mm: float = 1.0
    silhouette_weight: float = 0.0
    silhouette_robust_mm: float = 3.0
    silhouette_closing_fraction: float = 0.1
    silhouette_sides: str = "outside"
    silhouette_rim: str = "samples"
    unseen_prior_weight: float = 0.0
    unseen_near_mm: float = 5.0
    unseen_ramp_mm: float = 20.0
    support_fraction: float = 0.0
    support_motion: str = "rigid"

    RANGES = {
        "iters": "[0, 1000]", "coarse_steps": "[0, 1000]", "searched_coarse_steps": "[0, 1000]",
        "coarse_stiffness": "[1, inf)", "tolerance_mm": "[0, inf)", "data_stiffness": "(0, inf)", "robust_mm": "(0, inf)",
        "normal_radius_mm": "[0, 100]", "max_distance_mm": "(0, inf)", "elastic_vertices": "[10, inf)",
        "poisson": "[0, 0.5)", "samples": "[16, 1000000]",
        "obs_points": "[1, inf)", "data_points": "[1, inf)", "pose_prior_weight": "(0, inf)", "pose_prior_deg": "[0, 180]",
        "pose_prior_roll_deg": "[0, 180]",
        "pose_prior_mm": "[0, inf)", "pose_prior_axial_mm": "[0, inf)", "given_axial_mm": "[0, inf)",
        "given_prior_weight": "[0, inf)", "given_hold_deg": "[0, 180]", "given_hold_weight": "(0, inf)",
        "searched_prior_deg": "[0, 180]", "searched_prior_roll_deg": "[0, 180]", "searched_prior_mm": "[0, inf)",
        "depth_prior_weight": "(0, inf)", "depth_scale_sigma": "[0, 1)", "depth_tilt_sigma": "[0, 1)",
        "depth_shift_mm": "[0, inf)", "robust_view_factor": "(0, inf)", "robust_floor_mm": "(0, inf)",
        "silhouette_weight": "[0, inf)", "silhouette_robust_mm": "(0, inf)", "silhouette_closing_fraction": "[0, 1]",
        "unseen_prior_weight": "[0, inf)", "unseen_near_mm": "[0, inf)", "unseen_ramp_mm": "(0, inf)",
        "support_fraction": "[0, 0.5)",
    }

    def __post_init__(self):
        if self.depth_from not in DEPTH_FROM:
            raise ValueError(f"depth_from {self.depth_from!r} is not one of {', '.join(DEPTH_FROM)}")
        if self.pose not in POSES:
            raise ValueError(f"pose {self.pose!r} is not one of {', '.join(POSES)}")
        if self.pose_prior_from not in PRIOR_CENTRES:
            raise ValueError(f"pose_prior_from {self.pose_prior_from!r} is not one of {', '.join(PRIOR_CENTRES)}")
        if self.depth_model not in DEPTH_MODELS:
            raise ValueError(f"depth_model {self.depth_model!r} is not one of {', '.join(DEPTH_MODELS)}")
        if self.silhouette_sides not in SILHOUETTE_SIDES:
            raise ValueError(f"silhouette_sides {self.silhouette_sides!r} is not one of {', '.join(SILHOUETTE_SIDES)}")
        if self.silhouette_rim not in SILHOUETTE_RIMS:
            raise ValueError(f"silhouette_rim {self.silhouette_rim!r} is not one of {', '.join(SILHOUETTE_RIMS)}")
        if self.support_motion not in SUPPORT_MOTIONS:
            raise ValueError(f"support_motion {self.support_motion!r} is not one of {', '.join(SUPPORT_MOTIONS)}")
        if self.robust_scale not in ROBUST_SCALES:
            raise ValueError(f"robust_scale {self.robust_scale!r} is not one of {', '.join(ROBUST_SCALES)}")

    def for_start(self, given: bool) -> "ElasticICPSettings":
        """These settings for a fit from a start that was given (``given``) or searched."""
        if given:
            instead = (("pose_prior_axial_mm", self.given_axial_mm), ("pose_prior_weight", self.given_prior_weight))
        else:
            instead = (("pose_prior_deg", self.searched_prior_deg), ("pose_prior_roll_deg", self.searched_prior_roll_deg),
                       ("pose_prior_mm", self.searched_prior_mm), ("coarse_steps", self.searched_coarse_steps))
        chosen = {k: v for k, v in instead if v > 0}  # 0: the base key's value stays
        return dataclasses.replace(self, **chosen) if chosen else self

    def held(self) -> "ElasticICPSettings":
        """These settings with a given start held firmly: the pose prior's λ at
        ``given_hold_weight``, and no second look (``given_hold_deg`` 0)."""
        return dataclasses.replace(self, pose_prior_weight=self.given_hold_weight, given_hold_deg=0.0)

    def prior_centre(self, given: bool, start: Similarity, warmed: Similarity) -> Similarity:
        """The pose prior's centre for a fit from ``start`` (given or searched) that the
        warm-up took to ``warmed``."""
        return warmed if self.pose_prior_from == "warmup" and not given else start

    def depth_sigmas(self) -> np.ndarray:
        """(4,) σ of the solved depth parts (scale, tilt_x, tilt_y, shift mm); 0: held."""
        if self.depth_model != "solve":
            return np.zeros(4)
        return np.array([self.depth_scale_sigma, self.depth_tilt_sigma, self.depth_tilt_sigma, self.depth_shift_mm])


@dataclass(frozen=True, eq=False)
class ElasticICPResult:
    """transform: the pose at the end (the given one with ``pose = "held"``); moved_deg,
    moved_mm: how far it moved, rotation and translation of the posed preop centroid. u: (n, 3) node
    displacements, preop frame, mm. displacement: (V, 3) Δ at the preop vertices, mm.
    warped: (V, 3) ``transform(x + Δ)``, world mm. depth_corrections: per view the
    {scale, tilt_x, tilt_y} applied to its depth (the TTO's ``depth_corrections`` format).
    rms_mm: the point-to-plane RMS of the matched points before each step. iterations, seconds. displacement_at: a function
    (N, 3) preop points mm -> (N, 3) Δ mm, inside the volume too (P1 in the tet mesh).
    volume_model: how the elastic model's mesh was made ({method, nodes, tets, notes},
    :class:`v2r.geometry.volume.VolumeMesh`). support_nodes: the nodes a posterior support
    held (``support_fraction``; 0: none)."""

    transform: Similarity
    u: np.ndarray
    displacement: np.ndarray
    warped: np.ndarray
    depth_corrections: list = field(default_factory=list)
    rms_mm: list = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0
    displacement_at: object = None
    moved_deg: float = 0.0
    moved_mm: float = 0.0
    volume_model: dict = field(default_factory=dict)
    support_nodes: int = 0

    def to_json(self) -> dict:
        return {"iterations": self.iterations, "seconds": self.seconds, "depth_corrections": self.depth_corrections,
                "volume_model": self.volume_model, "support_nodes": self.support_nodes,
                "pose_moved_deg": self.moved_deg, "pose_moved_mm": self.moved_mm,
                "rms_mm": [float(r) for r in self.rms_mm],
                "max_displacement_mm": float(np.linalg.norm(self.displacement, axis=1).max()),
                "mean_displacement_mm": float(np.linalg.norm(self.displacement, axis=1).mean())}


def preop_items(vertices: np.ndarray, faces: np.ndarray, s: ElasticICPSettings, seed: int = 0):
    """What the stage derives from the preop alone, through the patient cache
    (:mod:`v2r.io.cache`): (the elastic model, the even surface samples (N, 3) mm, their
    (N, V) barycentric matrix)."""
    from . import elastic
    from ..geometry.sampling import surface_samples

    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    model = elastic.elastic_model(v, f, elastic.ElasticSettings(max_surface_vertices=s.elastic_vertices,
                                                                coarse_vertices=s.elastic_vertices,
                                                                poisson=s.poisson))
    return (model, *surface_samples(v, f, s.samples, seed))


def observed_rays(case, count: int, seed: int = 0,
                  weigh_as: int | None = None) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, float]]:
    """Per view (rays (M, 3), camera centre (3,), image slopes (M, 2), weight), world frame,
    mm: an observed point at depth factor f is ``centre + f · ray`` (the camera-frame point
    rotated to the world); the slopes are its x/z and y/z. At most ``count`` points per view
    (a seeded subsample). weight: each point's share, such that the view's cloud weighs as
    ``min(its size, weigh_as)`` points (1 when ``weigh_as`` is None)."""
    rng = np.random.default_rng(seed)
    out = []
    for v in case.views:
        q = np.asarray(v.points, dtype=np.float64)
        total = len(q)
        if len(q) > count:
            q = q[np.sort(rng.choice(len(q), count, replace=False))]
        weight = 1.0 if weigh_as is None or len(q) == 0 else min(total, weigh_as) / len(q)
        out.append((q @ v.camera.camera_from_world[:3, :3], v.camera.world_from_camera[:3, 3], q[:, :2] / q[:, 2:3],
                    weight))
    return out


def depth_design(ray: np.ndarray, slope: np.ndarray) -> np.ndarray:
    """(M, 4) design rows g of a view's observed points for its depth factors θ = (scale,
    tilt_x, tilt_y, shift mm): the point lies at ``centre + (g · θ) ray``, g = (1, x/z, y/z,
    1/z) with z its given camera-frame depth, mm (so the shift moves it by θ₃ mm in depth).
    ray: (M, 3) :func:`observed_rays`' rays, mm; slope: (M, 2) their image slopes."""
    z = np.linalg.norm(ray, axis=1) / np.sqrt(1.0 + (slope ** 2).sum(1))
    return np.column_stack([np.ones(len(ray)), slope, 1.0 / np.where(z > 0, z, 1.0)])


def view_scales(e: np.ndarray, view: np.ndarray, s: ElasticICPSettings) -> np.ndarray:
    """(F,) each view's Geman-McClure scale, mm, from its matched residuals e (m,) mm with
    view indices (m,) (``robust_scale = "view"``): ``robust_view_factor`` × 1.4826 × the
    median absolute deviation, within [``robust_floor_mm``, ``robust_mm``] (a view with no
    point: ``robust_mm``)."""
    out = np.full(int(view.max()) + 1 if len(view) else 0, s.robust_mm)
    for v in range(len(out)):
        r = e[view == v]
        if len(r):
            spread = 1.4826 * np.median(np.abs(r - np.median(r)))
            out[v] = np.clip(s.robust_view_factor * spread, s.robust_floor_mm, s.robust_mm)
    return out


def correspondences(y: np.ndarray, normals: np.ndarray, rays, factors, max_distance_mm: float,
                    detail: bool = False):
    """Nearest front-facing model point of every observed point.

    y: (N, 3) model points, world mm; normals: (N, 3) their outward normals, world.
    rays: :func:`observed_rays`; factors: (F, 3) the views' depth scale and tilts (the point
    lies at ``centre + (scale + tilt · slopes) ray``), or (F, 4) with a depth shift in mm
    too (:func:`depth_design`). Returns (sample index (m,), observed point (m, 3) world mm,
    its view's weight (m,)) over all views, for the points within ``max_distance_mm``; with
    ``detail`` also (view index (m,), ray (m, 3) mm, design row (m, 4)) for the depth's
    Jacobian.
    """
    from scipy.spatial import cKDTree

    idx, pts, wts, extra = [], [], [], []
    for i, (ray, centre, slope, weight) in enumerate(rays):
        front = np.nonzero(((centre - y) * normals).sum(1) > 0)[0]
        if len(front) == 0 or len(ray) == 0:
            continue
        if factors.shape[1] == 3:
            q = centre + (factors[i, 0] + slope @ factors[i, 1:])[:, None] * ray
        else:
            g = depth_design(ray, slope)
            q = centre + (g @ factors[i])[:, None] * ray
        d, j = cKDTree(y[front]).query(q, workers=workers())
        keep = d <= max_distance_mm
        idx.append(front[j[keep]])
        pts.append(q[keep])
        wts.append(np.full(int(keep.sum()), weight))
        if detail:
            extra.append((np.full(int(keep.sum()), i), ray[keep], depth_design(ray[keep], slope[keep])))
    if not idx:
        empty = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
        return empty + (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 4))) if detail else empty
    out = np.concatenate(idx), np.concatenate(pts), np.concatenate(wts)
    if detail:
        out += tuple(np.concatenate([e[k] for e in extra]) for k in range(3))
    return out


def pose_prior_matrix(case, transform: Similarity, centre: np.ndarray, s: ElasticICPSettings) -> np.ndarray:
    """(6, 6) precision of the pose prior on a small rigid motion p = (τ mm, ω rad) applied in
    the preop frame about ``centre`` before ``transform``, each part split across and along the
    views' mean line of sight as seen in the world: the rotation about axes across it (σ =
    ``pose_prior_deg``) and about it (``pose_prior_roll_deg``), the translation across it
    (``pose_prior_mm``) and along it (``pose_prior_axial_mm``); σ = 0: that part is free.
    Unscaled: the caller multiplies it by the data's weight."""
    c_world = transform.apply(centre[None])[0]
    rays = [c_world - v.camera.world_from_camera[:3, 3] for v in case.views]
    rays = [d / np.linalg.norm(d) for d in rays]
    los = np.sum(rays, axis=0)
    # views from opposite sides have no mean line of sight: the first view's stands in
    los = los / np.linalg.norm(los) if np.linalg.norm(los) > 1e-3 * len(rays) else rays[0]
    sr = transform.scale * transform.rotation
    p = np.zeros((6, 6))
    # world-frame precisions split across / along the line of sight, carried to the preop frame
    p[:3, :3] = sr.T @ _split(los, s.pose_prior_mm, s.pose_prior_axial_mm) @ sr
    r = transform.rotation
    p[3:, 3:] = r.T @ _split(los, np.radians(s.pose_prior_deg), np.radians(s.pose_prior_roll_deg)) @ r
    return p


def _split(axis: np.ndarray, across: float, along: float) -> np.ndarray:
    """(3, 3) precision with σ ``across`` perpendicular to the unit ``axis`` and ``along`` it
    (σ = 0: no term)."""
    on = np.outer(axis, axis)
    w = np.zeros((3, 3))
    if across > 0:
        w += (np.eye(3) - on) / across ** 2
    if along > 0:
        w += on / along ** 2
    return w


def rigid_offset(anchor: Similarity, transform: Similarity, centre: np.ndarray) -> np.ndarray:
    """p = (τ mm, ω rad) of ``transform`` relative to ``anchor``, as a motion in the preop
    frame about ``centre`` (the anchor taken at ``transform``'s scale, about the posed centre)."""
    from scipy.spatial.transform import Rotation

    a = Similarity(transform.scale, anchor.rotation,
                   anchor.apply(centre[None])[0] - transform.scale * anchor.rotation @ centre)
    m = a.inverse().compose(transform)
    return np.concatenate([m.apply(centre[None])[0] - centre, Rotation.from_matrix(m.rotation).as_rotvec()])


def small_motion(p: np.ndarray, centre: np.ndarray) -> Similarity:
    """The rigid motion ``x ↦ R(ω)(x − c) + c + τ`` of p = (τ mm, ω rad) about ``centre``."""
    from ..geometry.transform import rotation_from_axis_angle

    r = rotation_from_axis_angle(p[3:])
    return Similarity(1.0, r, centre + p[:3] - r @ centre)


class DataTerm(NamedTuple):
    """The data term's Gauss-Newton pieces at one (pose, u). residuals: (m,) signed
    point-to-plane residual of each matched observed point, mm. hessian: (3n, 3n) sparse
    JᵀWJ and gradient: (3n,) JᵀWe, with W the points' IRLS weights times their views' shares
    and J = d residual / d u. matched: the matched points' total weight in points (their
    views' shares summed). With the depth solved (``depth_model = "solve"``), for the views'
    depth factors θ (4F,: :func:`depth_design` per view) and D = d residual / d θ: cross
    (3n, 4F) JᵀWD, depth_hessian (4F, 4F) DᵀWD, depth_gradient (4F,) DᵀWe and view_matched
    (F,) each view's matched weight; None otherwise."""

    residuals: np.ndarray
    hessian: object
    gradient: np.ndarray
    matched: float
    cross: np.ndarray | None = None
    depth_hessian: np.ndarray | None = None
    depth_gradient: np.ndarray | None = None
    view_matched: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class _Problem:
    """What every step of the stage reuses: the elastic model, its even surface samples xs
    (N, 3) preop mm with their node link (N, 3n) and preop normals ns (N, 3), the observed
    rays (:func:`observed_rays`), the views' depth factors (F, 3), k0 (a typical node's
    stiffness), the regularised stiffness (3n, 3n) and the gauge G, the rows with G u = 0 that
    fix u's rigid motion (the rigid rows (6, 3n), or a posterior support's (3m, 3n),
    :func:`support_rows`, with its m ``held`` nodes); with the silhouettes on, per view
    (camera, :class:`v2r.render.contour.MaskField`, the contour's weight in points) and the
    samples' spacing, mm; with ``silhouette_rim = "outline"``, surface: the preop (vertices
    (V, 3) mm, faces (F, 3)) whose posed outline corrects the rim."""

    model: object
    xs: np.ndarray
    link: object
    ns: np.ndarray
    rays: list
    factors: np.ndarray
    k0: float
    stiffness: object
    gauge: object
    contours: tuple = ()
    spacing_mm: float = 0.0
    held: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    surface: tuple = ()

    def linearise(self, pose: Similarity, u: np.ndarray, s: ElasticICPSettings) -> "DataTerm | None":
        """The data term at (pose, u), every observed point matched to its nearest
        front-facing model point (:class:`DataTerm`), or None when none matches."""
        import scipy.sparse as sp

        sr = pose.scale * pose.rotation
        normals_w = self.ns @ pose.rotation.T
        y = pose.apply(self.xs + np.asarray(self.link @ u))
        solve_depth = self.factors.shape[1] == 4
        per_view = s.robust_scale == "view"
        found = correspondences(y, normals_w, self.rays, self.factors, s.max_distance_mm,
                                detail=solve_depth or per_view)
        j, q, share = found[:3]
        if len(j) == 0:
            return None
        nj = normals_w[j]
        e = ((y[j] - q) * nj).sum(1)
        w = share * s.data_stiffness * self.k0 / (1.0 + (e / (view_scales(e, found[3], s)[found[3]] if per_view
                                                             else s.robust_mm)) ** 2) ** 2
        # d e / d u is the sample's row (its normal carried back to the preop frame, times its
        # link row), the same for every point matched to it: the points' weights are summed per
        # sample first, so the products below grow with the samples matched, not the points.
        rows, at = np.unique(j, return_inverse=True)
        wsum = np.bincount(at, weights=w, minlength=len(rows))
        wesum = np.bincount(at, weights=w * e, minlength=len(rows))
        m = normals_w[rows] @ sr
        lj = self.link[rows]
        n = self.model.n_nodes
        jac = sample_jacobian(m, lj, n)
        hess, grad = jac.T @ sp.diags(wsum) @ jac, jac.T @ wesum
        if self.contours:
            ch, cg = self.contour_pieces(y, normals_w, sr, s, pose, u)
            hess, grad = hess + ch, grad + cg
        if not solve_depth:
            return DataTerm(e, hess.tocsr(), grad, float(share.sum()))
        view, ray, g = found[3:]
        views = len(self.rays)
        # d e / d θ_v = −(n · ray) g: the observed point moves along its ray
        dth = -(nj * ray).sum(1)[:, None] * g
        cols = 4 * view[:, None] + np.arange(4)
        wd = w[:, None] * dth
        per_sample = np.zeros((len(rows), 4 * views))
        np.add.at(per_sample, (at[:, None], cols), wd)
        dh = np.zeros((views, 4, 4))
        np.add.at(dh, view, wd[:, :, None] * dth[:, None, :])
        dg = np.zeros((views, 4))
        np.add.at(dg, view, wd * e[:, None])
        import scipy.linalg

        return DataTerm(e, hess.tocsr(), grad, float(share.sum()),
                        np.asarray(jac.T @ per_sample), scipy.linalg.block_diag(*dh), dg.reshape(-1),
                        np.bincount(view, weights=share, minlength=views))


    def contour_pieces(self, y: np.ndarray, normals_w: np.ndarray, sr: np.ndarray, s: ElasticICPSettings,
                       pose: Similarity, u: np.ndarray):
        """The silhouettes' (3n, 3n) sparse JᵀWJ and (3n,) JᵀWe at the posed samples y
        (N, 3) world mm with normals (N, 3), sr the pose's s·R (``silhouette_weight``); with
        ``silhouette_rim = "outline"`` the preop surface posed at (pose, u) gives each view's
        outline."""
        import scipy.sparse as sp

        from ..render.contour import contour_term, outline_sdf

        n = self.model.n_nodes
        posed = None
        if self.surface:
            x, faces = self.surface
            posed = pose.apply(x + self.model.surface_displacement(u))
        rows, res, wts, mats = [], [], [], []
        for camera, field_, points in self.contours:
            outline = None if posed is None else outline_sdf(posed, faces, camera)
            t = contour_term(y, normals_w, camera, field_, self.spacing_mm, outline)
            if len(t.index) == 0:
                continue
            # the view's contour weighs as silhouette_weight of its cloud, however many points it has
            share = s.silhouette_weight * points / len(t.index)
            if s.silhouette_sides == "outside":  # only a rim that spills over the mask is wrong for sure
                share = share * (t.residual > 0)
            rows.append(t.index)
            res.append(t.residual)
            wts.append(share * s.data_stiffness * self.k0 / (1.0 + (t.residual / s.silhouette_robust_mm) ** 2) ** 2)
            mats.append(t.jacobian @ sr)
        if not rows:
            return sp.csr_matrix((3 * n, 3 * n)), np.zeros(3 * n)
        j, e, w, m = (np.concatenate(a) for a in (rows, res, wts, mats))
        lj = self.link[j]
        jac = sample_jacobian(m, lj, n)
        return jac.T @ sp.diags(w) @ jac, jac.T @ (w * e)


def sample_jacobian(m: np.ndarray, link_rows, n: int):
    """(k, 3n) sparse d e / d u, node-major, of k residuals of model samples: m (k, 3) each
    residual's gradient with respect to its sample, preop frame; link_rows (k, n) the
    samples' rows of the node link."""
    import scipy.sparse as sp

    from . import elastic

    return elastic.node_major_columns(sp.hstack([sp.diags(m[:, c]) @ link_rows for c in range(3)], format="csr"), n)


def _contours(case, s: ElasticICPSettings, rays) -> tuple:
    """Per view (camera, mask field, its cloud's weight in points) for ``silhouette_weight``:
    the trusted boundary is ``~ignore`` or, without one, the warm-up's robust rule."""
    from ..render.contour import mask_field
    from ..render.masks import robust_valid

    out = []
    for v, (ray, _, _, weight) in zip(case.views, rays):
        valid = ~v.ignore if v.ignore is not None else robust_valid(v.mask, s.silhouette_closing_fraction)
        out.append((v.camera, mask_field(v.mask, valid), weight * len(ray)))
    return tuple(out)


def unseen_weights(case, model, transform: Similarity, depth_corrections, s: ElasticICPSettings) -> np.ndarray:
    """(n,) ρ of ``unseen_prior_weight`` per node: 0 within ``unseen_near_mm`` of the
    observed points (placed by the fit's depth corrections, those within ``max_distance_mm``
    of the posed preop), rising linearly to 1 at ``unseen_ramp_mm`` beyond it; distances at
    ``transform``, world mm."""
    from ..geometry.confidence import confidence_at, data_points

    x = np.asarray(case.preop.vertices, dtype=np.float64)
    data = data_points(case, depth_corrections if s.depth_from == "fit" else None, transform.apply(x),
                       s.max_distance_mm)
    d = confidence_at(transform.apply(model.nodes), data).distance_mm
    return np.clip((d - s.unseen_near_mm) / s.unseen_ramp_mm, 0.0, 1.0)


def _problem(case, s: ElasticICPSettings, depth_corrections, seed: int) -> _Problem:
    from . import elastic
    from ..geometry.mesh import interpolated_normals

    x = np.asarray(case.preop.vertices, dtype=np.float64)
    faces = np.asarray(case.preop.faces)
    model, xs, bary = preop_items(x, faces, s, seed)
    link = (bary @ model.interp).tocsr()  # samples <- nodes
    ns = interpolated_normals(x, faces, bary, s.normal_radius_mm)
    rays = observed_rays(case, s.obs_points, seed, weigh_as=s.data_points)
    # per view: depth scale, tilt along x/z, tilt along y/z
    # (and a shift, mm, when the stage solves the depth: a fourth column)
    factors = np.zeros((len(rays), 4 if s.depth_model == "solve" else 3))
    factors[:, 0] = 1.0
    if s.depth_from == "fit":
        for i, d in enumerate(depth_corrections or ()):
            factors[i, :3] = (d.get("scale", 1.0), d.get("tilt_x", 0.0), d.get("tilt_y", 0.0))
            if factors.shape[1] == 4:
                factors[i, 3] = d.get("shift_mm", 0.0)
    # the small ridge gives modes nothing observes their least-norm value (elastic.RIDGE)
    a_const, k0 = elastic.regularised_stiffness(model)
    contours, spacing = (), 0.0
    if s.silhouette_weight > 0:
        contours = _contours(case, s, rays)
        tri = x[faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        spacing = float(np.sqrt(area / len(xs)))
    held = support_nodes(model, x, case.posterior, s.support_fraction)
    gauge = elastic.rigid_rows(model) if len(held) == 0 else support_rows(model, held, s.support_motion)
    surface = (x, faces) if s.silhouette_weight > 0 and s.silhouette_rim == "outline" else ()
    return _Problem(model, xs, link, ns, rays, factors, k0, a_const, gauge, contours, spacing, held, surface)


def support_nodes(model, vertices: np.ndarray, posterior: np.ndarray | None, fraction: float) -> np.ndarray:
    """(m,) the nodes a posterior support holds: those at least as far along ``posterior``
    (a (3,) unit vector, preop frame; None: no support) as the plane that leaves ``fraction``
    of the preop ``vertices`` (V, 3) mm beyond it. Empty when there is no support, or fewer
    than three nodes that span a plane (they would not fix a rotation)."""
    if posterior is None or fraction <= 0:
        return np.zeros(0, np.int64)
    nodes = np.asarray(model.nodes)
    held = np.nonzero(nodes @ posterior >= np.quantile(np.asarray(vertices) @ posterior, 1.0 - fraction))[0]
    if len(held) < 3 or np.linalg.matrix_rank(nodes[held] - nodes[held].mean(0), tol=1e-6) < 2:
        return np.zeros(0, np.int64)
    return held


def support_rows(model, held: np.ndarray, motion: str = "rigid"):
    """The gauge rows G (r, 3n), sparse, of a posterior support on the m ``held`` nodes:
    "held": (3m, 3n), the held nodes' displacement components (G u = 0 holds them);
    "rigid": (3m, 3n), the zero rigid part over the preop vertices (:func:`elastic.rigid_rows`)
    and the held nodes' displacement orthogonal to their rigid motions (G u = 0 moves them
    as one rigid body)."""
    import scipy.sparse as sp

    from . import elastic

    cols = (3 * np.asarray(held)[:, None] + np.arange(3)).ravel()
    select = sp.csr_matrix((np.ones(len(cols)), (np.arange(len(cols)), cols)), shape=(len(cols), 3 * model.n_nodes))
    if motion == "held":
        return select
    nodes = np.asarray(model.nodes)[held]
    rigid = elastic.rigid_motions(nodes, nodes.mean(0))
    q, _ = np.linalg.qr(rigid, mode="complete")
    rank = np.linalg.matrix_rank(rigid)
    complement = q[:, rank:].T  # (3m - rank, 3m): orthogonal to the held nodes' rigid motions
    return sp.vstack([elastic.rigid_rows(model), sp.csr_matrix(complement) @ select]).tocsr()


def elastic_icp(case, transform: Similarity, settings: ElasticICPSettings, depth_corrections=None,
                seed: int = 0, anchor: Similarity | None = None, start: np.ndarray | None = None) -> ElasticICPResult:
    """Fit the elastic model's node displacements to ``case``'s clouds at the pose ``transform``.

    transform: preop -> world similarity (the fit's pose). depth_corrections: per view
    {scale, tilt_x, tilt_y} of the observed depth (the TTO's ``depth_corrections``), applied
    with ``depth_from = "fit"``; None = (1, 0, 0).
    With ``pose = "prior"`` the pose moves too, under a prior centred on ``anchor`` (None:
    ``transform``; for a metric fit, a metric pose: the TTO's ``start``, or
    :func:`v2r.rigid.seed.metric_pose` of a similarity): each step solves for the rigid-free node displacements and a small rigid
    motion together (:func:`pose_prior_matrix`, weighted by ``pose_prior_weight`` times the
    matched points' total data weight).
    start: (n, 3) node displacements to start from, mm (the patient network's; None: zero).
    Deterministic: no randomness beyond ``seed``'s subsampling.
    """

    from . import elastic

    t0 = time.perf_counter()
    s = settings
    x = np.asarray(case.preop.vertices, dtype=np.float64)
    pb = _problem(case, s, depth_corrections, seed)
    model, k0, a_const = pb.model, pb.k0, pb.stiffness
    n = model.n_nodes
    if s.unseen_prior_weight > 0:
        import scipy.sparse as sp

        rho = unseen_weights(case, model, transform, depth_corrections, s)
        a_const = (a_const + sp.diags(np.repeat(s.unseen_prior_weight * k0 * rho, 3))).tocsr()
    free_pose = s.pose == "prior"
    if free_pose:
        basis = elastic.rigid_basis(model)
        centre = elastic.rigid_centre(model)
        anchor = transform if anchor is None else anchor
        prior = pose_prior_matrix(case, anchor, centre, s)
    def prior_scaled(lin):
        return s.pose_prior_weight * s.data_stiffness * k0 * lin.matched * prior

    solve_depth = pb.factors.shape[1] == 4
    factors0 = factors = pb.factors
    pose = transform
    u = np.zeros((n, 3)) if start is None or len(start) != n else np.array(start, dtype=np.float64)
    rms = []  # one per step taken
    coarse = s.coarse_steps if s.iters else 0
    settled = False  # the coarse steps converged: the rest of them are skipped
    for it in range(1, coarse + s.iters + 1):
        if it <= coarse and settled:
            continue
        lin = dataclasses.replace(pb, factors=factors).linearise(pose, u, s) if solve_depth else pb.linearise(pose, u, s)
        if lin is None:
            break
        rms.append(float(np.sqrt(np.mean(lin.residuals ** 2))))
        # a barely bending model first: far off, the nodes would bend to wrong matches
        a_step = a_const * s.coarse_stiffness if it <= coarse else a_const
        h = (a_step + lin.hessian).tocsr()
        grad = a_step @ u.reshape(-1) + lin.gradient
        solve = elastic.spd_solver(h, pb.gauge)
        if solve_depth:
            du, dp, dth = _depth_step(lin, h, grad, solve, basis if free_pose else None,
                                      prior_scaled(lin) if free_pose else None,
                                      rigid_offset(anchor, pose, centre) if free_pose else None,
                                      factors - factors0, s, k0)
            factors = factors + dth
            if free_pose:
                pose = pose.compose(small_motion(dp, centre))
        elif not free_pose:
            du = solve(-grad).reshape(-1, 3)
            dp = np.zeros(6)
        else:
            # the step is d = du + B dp with G du = 0: du eliminated for each dp, then the
            # 6 x 6 system of dp with the prior on the pose's offset from the anchor
            pw = prior_scaled(lin)
            hb = h @ basis
            z, zb = solve(-grad), solve(hb)
            m6 = basis.T @ hb - hb.T @ zb + pw
            rhs = -basis.T @ grad - hb.T @ z - pw @ rigid_offset(anchor, pose, centre)
            dp = np.linalg.solve(m6 + 1e-12 * np.trace(m6) * np.eye(6), rhs)
            du = (z - zb @ dp).reshape(-1, 3)
            pose = pose.compose(small_motion(dp, centre))
        u = u + du
        if max(np.abs(du).max(), np.abs(basis @ dp).max() if free_pose else 0.0) < s.tolerance_mm:
            if it >= coarse:
                break
            settled = True
    disp = model.surface_displacement(u)

    corrections = [{"scale": float(f[0]), "tilt_x": float(f[1]), "tilt_y": float(f[2]),
                    **({"shift_mm": float(f[3])} if solve_depth else {})} for f in factors]
    turned, shifted = pose_change(transform, pose, x.mean(0))
    volume_model = {"method": model.method, "nodes": model.n_nodes, "tets": int(len(model.tets)),
                    "notes": list(model.notes), "why_lattice": model.why or None}
    return ElasticICPResult(pose, u, disp, pose.apply(x + disp), corrections, rms, len(rms),
                            time.perf_counter() - t0, elastic.node_field(model, u), turned, shifted, volume_model,
                            len(pb.held))


def _depth_step(lin: DataTerm, h, grad: np.ndarray, solve, basis, pose_prior, pose_offset, depth_offset: np.ndarray,
                s: ElasticICPSettings, k0: float):
    """One Gauss-Newton step of the nodes, the pose (``basis`` (3n, 6) and its scaled prior
    (6, 6) at ``pose_offset`` (6,) from the anchor; None: held) and the views' depth factors
    (``depth_offset`` (F, 4) from where the stage started them) together. The node step is
    eliminated for each small step ζ = (dp, dθ) as in the pose-only step, then the (6 + k)
    system of ζ is solved, its depth part under the prior of ``depth_model = "solve"``.
    Returns (du (n, 3) mm, dp (6,), dθ (F, 4))."""
    sig = s.depth_sigmas()
    views = len(lin.view_matched)
    act = np.array([4 * v + k for v in range(views) for k in range(4) if sig[k] > 0], dtype=np.int64)
    # a σ step costs as much as a 1 mm residual on each of the view's matched points
    pd = np.array([s.depth_prior_weight * s.data_stiffness * k0 * lin.view_matched[i // 4] / sig[i % 4] ** 2
                   for i in act])
    c = lin.cross[:, act]
    blocks = [c] if basis is None else [h @ basis, c]
    x = np.hstack([np.asarray(b) for b in blocks])
    z, zx = solve(-grad), solve(x)
    small_h = lin.depth_hessian[np.ix_(act, act)] + np.diag(pd)
    small_g = lin.depth_gradient[act] + pd * depth_offset.reshape(-1)[act]
    if basis is not None:
        bc = basis.T @ c
        small_h = np.block([[basis.T @ x[:, :6] + pose_prior, bc], [bc.T, small_h]])
        small_g = np.concatenate([basis.T @ grad + pose_prior @ pose_offset, small_g])
    m = small_h - x.T @ zx
    # the ridge scaled per unknown: the depth's and the pose's diagonals differ by orders of
    # magnitude (a stiff depth prior's trace would damp the pose step)
    d = np.abs(np.diag(m))
    zeta = np.linalg.solve(m + 1e-12 * np.diag(np.where(d > 0, d, 1.0)), -small_g - x.T @ z)
    du = (z - zx @ zeta).reshape(-1, 3)
    dp = zeta[:6] if basis is not None else np.zeros(6)
    dth = np.zeros(4 * views)
    dth[act] = zeta[-len(act):] if len(act) else 0.0
    return du, dp, dth.reshape(views, 4)


class PoseInformation(NamedTuple):
    """How well the clouds pin the pose at the end of the stage (:func:`pose_information`).

    rigid, deformable: (6, 6) information of a small rigid motion p = (τ mm, ω rad) of the
    liver about the elastic model's centre (preop frame), per matched point: the mean
    weighted squared point-to-plane residual (mm²) rises by ½ pᵀ I p when the liver moves by
    p held undeformed (rigid), or with the node displacements re-fitted to the moved pose, the
    elastic energy counted in the same units (deformable). matched: the observed points
    matched. No prior: this is what the data alone say.
    """

    rigid: np.ndarray
    deformable: np.ndarray
    matched: int

    def rotation_tolerance_deg(self, deformable: bool = True) -> np.ndarray:
        """(3,) the rotations, about the principal axes of the rotation block with the
        translation re-fitted, that raise the mean squared residual by 1 mm², degrees,
        loosest first (inf: a direction the data do not see)."""
        m = self.deformable if deformable else self.rigid
        r = m[3:, 3:] - m[3:, :3] @ np.linalg.solve(m[:3, :3], m[:3, 3:])
        lam = np.linalg.eigvalsh(0.5 * (r + r.T))
        with np.errstate(divide="ignore"):
            return np.degrees(np.sqrt(2.0 / np.where(lam > 0, lam, 0.0)))


def pose_information(case, result: ElasticICPResult, settings: ElasticICPSettings, depth_corrections=None,
                     seed: int = 0) -> PoseInformation:
    """The clouds' information on the pose at the end of :func:`elastic_icp` (``result``, run
    with the same case, settings, depth corrections and seed), with the liver held and with
    its deformation re-fitted (the node displacements eliminated through the same constrained
    solve as a step; a rigid motion costs the elastic energy nothing, so what a deformation
    can imitate is what the second loses). Lengths in mm, angles in radians."""

    from . import elastic

    pb = _problem(case, settings, depth_corrections, seed)
    lin = pb.linearise(result.transform, result.u, settings)
    if lin is None:
        return PoseInformation(np.zeros((6, 6)), np.zeros((6, 6)), 0)
    basis = elastic.rigid_basis(pb.model)
    data = lin.hessian
    h = (pb.stiffness + data).tocsr()
    hb = h @ basis
    zb = elastic.spd_solver(h, pb.gauge)(hb)
    norm = settings.data_stiffness * pb.k0 * lin.matched
    return PoseInformation(basis.T @ (data @ basis) / norm, (basis.T @ hb - hb.T @ zb) / norm,
                           int(len(lin.residuals)))
