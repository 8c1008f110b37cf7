"""Settings of the per-case fit, free of torch so that a pipeline loads without it. Lengths in
mm, angles in degrees unless a name says rad.

:class:`TTOSettings` is what the fit reads, one object. A pipeline TOML gives it as one section
per stage that runs (:data:`STAGES`): ``[start]`` (which of the seed's candidate poses start
the fit), ``[pose_warmup]`` (the rigid warm-up on silhouettes and clouds: the data terms, the
views, the pose and depth) and ``[siren]`` (the joint phase that fits the SIREN field, or the
elastic model's nodes; left out, it does not run). Each key belongs to one stage, so that a
pipeline states only what runs (:func:`tto_from_sections`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..nonrigid.field_settings import FieldSettings
from ..nonrigid.loss_weights import LossWeights

DEFORMATIONS = ("siren", "nodes")
DATA_TERMS = ("point", "plane")
DEPTH_SCALES = ("none", "relative", "absolute")
SILHOUETTES = ("full", "robust")
POSE_FROM = ("all", "silhouette")
POSE_PRIOR_FROM = ("start", "warmup")
GIVEN_ROTATIONS = ("free", "held")
MAX_RESCUE_TURNS = 16


@dataclass(frozen=True)
class TTOSettings:
    """The per-case optimisation (pipeline sections ``[start]``, ``[pose_warmup]``, ``[siren]``;
    :data:`STAGES` says which field is whose).

    Deformation. deformation: "siren" (the paper's field Δ(x) = SIREN(PE(x))) or "nodes"
    (free displacements of the elastic model's nodes). elastic_weight: λ of the elastic
    energy, normalised as ``E(u) / (Young's modulus · volume)``, i.e. a mean ½ strain²
    (0 = off; with "siren" the field is evaluated at the nodes). elastic_vertices: surfaces
    with more vertices are decimated to about this many before tetrahedralisation (fewer
    nodes, faster). young_kpa, poisson: the material (only ν shapes the prior; E cancels
    in the normalisation). anchor_rigid: subtract the deformation's best-fitting rigid
    motion, so the refinement alone carries the pose.

    Pose. Elasticity is blind to rigid motion, so a rotation of the whole liver can take up
    a deformed patch's local rotation for free (the drift of ``docs/tto.md``).
    pose_prior_weight: λ of a prior on the rigid refinement, ``|ω − ω₀|² / σ_R² + |δ − δ₀|² /
    σ_t²`` with σ_R = ``pose_prior_deg`` and σ_t = ``pose_prior_mm`` (0 = off; σ_t = 0: no
    translation term — the seed's translation errors, from biased depth, must stay free);
    pose_prior_from: its centre, the "start" pose or the pose at the end of the rigid
    "warmup" (then the warm-up moves the pose freely). pose_from: "all" (every term moves the
    pose) or "silhouette" (in the joint phase the surface data shape Δ only).
    given_rotation: from a start the fit was given (``--init``, a benchmark's true pose; not a
    searched seed), the rigid refinement's rotation "free" or "held" (its translation, the
    views' depth and the rest still move; :meth:`for_start`): a rigid fit of a deformed
    partial patch turns the liver to take up the patch's own motion, and a given pose's
    rotation is a measurement. Elastic ICP's pose prior still turns it, from that pose.
    Start: candidates: how many of the rigid seed's distinct candidate poses (at least
    ``candidate_deg`` apart) get the rigid warm-up, the lowest final loss starting the fit
    (1 = the seed's winner only); when the runner-up comes within ``candidate_margin``
    (relative) the result is low-confidence. rescue: when a searched seed (FPFH's or the
    network's) is ambiguous (another pose tens of degrees away fits about as well), its kept
    candidates turned by ± each of ``rescue_turns_deg`` (degrees, about three axes) and
    refined by the seed's short ICP join the ranking (:func:`v2r.rigid.seed.turned_candidates`).
    rescue_screen_iters, rescue_keep: with more than ``rescue_keep`` turned starts, each first
    gets a warm-up of ``rescue_screen_iters`` iterations, and only the ``rescue_keep`` lowest
    join the ranking (0: every turned start gets the whole warm-up).
    settle_rival_deg: a searched seed doubted for a rival pose nearer than this (degrees; 0 =
    never) is no longer doubted for it when the ranking, which then includes turned starts
    about it, has a clear winner (no runner-up within ``candidate_margin``): so near, the
    warm-up's silhouettes and depth are the finer judge of the two poses. A rival farther
    off (a half-turn) stays a doubt: the warm-up's loss can prefer the wrong one of those.

    Data. data_term: "point" (the paper's squared point-to-point CD→) or "plane" (squared
    point-to-plane distance to the nearest model point's normal). robust_mm: Geman-McClure
    scale of the data residuals, mm (0 = plain squares). normal_radius_mm: those normals are
    the surface's at this scale (:func:`v2r.geometry.mesh.smoothed_vertex_normals`; 0: each
    vertex's own). depth_scale: "none"; "relative"
    (a per-view depth scale, mean-free across the views, the liver's similarity scale
    carrying the common part); "absolute" (the preop liver is metric, so its scale is
    pinned at 1, the seed's scale dropped about the part the views see
    (``rigid.seed.metric_pose``), and each view's depth gets its own scale, starting at 1). depth_tilt: a per-view tilt of the depth across the
    image too. depth_scale_bound / depth_tilt_bound bound them (fractions of the depth).
    depth_prior_weight: λ of a prior ``mean_v a_v² / depth_prior_sigma²`` on the depth
    scales (a deformation along the line of sight looks like a depth scale; the prior says
    how large a bias to believe). outlier_removal: statistical outlier removal on each Q_v
    first (the paper denoises Q).

    Silhouette. silhouette: "full" (every pixel, or the case's ignore mask) or "robust"
    (also, without an ignore mask, leave out the holes and notches of the mask that a
    closing with a disk of ``closing_fraction`` of the image width fills).
    silhouette_dilation: the splat silhouette's 0.5 contour lies ~0.7 splat radii outside
    the outermost points, so the mask is dilated by this many splat radii before it is
    compared (0 = the paper; without it Lsil shrinks the liver, by ~12 % of the area for a
    small silhouette).

    Rendering. max_points: preop points rendered and fitted (all vertices if the mesh has
    no more). resolution: the longer side of the working images, pixels. points_per_pixel:
    K. splat_scale: splat radius in units of the projected point spacing. obs_points:
    observed points kept per view. gate / symmetric_l3d: the paper's ablations.

    Schedule. warmup_iters, iters; lr_field (SIREN) or lr_nodes (mm per step); rigid
    refinement lr_rotation (rad), lr_translation (mm), lr_scale (log) and lr_depth;
    max_scale_change bounds the scale to exp(±·) of the seed's; grad_clip (field
    parameters); patience / min_improvement: early stopping on the smoothed loss;
    max_displacement_mm: |Δ| beyond this counts as divergence. knn: neighbours of the
    kNN regularisers. weights: the paper's six λ.
    """

    deformation: str = "siren"
    elastic_weight: float = 0.0
    elastic_vertices: int = 5000
    young_kpa: float = 4.0
    poisson: float = 0.45
    anchor_rigid: bool = False
    pose_prior_weight: float = 0.0
    pose_prior_deg: float = 2.0
    pose_prior_mm: float = 3.0
    pose_prior_from: str = "start"
    pose_from: str = "all"
    given_rotation: str = "free"
    candidates: int = 1
    candidate_deg: float = 10.0
    candidate_margin: float = 0.05
    rescue: bool = False
    rescue_turns_deg: tuple[float, ...] = (10.0, 20.0, 30.0)
    rescue_screen_iters: int = 0
    rescue_keep: int = 6
    settle_rival_deg: float = 0.0
    data_term: str = "point"
    robust_mm: float = 0.0
    normal_radius_mm: float = 0.0
    depth_scale: str = "none"
    depth_tilt: bool = False
    depth_scale_bound: float = 0.1
    depth_tilt_bound: float = 0.05
    depth_prior_weight: float = 0.0
    depth_prior_sigma: float = 0.02
    outlier_removal: bool = False
    silhouette: str = "full"
    closing_fraction: float = 0.1
    silhouette_dilation: float = 0.0
    max_points: int = 6000
    resolution: int = 160
    points_per_pixel: int = 16
    splat_scale: float = 1.0
    obs_points: int = 3000
    gate: bool = True
    symmetric_l3d: bool = False
    warmup_iters: int = 30
    iters: int = 170
    lr_field: float = 1e-4
    lr_nodes: float = 0.3
    lr_rotation: float = 2e-3
    lr_translation: float = 0.3
    lr_scale: float = 1e-3
    lr_depth: float = 2e-2
    weight_decay: float = 0.0
    max_scale_change: float = 0.1
    grad_clip: float = 1.0
    patience: int = 25
    min_improvement: float = 2e-3
    max_displacement_mm: float = 60.0
    knn: int = 8
    weights: LossWeights = field(default_factory=LossWeights)
    field: FieldSettings = field(default_factory=FieldSettings)

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "elastic_weight": "[0, inf)", "elastic_vertices": "[10, inf)", "young_kpa": "(0, inf)",
        "poisson": "[0, 0.5)", "pose_prior_weight": "[0, inf)", "pose_prior_deg": "(0, 180]",
        "pose_prior_mm": "[0, inf)", "candidates": "[1, 16]", "candidate_deg": "[0, 180]",
        "candidate_margin": "[0, 1]", "rescue_turns_deg": "(0, 180]", "rescue_screen_iters": "[0, 100000]",
        "rescue_keep": "[1, 1000]", "settle_rival_deg": "[0, 180]", "robust_mm": "[0, inf)", "normal_radius_mm": "[0, 100]", "depth_scale_bound": "[0, 1)",
        "depth_tilt_bound": "[0, 1)", "depth_prior_weight": "[0, inf)", "depth_prior_sigma": "(0, 1)",
        "closing_fraction": "[0, 1]", "silhouette_dilation": "[0, 10]",
        # max_points: trimesh draws 3 x this many surface samples at once (1e9 asked for 22 GiB); a
        # million took 2 min on the demo case, 170 x the default
        "max_points": "[16, 1000000]", "resolution": "[16, 4096]", "points_per_pixel": "[1, 128]",
        "splat_scale": "(0, 10]", "obs_points": "[1, inf)",
        # a warm-up step took 0.05 s on the demo case: 1e5 of them is over an hour, 600 x the defaults
        "warmup_iters": "[0, 100000]", "iters": "[0, 100000]",
        "lr_field": "[0, inf)", "lr_nodes": "[0, inf)", "lr_rotation": "[0, inf)",
        "lr_translation": "[0, inf)", "lr_scale": "[0, inf)", "lr_depth": "[0, inf)",
        "weight_decay": "[0, inf)", "max_scale_change": "[0, 1]", "grad_clip": "(0, inf)",
        "patience": "[1, inf)", "min_improvement": "[0, 1)", "max_displacement_mm": "(0, inf)",
        "knn": "[1, 64]"
    }

    def __post_init__(self):
        object.__setattr__(self, "rescue_turns_deg", tuple(float(x) for x in self.rescue_turns_deg))
        for name, value, valid in (("deformation", self.deformation, DEFORMATIONS),
                                   ("data_term", self.data_term, DATA_TERMS),
                                   ("depth_scale", self.depth_scale, DEPTH_SCALES),
                                   ("silhouette", self.silhouette, SILHOUETTES),
                                   ("pose_from", self.pose_from, POSE_FROM),
                                   ("pose_prior_from", self.pose_prior_from, POSE_PRIOR_FROM),
                                   ("given_rotation", self.given_rotation, GIVEN_ROTATIONS)):
            if value not in valid:
                raise ValueError(f"{name} {value!r} is not one of {', '.join(valid)}")
        # each turn adds up to 6 starts per kept candidate, each one a warm-up of a second or more
        if len(self.rescue_turns_deg) > MAX_RESCUE_TURNS:
            raise ValueError(f"rescue_turns_deg lists {len(self.rescue_turns_deg)} turns; at most {MAX_RESCUE_TURNS} "
                             f"(each is 6 more starts to warm up for every candidate)")
        if self.knn >= self.max_points:  # the kNN graph is of the max_points surface samples
            raise ValueError(f"knn = {self.knn} needs max_points > {self.knn}, got {self.max_points}")

    def for_start(self, given: bool) -> "TTOSettings":
        """These settings for a fit from a start that was given (``given``) or searched."""
        import dataclasses

        if given and self.given_rotation == "held":
            return dataclasses.replace(self, lr_rotation=0.0)
        return self

    @property
    def calibrates_depth(self) -> bool:
        """Whether the views' depth gets a correction."""
        return self.depth_scale != "none" or self.depth_tilt


# Each TTOSettings field's stage: its pipeline section. weights: the data terms' λ are the
# warm-up's (the joint phase uses them too), the priors' the joint phase's.
STAGES: dict[str, tuple[str, ...]] = {
    "start": ("candidates", "candidate_deg", "candidate_margin", "rescue", "rescue_turns_deg", "rescue_screen_iters",
              "rescue_keep", "settle_rival_deg"),
    "pose_warmup": ("pose_prior_weight", "pose_prior_deg", "pose_prior_mm", "pose_prior_from", "given_rotation", "data_term",
                    "robust_mm", "normal_radius_mm", "depth_scale", "depth_tilt", "depth_scale_bound", "depth_tilt_bound",
                    "depth_prior_weight", "depth_prior_sigma", "outlier_removal", "silhouette", "closing_fraction",
                    "silhouette_dilation", "max_points", "resolution", "points_per_pixel", "splat_scale", "obs_points",
                    "gate", "symmetric_l3d", "warmup_iters", "lr_rotation", "lr_translation", "lr_scale", "lr_depth",
                    "max_scale_change", "weights"),
    "siren": ("iters", "deformation", "elastic_weight", "elastic_vertices", "young_kpa", "poisson", "anchor_rigid",
              "pose_from", "lr_field", "lr_nodes", "weight_decay", "grad_clip", "patience", "min_improvement",
              "max_displacement_mm", "knn", "field", "weights"),
}
STAGE_WEIGHTS = {"pose_warmup": ("l3d", "vis", "sil"), "siren": ("deform", "smooth", "topo")}
# the fit with its SIREN phase off: what a pipeline without [siren] runs


def check_stage_keys(table: dict, stage: str, path, section: str | None = None,
                     stages: tuple[str, ...] = tuple(STAGES), note: str = "") -> None:
    """An InputError (one line) for a key of ``table`` (a TOML table named ``section``, default
    ``stage``) that is not stage ``stage``'s, or a weight that is not its: the message names
    the stage the key belongs to where ``stages`` has it, and ``note`` after the section."""
    from ..errors import InputError

    def belongs(key, owners, suffix=""):
        owner = next((o for o, keys in owners.items() if key in keys and o != stage), None)
        return f"; it belongs in [{owner}{suffix}]" if owner and owner in stages else ""

    section = section or stage
    for key, value in table.items():
        if key not in STAGES[stage]:
            raise InputError(path, f"unknown key {key!r} in [{section}]{note}{belongs(key, STAGES)}; valid keys: "
                                   f"{', '.join(STAGES[stage])}")
        if key == "weights" and isinstance(value, dict):
            wrong = [w for w in value if w not in STAGE_WEIGHTS[stage]]
            if wrong:
                raise InputError(path, f"unknown key {wrong[0]!r} in [{section}.weights]"
                                       f"{belongs(wrong[0], STAGE_WEIGHTS, '.weights')}; valid keys: "
                                       f"{', '.join(STAGE_WEIGHTS[stage])}")


def tto_from_sections(tables: dict[str, dict], path, start: TTOSettings | None = None,
                      stages: tuple[str, ...] = tuple(STAGES)) -> TTOSettings:
    """The fit's settings from a pipeline's stage sections (``tables``: section -> TOML table;
    those of ``stages`` only), over ``start`` (a base pipeline's; None: :data:`WARMUP_ONLY`).
    A key in another stage's section, or a ``[siren]`` that leaves ``iters`` at 0 (a phase that
    would not run), is an InputError of one line."""
    from ..errors import InputError
    from ..io.settings_check import section_from_dict

    s = WARMUP_ONLY if start is None else start
    for stage in stages:
        table = tables.get(stage)
        if table is None:
            continue
        if not isinstance(table, dict):
            raise InputError(path, f"'{stage}' must be a table [{stage}]")
        check_stage_keys(table, stage, path, stages=stages)
        s = section_from_dict(TTOSettings, table, path, stage, s)
    if s.field.feature_dim:  # per-point features are the amortized network's; the fit has none to give
        raise InputError(path, f"[siren.field] feature_dim = {s.field.feature_dim}: the per-case fit gives its field "
                               "no per-point features; leave it at 0")
    if "siren" in tables and "siren" in stages and s.iters == 0:
        raise InputError(path, "[siren] iters = 0: the SIREN phase would not run; give iters >= 1, or leave out [siren]")
    return without_priors(s) if s.iters == 0 else s


def without_priors(s: TTOSettings) -> TTOSettings:
    """``s`` with the deformation priors' λ at 0 when no joint phase runs: the warm-up fits no
    deformation (an initial one, the network's, is given), so nothing may weigh its shape."""
    import dataclasses

    if s.iters:
        return s
    return dataclasses.replace(s, weights=dataclasses.replace(s.weights, deform=0.0, smooth=0.0, topo=0.0))


WARMUP_ONLY = without_priors(TTOSettings(iters=0))


def tto_to_sections(s: TTOSettings, stages: tuple[str, ...] = tuple(STAGES)) -> dict[str, dict]:
    """The inverse of :func:`tto_from_sections`, JSON-ready: the stage sections of ``stages``
    that run (no ``[siren]`` when ``iters = 0``), each with all its keys."""
    import dataclasses

    out = {}
    for stage in stages:
        if stage == "siren" and s.iters == 0:
            continue
        d = {}
        for key in STAGES[stage]:
            value = getattr(s, key)
            if key == "weights":
                value = {w: getattr(value, w) for w in STAGE_WEIGHTS[stage]}
            elif dataclasses.is_dataclass(value):
                value = dataclasses.asdict(value)
            d[key] = list(value) if isinstance(value, tuple) else value
        out[stage] = d
    return out
