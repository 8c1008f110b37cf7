"""The robust rigid seed: FPFH → mutual matches → PROSAC → trimmed ICP → mask-consistent choice.

``rigid_seed(case, settings, seed)`` returns the similarity preop → world that places the
preoperative liver on the merged observations, with a confidence figure. Internally the
model is centred on its vertex mean (so float32 surface queries stay exact and the
hypotheses' translations are the liver centre's position). Lengths in mm.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..io.cache import Kind, fetch_random
from ..geometry.mesh import outward_vertex_normals, vertex_areas
from ..evaluation.metrics import mean_known
from ..runtime.threads import on_one_blas_thread
from ..geometry.transform import Similarity, rotation_angle_deg, turned_about
from .features import (FeatureCloud, merge_views, model_features, observation_features, principal_axes,
                       statistical_inliers, stride_subsample, voxel_downsample)
from .icp import ModelSurface, plane_samples, residuals, trimmed_icp_point_to_plane, trimmed_icp_point_to_point, trimmed_rms
from .matches import Matches, mutual_matches
from .placement import placement_poses
from .prosac import prosac
from .silhouette import low_res_views, silhouette_agreement

METHODS = ("prosac", "weak")
SCALES = ("bounded", "fixed")
# The preop surface is sampled every voxel_fraction x surface_spacing_voxels (and, for FPFH,
# voxel_fraction / model_density) of its bounding box's diagonal, about 1 / step² points:
# this floor keeps them near a million.
MIN_SURFACE_STEP = 1e-3
# PROSAC draws all its samples' indices up front, ~100 bytes each (max_samples, and retry_budget
# times as many on a retry): 1e12 asked numpy for 7 TiB. Ten million is ~1 GB, 40 x the defaults.
MAX_PROSAC_SAMPLES = 10_000_000


@dataclass(frozen=True)
class RigidSettings:
    """How :func:`rigid_seed` works. ``*_voxels`` lengths are in voxels, which scale with
    the liver: voxel = ``voxel_fraction`` × the preop bounding-box diagonal (mm).

    method: "prosac" (the robust seed) or "weak" (the liver's centre on the observations'
      centroid, then the same ICP: the weak-init ablation).
    scale: "bounded" (s within ``scale_bounds``) or "fixed" (s = 1).
    Observations: statistical outlier removal per view (``outlier_neighbours``,
      ``outlier_std_ratio``); fewer than ``min_points`` left is flagged.
    Features: FPFH with normals over ``normal_radius_voxels`` and descriptors over
      ``feature_radius_voxels``. ``features_per_view``: each view's cloud separately
      (monocular depth has a per-view scale bias, and merging biased views thickens the
      surface, which ruins normals on a smooth liver); the matches of all views are pooled
      and ranked together. ``smooth_radius_voxels``: MLS projection of the views before
      FPFH (0 = off). ``model_density``: preop surface samples per voxel side.
      Fewer than ``min_matches`` mutual matches is flagged (and PROSAC skipped).
    PROSAC: inliers within ``inlier_tol_voxels``; samples with an edge under
      ``min_edge_voxels`` or normal angles off by more than ``normal_tol_deg`` are
      rejected; between ``min_samples`` and ``max_samples`` samples, the pool complete
      after ``ramp_samples`` (PROSAC's T_N), stopping at ``confidence``;
      ``guided_sampling``: partners drawn among matches compatible with the first;
      ``hypotheses`` distinct ones kept (``distinct_deg`` / ``distinct_voxels`` apart).
    Refinement: the ``refine`` best (scored observation → model) go through trimmed ICP
      on ``icp_points`` observations at ``icp_voxels`` (``icp_iterations``
      point-to-point, ``plane_iterations`` point-to-plane), keeping the best ``icp_trim``
      of pairs within ``icp_max_dist_voxels``, Tukey scale ``kernel_voxels``; the winner
      is polished on ``polish_points`` observations (``polish_iterations``). The model
      surface is sampled every ``surface_spacing_voxels``.
    Choice and confidence: silhouettes at ``silhouette_px`` (longer side); hypotheses
      within ``tie_ratio`` (relative) of the best trimmed residual are near-tied and the
      best silhouette wins. Low confidence when the inlier ratio (within ``inlier_mm``)
      is under ``min_inlier_ratio``, the silhouette Dice under ``min_dice``, the trimmed
      RMS over ``max_rms_mm``, or another pose ≥ ``ambiguous_deg`` away ties on residual
      and comes within ``ambiguous_dice`` of the winner's Dice or within
      ``ambiguous_inliers`` of its inlier ratio (Dice barely moves under a gross error:
      a pose 45° off can lose only 0.035 of it). A low-confidence seed is
      searched again with ``retry_budget`` × the samples (0 = never).
    patch_flip: the refined hypothesis that leads is also tried turned half a turn about each
      of the observed patch's principal axes and placed by the matches' votes
      (:func:`patch_flipped`), each refined the same way, and they compete: a smooth patch
      matched the wrong way round (about its normal) or upside down (about an axis in its
      plane) fits its features almost as well, and PROSAC may never draw the right way round.
    placement_*: a seed that misses a fit threshold (inliers, silhouette Dice, residual; not
      the ambiguity alone) also gets the ``placement_keep`` best poses of a search without
      features (:func:`v2r.rigid.placement.placement_poses`: the patch laid on the preop at
      ``placement_anchors`` vertices, ``placement_turns`` turns each) among the retry's
      hypotheses (0 anchors = never): on a liver like segmentation output FPFH may draw no
      hypothesis near the truth. FPFH's seed only: a seed on ``ExternalMatches`` (the
      amortized network's) that fits badly falls back to FPFH's, which has it.
    placement_check_anchors, placement_rival_deg: a seed that passes every threshold is
      checked by the same search at ``placement_check_anchors`` anchors (only to doubt it,
      never to move it): a placed pose at least ``placement_rival_deg`` away in rotation that
      ties with the winner as an FPFH rival must (residual, and masks or inliers) makes the
      seed low-confidence. A half-turn that fits its patch well passes every other threshold,
      and FPFH may never draw the true pose to be its rival. 30°, one of the search's turns: a
      placed pose nearer is the seed's own basin that the search's few ICP steps did not
      finish. 40 anchors found the same rivals as 120 on the issue-34 sets in half the time
      (benchmarks/results/accuracy-issue34.md, session 17). 0 anchors = no check.
    """

    method: str = "prosac"
    scale: str = "bounded"
    scale_bounds: tuple[float, float] = (0.8, 1.25)
    # observations
    outlier_neighbours: int = 20
    outlier_std_ratio: float = 2.0
    # features
    voxel_fraction: float = 0.02
    normal_radius_voxels: float = 2.0
    feature_radius_voxels: float = 5.0
    features_per_view: bool = True
    smooth_radius_voxels: float = 1.0
    model_density: float = 3.0
    min_matches: int = 12
    min_points: int = 200
    # PROSAC
    inlier_tol_voxels: float = 1.5
    min_edge_voxels: float = 3.0
    normal_tol_deg: float = 20.0
    max_samples: int = 60000
    min_samples: int = 8192
    guided_sampling: bool = True
    ramp_samples: int = 20000
    confidence: float = 0.999
    hypotheses: int = 24
    distinct_deg: float = 8.0
    distinct_voxels: float = 2.0
    # refinement
    refine: int = 4
    surface_spacing_voxels: float = 0.25
    icp_voxels: float = 0.5
    icp_points: int = 800
    icp_trim: float = 0.9
    icp_max_dist_voxels: float = 3.0
    icp_iterations: int = 10
    plane_iterations: int = 10
    polish_iterations: int = 30
    polish_points: int = 2500
    kernel_voxels: float = 1.0
    # choice and confidence
    silhouette_px: int = 160
    tie_ratio: float = 0.25
    inlier_mm: float = 3.0
    min_inlier_ratio: float = 0.5
    min_dice: float = 0.9
    max_rms_mm: float = 3.0
    ambiguous_deg: float = 10.0
    ambiguous_dice: float = 0.02
    ambiguous_inliers: float = 0.03
    retry_budget: float = 4.0
    patch_flip: bool = True
    placement_anchors: int = 120
    placement_turns: int = 12
    placement_keep: int = 6
    placement_check_anchors: int = 40
    placement_rival_deg: float = 30.0

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "scale_bounds": "(0, inf)", "outlier_neighbours": "[1, 1000]", "outlier_std_ratio": "(0, inf)",
        "voxel_fraction": "(0, 0.5]", "normal_radius_voxels": "(0, inf)",
        "feature_radius_voxels": "(0, inf)", "smooth_radius_voxels": "[0, inf)", "model_density": "(0, 100]",
        "min_matches": "[3, inf)", "min_points": "[0, inf)", "inlier_tol_voxels": "(0, inf)",
        "min_edge_voxels": "[0, inf)", "normal_tol_deg": "(0, 180]", "max_samples": "[1, 10000000]",
        "min_samples": "[1, inf)", "ramp_samples": "[1, inf)", "confidence": "(0, 1)",
        "hypotheses": "[1, inf)", "distinct_deg": "[0, 180]", "distinct_voxels": "[0, inf)",
        "refine": "[1, inf)", "surface_spacing_voxels": "(0, inf)", "icp_voxels": "(0, inf)",
        "icp_points": "[3, inf)", "icp_trim": "(0, 1]", "icp_max_dist_voxels": "(0, inf)",
        # ICP stops early only once a step moves the pose by under its tolerance, which need not come:
        # 1e9 had not ended after 60 s on the demo case; 1000 is 33-100 x
        # the defaults
        "icp_iterations": "[0, 1000]", "plane_iterations": "[0, 1000]", "polish_iterations": "[0, 1000]",
        "polish_points": "[3, inf)", "kernel_voxels": "(0, inf)", "silhouette_px": "[16, 4096]",
        "tie_ratio": "[0, inf)", "inlier_mm": "(0, inf)", "min_inlier_ratio": "[0, 1]", "min_dice": "[0, 1]",
        "max_rms_mm": "(0, inf)", "ambiguous_deg": "[0, 180]", "ambiguous_dice": "[0, 1]", "ambiguous_inliers": "[0, 1]",
        "retry_budget": "[0, inf)", "placement_anchors": "[0, 100000]", "placement_turns": "[1, 360]",
        "placement_keep": "[1, 1000]",
        "placement_check_anchors": "[0, 100000]", "placement_rival_deg": "[0, 180]",
    }

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown rigid method {self.method!r} (choose from {', '.join(METHODS)})")
        if self.scale not in SCALES:
            raise ValueError(f"unknown scale mode {self.scale!r} (choose from {', '.join(SCALES)})")
        lo, hi = (float(x) for x in self.scale_bounds)
        if not 0 < lo <= 1.0 <= hi:
            raise ValueError(f"scale_bounds must satisfy 0 < low <= 1 <= high, got {self.scale_bounds}")
        # each in range, together they can still ask for 1e13 samples of the preop surface
        d = RigidSettings  # the class's fields hold the defaults
        for what, step, default in (("voxel_fraction x surface_spacing_voxels",
                                     self.voxel_fraction * self.surface_spacing_voxels,
                                     d.voxel_fraction * d.surface_spacing_voxels),
                                    ("voxel_fraction / model_density",
                                     self.voxel_fraction / self.model_density if self.model_density > 0 else 1.0,
                                     d.voxel_fraction / d.model_density)):
            if step < MIN_SURFACE_STEP:
                raise ValueError(f"{what} = {step:.3g} would sample the preop every {step:.3g} of its diagonal, "
                                 f"about {1.0 / step**2:.2g} points; keep it >= {MIN_SURFACE_STEP:g} (the "
                                 f"defaults give {default:.3g})")
        retry = self.max_samples * max(1.0, self.retry_budget)
        if retry > MAX_PROSAC_SAMPLES:
            raise ValueError(f"max_samples x retry_budget = {retry:.3g} PROSAC samples on a retry; keep it <= "
                             f"{MAX_PROSAC_SAMPLES:.0e} (the defaults give {d.max_samples * d.retry_budget:.3g})")
        object.__setattr__(self, "scale_bounds", (lo, hi))

    @property
    def bounds(self) -> tuple[float, float]:
        """The scale interval in force: (1, 1) when the scale is fixed."""
        return (1.0, 1.0) if self.scale == "fixed" else self.scale_bounds


@dataclass(frozen=True, eq=False)
class Candidate:
    """A refined hypothesis. transform: preop → world; rms_mm: trimmed RMS of the
    observation → model residuals; inlier_ratio: observations within ``inlier_mm``;
    dice: mean low-resolution silhouette Dice; prosac_score: its PROSAC score (0 for weak)."""

    transform: Similarity
    rms_mm: float
    inlier_ratio: float
    dice: float
    prosac_score: float

    def to_json(self) -> dict:
        """The candidate as result.json holds it (mm)."""
        return {"transform": self.transform.to_json(), "rms_mm": self.rms_mm, "inlier_ratio": self.inlier_ratio,
                "silhouette_dice": self.dice}


@dataclass(frozen=True, eq=False)
class RigidSeed:
    """The rigid seed of a case.

    transform: similarity preop → world. inlier_ratio: fraction of the (outlier-filtered)
    observations within ``settings.inlier_mm`` of the posed surface; rms_mm: their trimmed
    RMS distance (best ``icp_trim`` fraction, mm); dice: mean silhouette Dice at the
    working resolution; low_confidence and reasons: which thresholds it missed.
    timings: seconds per stage. candidates: the refined hypotheses, the winner first.
    rival_deg: the rotation to a different candidate pose that fits about as well (the
    "ambiguous" doubt), None when there is none. placed_rival: the placement check's pose that
    fits about as well ``placed_rival_deg`` away (its doubt; not among the candidates), None
    when the check found none or did not run. check_due: the placement check is still to run
    on this seed (``rigid_seed(check=False)``; :func:`placement_check` runs it).
    """

    transform: Similarity
    inlier_ratio: float
    rms_mm: float
    dice: float
    low_confidence: bool
    reasons: tuple[str, ...]
    method: str
    voxel_mm: float
    n_observed: int
    n_matches: int
    samples_drawn: int
    timings: dict = field(default_factory=dict)
    candidates: tuple[Candidate, ...] = ()
    rival_deg: float | None = None
    placed_rival: Candidate | None = None
    check_due: bool = False

    @property
    def placed_rival_deg(self) -> float | None:
        """The rotation (degrees) from the seed's pose to ``placed_rival``'s; None without one."""
        return None if self.placed_rival is None else rotation_angle_deg(self.transform.rotation,
                                                                        self.placed_rival.transform.rotation)

    def confidence(self) -> dict:
        """The confidence figure as plain JSON-ready values."""
        return {"inlier_ratio": self.inlier_ratio, "rms_mm": self.rms_mm, "silhouette_dice": self.dice,
                "low_confidence": self.low_confidence, "reasons": list(self.reasons)}


@dataclass(frozen=True, eq=False)
class ExternalMatches:
    """Putative correspondences supplied by the caller (e.g. a learned matcher), best first.

    model_points, model_normals: (M, 3) preop frame, mm, outward unit normals;
    obs_points, obs_normals: (M, 3) world frame, mm, unit normals towards the cameras;
    confidence: (M,) in [0, 1], non-increasing (PROSAC draws from the top first) and
    weighting each match in the hypotheses' inlier score. ``method`` names them in the result.
    """

    model_points: np.ndarray
    model_normals: np.ndarray
    obs_points: np.ndarray
    obs_normals: np.ndarray
    confidence: np.ndarray
    method: str = "external"

    def __len__(self) -> int:
        return len(self.model_points)


@dataclass(frozen=True, eq=False)
class _Model:
    """The preop surface, centred: vertices (V, 3) = preop − centre (mm)."""

    centre: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    surface: ModelSurface

    def to_preop(self, pose: Similarity) -> Similarity:
        """A centred-model → world pose as preop → world."""
        return pose.compose(Similarity(1.0, np.eye(3), -self.centre))


# Preop-only items of the patient cache (v2r.io.cache): drawn from the seed's generator, so
# each carries the generator's state after it and PROSAC's draws stay the same on a hit.
RIGID_SURFACE = Kind("rigid-surface", 1,
                     lambda it: {"samples": it[0][0], "normals": it[0][1], "rng_after": np.array(it[1])},
                     lambda d: ((d["samples"], d["normals"]), str(d["rng_after"])))
RIGID_FEATURES = Kind("rigid-features", 1,
                      lambda it: {"points": it[0].points, "normals": it[0].normals, "features": it[0].features,
                                  "rng_after": np.array(it[1])},
                      lambda d: (FeatureCloud(d["points"], d["normals"], d["features"]), str(d["rng_after"])))


def preop_model(vertices: np.ndarray, faces: np.ndarray, s: RigidSettings,
                rng: np.random.Generator) -> tuple[_Model, float]:
    """The centred model and its sampled surface (a patient-cache item), and the voxel, mm."""
    verts = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    centre = verts.mean(0)
    voxel = float(np.linalg.norm(np.ptp(verts, 0))) * s.voxel_fraction
    vc = verts - centre
    spacing = s.surface_spacing_voxels * voxel
    samples, normals = fetch_random(RIGID_SURFACE, (vc, faces, spacing), rng,
                                    lambda r: plane_samples(vc, faces, spacing, r))
    return _Model(centre, vc, faces, ModelSurface.from_samples(vc, faces, samples, normals, spacing)), voxel


def _model_features(model: _Model, voxel: float, s: RigidSettings, rng) -> FeatureCloud:
    """P's FPFH (a patient-cache item)."""
    nr, fr = s.normal_radius_voxels * voxel, s.feature_radius_voxels * voxel
    return fetch_random(RIGID_FEATURES, (model.vertices, model.faces, voxel, nr, fr, s.model_density), rng,
                        lambda r: model_features(model.vertices, model.faces,
                                                 outward_vertex_normals(model.vertices, model.faces), voxel,
                                                 nr, fr, r, s.model_density))


def prepare_rigid(vertices: np.ndarray, faces: np.ndarray, settings: RigidSettings = RigidSettings(),
                  seed: int = 0) -> None:
    """Build the rigid seed's preop items for ``seed`` into the patient cache (``v2r prepare``)."""
    rng = np.random.default_rng(seed)
    model, voxel = preop_model(vertices, faces, settings, rng)
    if settings.method == "prosac":
        _model_features(model, voxel, settings, rng)


def _observations(case, s: RigidSettings):
    """Merged, outlier-filtered Q: (points (N, 3) world mm, origins (N, 3), view index (N,))."""
    pts, origins, which = [], [], []
    for i, v in enumerate(case.views):
        p, o = merge_views([v])
        keep = statistical_inliers(p, s.outlier_neighbours, s.outlier_std_ratio)
        pts.append(p[keep]), origins.append(o[keep]), which.append(np.full(int(keep.sum()), i))
    return np.concatenate(pts), np.concatenate(origins), np.concatenate(which)


def _observation_features(q, origins, which, voxel, s: RigidSettings) -> list[FeatureCloud]:
    nr, fr, sr = s.normal_radius_voxels * voxel, s.feature_radius_voxels * voxel, s.smooth_radius_voxels * voxel
    if not s.features_per_view:
        return [observation_features(q, origins, voxel, nr, fr, sr)]
    return [observation_features(q[which == i], origins[which == i], voxel, nr, fr, sr)
            for i in np.unique(which) if (which == i).sum() >= 3]


def _pooled_matches(obs: list[FeatureCloud], model: FeatureCloud):
    """Matches of every observation cloud against the model, ranked together by ratio.
    Returns (model points (M, 3), obs points (M, 3), model normals, obs normals, ratio (M,))."""
    parts = []
    for o in obs:
        m: Matches = mutual_matches(o.features, model.features)
        parts.append((model.points[m.model], o.points[m.obs], model.normals[m.model], o.normals[m.obs], m.ratio))
    if not parts:
        z = np.zeros((0, 3))
        return z, z, z, z, np.zeros(0)
    cat = [np.concatenate(x) for x in zip(*parts)]
    order = np.argsort(cat[4], kind="stable")
    return tuple(x[order] for x in cat)


def _refine(obs: np.ndarray, model: _Model, init: Similarity, voxel: float, s: RigidSettings,
            iterations: int, plane_iterations: int, tol_mm: float) -> Similarity:
    """Trimmed point-to-point ICP (bounded scale), then trimmed Tukey point-to-plane."""
    kw = dict(scale_bounds=s.bounds, trim=s.icp_trim, max_dist=s.icp_max_dist_voxels * voxel)
    pose = init
    if iterations > 0:
        pose = trimmed_icp_point_to_point(obs, model.surface, pose, iterations=iterations, **kw).pose
    return trimmed_icp_point_to_plane(obs, model.surface, pose, kernel_mm=s.kernel_voxels * voxel,
                                      iterations=plane_iterations, tol_mm=tol_mm, **kw).pose


@dataclass(frozen=True, eq=False)
class _Putative:
    """Ranked matches, best first: model points / normals (M, 3) in the centred model frame,
    observed points / normals (M, 3) world; obs: (K, 3) every observation feature point."""

    src: np.ndarray
    dst: np.ndarray
    src_n: np.ndarray
    dst_n: np.ndarray
    obs: np.ndarray
    weights: np.ndarray | None = None


def _putative(q, origins, which, model: _Model, voxel: float, s: RigidSettings, rng, timings) -> _Putative:
    """FPFH of P and of each view's Q, and their pooled mutual matches."""
    t = time.perf_counter()
    pf = _model_features(model, voxel, s, rng)
    of = _observation_features(q, origins, which, voxel, s)
    timings["features"] = time.perf_counter() - t
    t = time.perf_counter()
    src, dst, src_n, dst_n, _ = _pooled_matches(of, pf)
    timings["matching"] = time.perf_counter() - t
    obs = np.concatenate([o.points for o in of]) if of else np.zeros((0, 3))
    return _Putative(src, dst, src_n, dst_n, obs)


def _external_putative(matches: ExternalMatches, q: np.ndarray, model: _Model, voxel: float) -> _Putative:
    """Caller-supplied matches in the seed's frames; hypotheses are scored on Q at ``voxel``."""
    obs, _ = voxel_downsample(q, voxel)
    src = np.asarray(matches.model_points, dtype=np.float64).reshape(-1, 3) - model.centre
    return _Putative(src, np.asarray(matches.obs_points, dtype=np.float64).reshape(-1, 3),
                     np.asarray(matches.model_normals, dtype=np.float64).reshape(-1, 3),
                     np.asarray(matches.obs_normals, dtype=np.float64).reshape(-1, 3), obs,
                     np.asarray(matches.confidence, dtype=np.float64).reshape(-1))


def _hypotheses(m: _Putative, model: _Model, voxel: float, s: RigidSettings, rng, budget: float = 1.0):
    """PROSAC hypotheses (centred model → world), the ``refine`` best by observation → model
    score. ``budget`` multiplies the sample counts. Returns ([(pose, PROSAC score)], samples drawn)."""
    if len(m.src) < max(s.min_matches, 3):
        return [], 0
    tol = s.inlier_tol_voxels * voxel
    res = prosac(m.src, m.dst, m.src_n, m.dst_n, rng, scale_bounds=s.bounds, tol=tol,
                 min_edge=s.min_edge_voxels * voxel, normal_tol_deg=s.normal_tol_deg,
                 max_samples=int(budget * s.max_samples), min_samples=int(budget * s.min_samples),
                 ramp_samples=int(budget * s.ramp_samples), confidence=s.confidence, keep=s.hypotheses,
                 guided=s.guided_sampling, distinct_deg=s.distinct_deg, distinct_mm=s.distinct_voxels * voxel,
                 weights=m.weights)
    # Rank on observation → model residuals over all of Q, not on the matches alone.
    scored = []
    for h in res.hypotheses:
        pose = Similarity(h.scale, h.rotation, h.translation)
        d = residuals(m.obs, model.surface, pose)
        scored.append((float(np.maximum(1.0 - (d / tol) ** 2, 0.0).sum()), -h.drawn_at, pose, h.score))
    scored.sort(key=lambda x: (-x[0], -x[1]))
    return [(pose, score) for _, _, pose, score in scored[: s.refine]], res.samples_drawn


class _Judge:
    """Refines hypotheses and scores them: trimmed residual, inliers, silhouette agreement."""

    def __init__(self, case, model: _Model, q: np.ndarray, voxel: float, s: RigidSettings):
        self.model, self.voxel, self.s = model, voxel, s
        self.verts = model.vertices + model.centre
        obs, _ = voxel_downsample(q, s.icp_voxels * voxel)
        self.coarse_obs = stride_subsample(obs, s.icp_points)
        self.polish_obs = stride_subsample(obs, s.polish_points)
        self.lowres = low_res_views(case.views, s.silhouette_px)

    def candidate(self, pose: Similarity, obs: np.ndarray, score: float) -> Candidate:
        d = residuals(obs, self.model.surface, pose, exact=True)
        preop_pose = self.model.to_preop(pose)
        # views whose pixels are all ignored say nothing; with none known the Dice is NaN
        dice = mean_known(silhouette_agreement(preop_pose.apply(self.verts), self.model.faces, self.lowres))
        return Candidate(preop_pose, trimmed_rms(d, self.s.icp_trim), float((d <= self.s.inlier_mm).mean()), dice,
                         score)

    def coarse(self, hyps) -> list[tuple[Similarity, Candidate]]:
        """Each hypothesis through a short trimmed ICP on ``icp_points`` observations."""
        s = self.s
        out = []
        for pose, score in hyps:
            fine = _refine(self.coarse_obs, self.model, pose, self.voxel, s, s.icp_iterations, s.plane_iterations,
                           1e-2)
            out.append((fine, self.candidate(fine, self.coarse_obs, score)))
        return out

    def polish(self, pose: Similarity, score: float) -> Candidate:
        s = self.s
        fine = _refine(self.polish_obs, self.model, pose, self.voxel, s, 0, s.polish_iterations, 1e-3)
        return self.candidate(fine, self.polish_obs, score)


def _doubts(best: Candidate, rival: float | None, n_obs: int, n_matches: int | None, s: RigidSettings):
    """Why a seed may be wrong: the confidence thresholds it misses (empty if none); rival:
    :func:`_rival` of the winner against the other candidates."""
    reasons = []
    if n_obs < s.min_points:
        reasons.append(f"only {n_obs} observed points after outlier removal (clouds too sparse)")
    if n_matches is not None and n_matches < s.min_matches:
        reasons.append(f"only {n_matches} feature matches (clouds too sparse or featureless)")
    if best.inlier_ratio < s.min_inlier_ratio:
        reasons.append(f"inlier ratio {best.inlier_ratio:.2f} < {s.min_inlier_ratio:.2f}")
    if np.isnan(best.dice):
        reasons.append("no view has a known silhouette pixel (ignore.png covers everything): the masks cannot "
                       "confirm the pose")
    elif best.dice < s.min_dice:
        reasons.append(f"silhouette Dice {best.dice:.2f} < {s.min_dice:.2f}")
    if best.rms_mm > s.max_rms_mm:
        reasons.append(f"trimmed RMS {best.rms_mm:.2f} mm > {s.max_rms_mm:.2f} mm")
    if rival is not None:
        reasons.append(rival_reason(rival))
    return reasons


def rival_reason(rival_deg: float) -> str:
    """The doubt of a seed with a rival pose ``rival_deg`` degrees away (``RigidSeed.rival_deg``)."""
    return f"ambiguous: another pose {rival_deg:.0f} deg away fits about as well (residual, and masks or inliers)"


def _fit_doubted(best: Candidate, s: RigidSettings) -> bool:
    """The seed misses a threshold on its own fit (inliers, silhouette Dice, residual)."""
    return bool(best.inlier_ratio < s.min_inlier_ratio or best.dice < s.min_dice or best.rms_mm > s.max_rms_mm)


def patch_flipped(pose: Similarity, observed: np.ndarray, matches: _Putative, tol_mm: float) -> list[Similarity]:
    """The poses the features confuse ``pose`` with: its rotation followed by half a turn about
    each of the observed patch's principal axes, at scale 1, each placed where the most
    matches agree.

    pose: centred model → world; observed: (N, 3) world mm; matches: the putative matches
    (centred model frame → world); tol_mm: how near two matches' translations agree. Returns
    three poses: the turn about the patch's normal (its least principal axis), then about the
    axes in its plane, shorter first. A patch that covers a tenth of a smooth liver is nearly
    flat and nearly symmetric about these axes, and its features match it almost as well
    turned half a turn, often to another part of the liver: so a flip keeps only the rotation,
    and the translation is the one most matches vote for under it (each match's
    ``dst - R src``, the largest cluster's mean). On a test case of ``../shared``'s sofa-liver2 (17 % seen) the seed was 177° off
    about the normal, PROSAC had drawn no hypothesis within 130° of the truth, and the flip,
    refined, came within 7° of it and fitted better on every score; on a liver like
    segmentation output (14 % seen) the seed was 177° off about the patch's long axis, and
    that flip, refined, came within 10° of the truth and tied it.
    """
    from scipy.spatial import cKDTree

    from ..geometry.transform import rotation_from_axis_angle

    q = np.asarray(observed, dtype=np.float64)
    _, axes = principal_axes(q)
    flips = []
    for axis in axes.T:
        rotation = rotation_from_axis_angle(axis * np.pi) @ pose.rotation
        votes = matches.dst - matches.src @ rotation.T
        tree = cKDTree(votes)  # not the (M, M) distances: a large cloud has thousands of matches
        densest = int(np.argmax(tree.query_ball_point(votes, tol_mm, return_length=True)))
        flips.append(Similarity(1.0, rotation, votes[tree.query_ball_point(votes[densest], tol_mm)].mean(0)))
    return flips


def _setup(case, s: RigidSettings, rng: np.random.Generator):
    """What every seed works on: the centred model, the voxel (mm), the merged filtered
    observations (points, origins, view index) and the judge of poses."""
    model, voxel = preop_model(case.preop.vertices, case.preop.faces, s, rng)
    obs = _observations(case, s)
    return model, voxel, obs, _Judge(case, model, obs[0], voxel, s)


@on_one_blas_thread
def rigid_seed(case, settings: RigidSettings = RigidSettings(), seed: int = 0,
               matches: ExternalMatches | None = None, check: bool = True) -> RigidSeed:
    """Register the preop liver rigidly (similarity, bounded scale) to the case's observations.

    matches: putative correspondences from elsewhere (a learned matcher) used instead of
    FPFH's; everything after the matching (PROSAC, ICP, the choice, the confidence and
    its retry) is the same. ``settings.method`` must then be "prosac".

    case: a :class:`v2r.io.case.Case`; seed: drives the only randomness (model sampling and
    PROSAC), so the same case, settings and seed give the same transform.
    Every hypothesis is refined coarsely (``icp_points`` observations, few steps) and
    judged; the winner is polished on up to ``polish_points`` observations. When the
    winner misses a confidence threshold, PROSAC runs again with ``retry_budget`` times the
    samples (a wrong seed is usually a search that ended before the right sample came) and
    the candidates of both runs compete. check: run the placement check on a seed that
    passes every threshold now; False leaves it due (``check_due``) for
    :func:`placement_check`, which gives the same seed later (``v2r register`` runs it in the
    seed's child beside the fit: it only doubts a seed, so the fit does not wait for it).
    """
    s = settings
    rng = np.random.default_rng(seed)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    model, voxel, (q, origins, which), judge = _setup(case, s, rng)
    timings["observations"] = time.perf_counter() - t0

    weak = [(Similarity(1.0, np.eye(3), q.mean(0)), 0.0)]  # the liver centre on the observations' centroid
    n_matches, samples, putative = None, 0, None
    t = time.perf_counter()
    if matches is not None and s.method != "prosac":
        raise ValueError("external matches need method 'prosac'")
    if s.method == "prosac":
        if matches is not None:
            putative = _external_putative(matches, q, model, voxel)
            timings["matching"] = time.perf_counter() - t
        else:
            putative = _putative(q, origins, which, model, voxel, s, rng, timings)
        n_matches = len(putative.src)
        t = time.perf_counter()
        hyps, samples = _hypotheses(putative, model, voxel, s, rng)
        timings["prosac"] = time.perf_counter() - t
        t = time.perf_counter()
    refined = judge.coarse(hyps if putative is not None and hyps else weak)
    flips: list[Candidate] = []
    if s.patch_flip and putative is not None and hyps:
        lead = choose([c for _, c in refined], s.tie_ratio)
        pose = next(p for p, c in refined if c is lead)
        # votes within twice PROSAC's tolerance: a vote carries both points' errors
        flipped = judge.coarse([(p, 0.0) for p in
                                patch_flipped(pose, q, putative, 2.0 * s.inlier_tol_voxels * voxel)])
        refined, flips = refined + flipped, [c for _, c in flipped]
    timings["refine"] = time.perf_counter() - t

    def settle(refined):
        cands = [c for _, c in refined]
        winner = choose(cands, s.tie_ratio)
        k = next(i for i, c in enumerate(cands) if c is winner)
        best = judge.polish(refined[k][0], winner.prosac_score)
        # a flip that lost on residual is no candidate for the later stages to rank again
        others = [c for i, c in enumerate(cands)
                  if i != k and (not any(c is f for f in flips) or c.rms_mm <= winner.rms_mm * (1.0 + s.tie_ratio))]
        rival = _rival(best, others, s)
        rival = None if rival is None else rival[0]
        return best, others, rival, _doubts(best, rival, len(q), n_matches, s)

    t = time.perf_counter()
    best, others, rival, reasons = settle(refined)
    timings["polish"] = time.perf_counter() - t
    searched = False  # the placement search's poses already among the candidates
    if reasons and putative is not None and s.retry_budget > 0 and n_matches >= s.min_matches:
        t = time.perf_counter()
        more, extra = _hypotheses(putative, model, voxel, s, rng, s.retry_budget)
        samples += extra
        if s.placement_anchors > 0 and matches is None and _fit_doubted(best, s):
            t_place = time.perf_counter()
            more = more + _placed(q, origins, model, s, s.placement_anchors)
            searched = True
            timings["placement"] = time.perf_counter() - t_place
        best, others, rival, reasons = settle(refined + judge.coarse(more))
        timings["retry"] = time.perf_counter() - t
    # a seed searched already had the placed poses among its rivals (at ambiguous_deg)
    due = not reasons and s.placement_check_anchors > 0 and matches is None and not searched
    timings["total"] = time.perf_counter() - t0
    method = s.method if matches is None else matches.method
    rs = RigidSeed(best.transform, best.inlier_ratio, best.rms_mm, best.dice, bool(reasons), tuple(reasons),
                   method, voxel, len(q), n_matches or 0, samples, timings, (best, *others), rival, check_due=due)
    return _checked(rs, q, origins, model, judge, s) if check else rs


@on_one_blas_thread
def placement_check(case, rs: RigidSeed, settings: RigidSettings = RigidSettings(), seed: int = 0) -> RigidSeed:
    """``rs`` with the placement check run if it is due (``rs.check_due``: ``rigid_seed``
    with ``check=False``), else ``rs`` itself: the seed ``rigid_seed(case, settings, seed)``
    gives. A placed pose at least ``placement_rival_deg`` away that ties with the seed makes it
    low-confidence (``placed_rival``); the pose and the candidates stay. Its seconds are
    ``timings["placement_check"]``, apart from the search's ``total``."""
    if not rs.check_due:
        return rs
    model, _, (q, origins, _), judge = _setup(case, settings, np.random.default_rng(seed))
    return _checked(rs, q, origins, model, judge, settings)


def _checked(rs: RigidSeed, q: np.ndarray, origins: np.ndarray, model: _Model, judge: "_Judge",
             s: RigidSettings) -> RigidSeed:
    """:func:`placement_check` on the seed's own observations q, origins (N, 3) world mm,
    centred model and judge."""
    if not rs.check_due:
        return rs
    t = time.perf_counter()
    placed = judge.coarse(_placed(q, origins, model, s, s.placement_check_anchors))
    hit = _rival(rs.candidates[0], [c for _, c in placed], s, s.placement_rival_deg)
    timings = {**rs.timings, "placement_check": time.perf_counter() - t}
    if hit is None:
        return replace(rs, timings=timings, check_due=False)
    reason = (f"ambiguous: the seen patch also fits {hit[0]:.0f} deg away (a placement found without features: "
              f"residual, and masks or inliers, as good)")
    return replace(rs, low_confidence=True, reasons=(*rs.reasons, reason), timings=timings, placed_rival=hit[1],
                   check_due=False)


def turned_candidates(case, candidates, settings: RigidSettings = RigidSettings(), turns_deg=(10.0, 20.0, 30.0),
                      seed: int = 0, distinct_deg: float = 5.0) -> list[Candidate]:
    """More starts around grossly doubtful candidates: each of ``candidates`` turned by ±each
    of ``turns_deg`` about the world axes (view0's camera axes) through the posed preop
    centroid, refined like a PROSAC hypothesis (the short trimmed ICP on ``icp_points``
    observations) and judged. Returns the results at least ``distinct_deg`` from the given
    candidates and from each other, in the order made (a pose a narrow search never drew
    may still be found from a few tens of degrees away; docs/tto.md, multi-start).
    """
    model, _, _, judge = _setup(case, settings, np.random.default_rng(seed))
    centre = np.asarray(case.preop.vertices, dtype=np.float64).mean(0)
    to_model = Similarity(1.0, np.eye(3), model.centre)  # the judge's poses are of the centred model
    starts = [(turned_about(c.transform, axis * np.radians(deg) * sign, centre).compose(to_model), 0.0)
              for c in candidates for deg in turns_deg for axis in np.eye(3) for sign in (-1.0, 1.0)]
    out: list[Candidate] = []
    for _, c in judge.coarse(starts):
        if all(rotation_angle_deg(c.transform.rotation, k.transform.rotation) >= distinct_deg
               for k in (*candidates, *out)):
            out.append(c)
    return out


# Observed points farther than this from a posed seed are not on the part of the liver it
# fitted (a sound seed's residuals are a few mm): instruments in the masks, another organ.
SEEN_WITHIN_MM = 10.0


def metric_pose(case, pose: Similarity) -> Similarity:
    """``pose`` at scale 1, the part of the liver the views see kept in place (mm).

    The preop liver is metric, and a seed's scale soaks up depth bias and deformation alike.
    Dropped about the whole liver's centroid, a scale error of 10 % moves the seen patch by a
    tenth of its distance from that centroid, off the data the seed was fitted to. Dropped about
    the seen part instead (the posed preop vertices nearest the observed points, within
    ``SEEN_WITHIN_MM``, their area-weighted centroid; the whole liver's when none is), the
    patch stays on them.
    """
    from scipy.spatial import cKDTree

    if pose.scale == 1.0:
        return pose
    x = np.asarray(case.preop.vertices, dtype=np.float64)
    clouds = [v.points_world for v in case.views if len(v.points)]
    near = np.zeros(0, np.int64)
    if clouds:
        d, j = cKDTree(pose.apply(x)).query(np.concatenate(clouds))
        near = np.unique(j[d < SEEN_WITHIN_MM])
    # area-weighted: the patch's centre on the surface, whatever the mesh's vertex density
    w = vertex_areas(case.preop)
    keep = near if len(near) else np.arange(len(x))
    c = np.average(x[keep], axis=0, weights=w[keep])
    return Similarity(1.0, pose.rotation, pose.apply(c[None])[0] - pose.rotation @ c)


@on_one_blas_thread
def seed_from(case, transform: Similarity, settings: RigidSettings = RigidSettings(), refine: bool = True,
              seed: int = 0, method: str = "given") -> RigidSeed:
    """A rigid seed at a given pose (``v2r register --init``, ``v2r bench --init truth``),
    in place of the global search.

    transform: preop → world similarity to start from (e.g. the previous frame's result or
    a manual alignment). refine: polish it with the seed's trimmed point-to-plane ICP (the
    rigid mode's ``--init``); False keeps it exactly (the fitting modes' ``--init``, which
    refine it themselves, and ``--init truth``). The confidence figure is computed as for a
    searched seed, without the ambiguity test (there are no rivals).
    """
    s = settings
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    model, voxel, (q, _, _), judge = _setup(case, s, rng)
    pose = transform.compose(Similarity(1.0, np.eye(3), model.centre))  # the centred model's pose
    best = judge.polish(pose, 0.0) if refine else judge.candidate(pose, judge.polish_obs, 0.0)
    reasons = _doubts(best, None, len(q), None, s)
    timings = {"total": time.perf_counter() - t0}
    return RigidSeed(best.transform, best.inlier_ratio, best.rms_mm, best.dice, bool(reasons), tuple(reasons),
                     method, voxel, len(q), 0, 0, timings, (best,))


def _placed(q: np.ndarray, origins: np.ndarray, model: _Model, s: RigidSettings,
            anchors: int) -> list[tuple[Similarity, float]]:
    """The placement search's poses from ``anchors`` anchors as hypotheses (score 0): q (N, 3)
    and origins (N, 3), world mm."""
    return [(pose, 0.0) for pose, _ in placement_poses(q, origins, model.vertices, model.faces, model.surface.samples,
                                                       anchors, s.placement_turns, keep=s.placement_keep)]


def _rival(winner: Candidate, others: list[Candidate], s: RigidSettings,
           min_deg: float | None = None) -> tuple[float, Candidate] | None:
    """The nearest candidate that is a different pose (≥ ``min_deg`` degrees away, by default
    ``ambiguous_deg``) yet ties with the winner on residual and on silhouette or inliers, with
    its rotation from the winner (degrees): (angle, candidate); None if none."""
    tied = [(rotation_angle_deg(winner.transform.rotation, c.transform.rotation), c) for c in others
            if c.rms_mm <= winner.rms_mm * (1.0 + s.tie_ratio)
            and (c.dice >= winner.dice - s.ambiguous_dice
                 or abs(c.inlier_ratio - winner.inlier_ratio) <= s.ambiguous_inliers)]
    tied = [(a, c) for a, c in tied if a >= (s.ambiguous_deg if min_deg is None else min_deg)]
    return min(tied, key=lambda ac: ac[0]) if tied else None


def choose(cands: list[Candidate], tie_ratio: float) -> Candidate:
    """The winner: lowest trimmed residual, except that among hypotheses within
    ``tie_ratio`` of it (relative), the best silhouette agreement wins."""
    best_rms = min(c.rms_mm for c in cands)
    tied = [c for c in cands if c.rms_mm <= best_rms * (1.0 + tie_ratio)]
    return max(tied, key=lambda c: (round(c.dice, 6) if np.isfinite(c.dice) else -1.0, -c.rms_mm))
