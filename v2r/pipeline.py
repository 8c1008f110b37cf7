"""Pipelines: named settings (``pipelines/<name>.toml``) and ``register()``.

A pipeline is a mode plus one settings section per stage, each a frozen dataclass:

    name = "rigid"
    mode = "rigid"           # which fit runs after the rigid seed (a v2r.modes.Mode)
    [rigid]                  # RigidSettings; keys not given keep their defaults
    scale = "bounded"

``register(case, settings, seed)`` runs the rigid seed, then the mode's fit, and returns a
:class:`Registration`. A mode is one :class:`v2r.modes.Mode` record (the shipped ones are at
the end of the fits below) plus its pipeline TOML; a pipeline may hold only the sections its
mode reads. A mode with settings of its own also adds their dataclass to SECTIONS and a field
of that name to PipelineSettings. Lengths in mm.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, NamedTuple, Optional

import numpy as np

from . import modes
from .errors import InputError, missing
from .modes import Mode
from .amortized.settings import AmortizedSettings
from .nonrigid.elastic_icp import ElasticICPSettings
from .rigid import RigidSeed, RigidSettings, rigid_seed
from .rigid.seed import placement_check, seed_from
from .geometry.transform import Similarity, pose_change
from .evaluation.peers import CPDSettings
from .runtime.resources import shipped_dir
from .io.settings_check import read_toml, section_from_dict
from .tto import TTOSettings
from .tto.settings import (STAGES as TTO_STAGES, WARMUP_ONLY, check_stage_keys, tto_from_sections, tto_to_sections,
                           without_priors)
from .tto.start import choose_start  # noqa: F401  (the TTO start; also v2r.pipeline.choose_start)

if TYPE_CHECKING:
    from .evaluation.metrics import SeedMetrics

PIPELINES_DIR = shipped_dir("pipelines")

# A progress callback receives (stage, seconds) when a stage ends; long stages also report
# (stage, current loss, fraction=done) as they go.
Progress = Callable[..., None]


@dataclass(frozen=True)
class PipelineSettings:
    """A pipeline: its name, mode, and the settings of each stage."""

    name: str = "rigid"
    mode: str = "rigid"
    description: str = ""
    rigid: RigidSettings = field(default_factory=RigidSettings)
    # the per-case fit: the TOML's [start], [pose_warmup] and [siren] (v2r.tto.settings.STAGES)
    tto: TTOSettings = WARMUP_ONLY
    cpd: CPDSettings = field(default_factory=CPDSettings)
    amortized: AmortizedSettings = field(default_factory=AmortizedSettings)
    elastic_icp: ElasticICPSettings = field(default_factory=ElasticICPSettings)
    # the rigid warm-up that ranks the amortized seed against the FPFH one (amortized mode):
    # [pose_warmup]'s keys
    pose_ranking: TTOSettings = WARMUP_ONLY
    # what the user must know of the file itself (a mode left unstated), for the run's warnings;
    # not a setting
    notes: tuple[str, ...] = field(default=(), compare=False)


# TOML section -> settings dataclass (a PipelineSettings field of that name), and the TTO's
# stage sections, which together make PipelineSettings.tto. Keys outside these are errors, and
# so is a section the pipeline's mode does not read (Mode.sections).
SECTIONS: dict[str, type] = {"rigid": RigidSettings, "cpd": CPDSettings, "amortized": AmortizedSettings,
                             "elastic_icp": ElasticICPSettings, "pose_ranking": TTOSettings}
ALL_SECTIONS = (*SECTIONS, *TTO_STAGES)
TOP_LEVEL = ("name", "mode", "description", "base")


@dataclass(frozen=True, eq=False)
class Registration:
    """The result of :func:`register`.

    transform: the final rigid part of the registration, a similarity preop → world (the
    seed's, or the mode's refinement of it). seed_transform: the rigid seed's.
    rigid_vertices: (V, 3) preop vertices under ``seed_transform``, world mm (rigid.ply).
    warped_vertices: (V, 3) the registered liver (rigid + the mode's deformation; equal to
    rigid_vertices for the rigid pipeline), world mm.
    timings: seconds per stage. confidence: the rigid seed's confidence figure (JSON-ready).
    warnings: what the user must know (low confidence, sparse clouds). extra: mode-specific
    JSON-ready details. rigid_seed: the full rigid-seed result (candidates, counts).
    displacement_at: the mode's Δ anywhere, (N, 3) preop points mm -> (N, 3) Δ mm, so that
    ``transform(x + Δ(x))`` maps preop geometry (:class:`v2r.nonrigid.deformation.VolumeDeformation`);
    None when there is no deformation (the rigid pipeline). deformation_source: which stage's
    field ``displacement_at`` is, in words (:attr:`Fit.source`).
    """

    mode: str
    pipeline: str
    transform: Similarity
    rigid_vertices: np.ndarray
    warped_vertices: np.ndarray
    timings: dict
    confidence: dict
    warnings: tuple[str, ...]
    extra: dict
    rigid_seed: Optional[RigidSeed] = None
    seed_transform: Optional[Similarity] = None
    displacement_at: Optional[Callable] = None
    deformation_source: str = ""

    @property
    def low_confidence(self) -> bool:
        return bool(self.confidence.get("low_confidence", False))


# ---------------------------------------------------------------- fits per mode

@dataclass(frozen=True, eq=False)
class Fit:
    """What a mode's fit returns: warped (V, 3) world mm; transform: its refined rigid part
    (None = the seed's); extra: JSON-ready details; warnings: for the user. displacement_at:
    the deformation as a function (N, 3) preop points, mm -> (N, 3) Δ, mm, inside the volume
    too, with ``warped = transform.apply(vertices + Δ(vertices))``; None = no deformation.
    doubts: reasons the result may be wrong (they make it low-confidence). source: which
    stage's field ``displacement_at`` is, in words (result.json ``deformation.source``), so
    that the outputs need not guess it from the mode. stages: seconds of the fit's own stages
    in the order they ran ({timings key: seconds}; empty: the fit is one stage, named like the
    mode), so that result.json and the progress lines name what ran. settled: the rigid seed's
    doubts the fit settled (its reasons as the seed gave them: no longer the result's,
    result.json ``confidence.settled``)."""

    warped: np.ndarray
    transform: Optional[Similarity] = None
    extra: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    displacement_at: Optional[Callable] = None
    doubts: tuple[str, ...] = ()
    source: str = ""
    stages: dict = field(default_factory=dict)
    settled: tuple[str, ...] = ()


# A fit's stage as a timings key -> as the progress lines and the summary name it.
STAGE_LABELS = {"pose_warmup": "pose warm-up", "elastic_icp": "elastic ICP", "tto": "tto", "patient_network": "patient network"}
ELASTIC_ICP_SOURCE = "elastic ICP's node displacements (linear-elastic model, P1)"


def _fit_rigid(case, settings: PipelineSettings, seed: int, seed_result: RigidSeed, progress) -> Fit:
    """The rigid pipeline stops at the seed: warped = rigid."""
    return Fit(seed_result.transform.apply(case.preop.vertices))


def _fit_tto(case, settings: PipelineSettings, seed: int, seed_result: RigidSeed, progress) -> Fit:
    """Test-time optimisation from the rigid seed (v2r.tto), from the best of its distinct
    candidate poses by the data (:func:`choose_start`)."""
    from .tto.start import fit_from

    t = time.perf_counter()
    start = choose_start(case, seed_result, settings.tto, seed, rigid=settings.rigid)
    r = fit_from(case, start, settings.tto, seed, _tto_progress(progress, settings.tto))
    return _tto_from_start(case, settings, seed, start, r, started=t)


def _tto_stage(s: TTOSettings) -> str:
    """The timings key of the TTO's run: with ``iters = 0`` only its rigid pose warm-up runs."""
    return "pose_warmup" if s.iters == 0 else "tto"


def _tto_from_start(case, settings: PipelineSettings, seed: int, start, r, extra: dict | None = None,
                    started: float | None = None) -> Fit:
    """The Fit of a TTO run ``r`` from ``start`` (:func:`choose_start`): its record under
    ``extra["tto"]["start"]`` and how far the warm-up moved it (``pose_moved_deg``, ``pose_moved_mm``:
    the posed preop centroid, mm), elastic ICP after it with the prior centred on the start or the
    warm-up's pose (``ElasticICPSettings.prior_centre``; its σ as the start's kind wants,
    ``ElasticICPSettings.for_start``), the start's doubts (the tto and
    amortized+tto modes alike). started: when the TTO's part began (``time.perf_counter``), so
    that it and elastic ICP are timed apart."""
    fit = _tto_fit(r, extra, settings.tto)
    fit.extra["tto"]["start"] = {**start.record, "given": start.given}
    turned, shifted = pose_change(r.start, fit.transform, np.asarray(case.preop.vertices).mean(0))
    fit.extra["tto"].update(pose_moved_deg=turned, pose_moved_mm=shifted)
    t = time.perf_counter()
    s = settings.elastic_icp.for_start(start.given)
    centre = s.prior_centre(start.given, r.start, fit.transform)
    loose = _refine_elastic(case, s, fit, r.depth_corrections, centre, seed)
    fit = _given_held(case, s, fit, loose, r.depth_corrections, centre, seed) if start.given else loose
    stages = {} if started is None else {_tto_stage(settings.tto): t - started}
    if "elastic_icp" in fit.extra:
        stages["elastic_icp"] = time.perf_counter() - t
    return dataclasses.replace(fit, doubts=fit.doubts + start.doubts, warnings=fit.warnings + start.doubts,
                               settled=start.settled, stages=stages)


def _given_held(case, s: ElasticICPSettings, before: Fit, loose: Fit, depth_corrections, centre: Similarity,
                seed: int) -> Fit:
    """From a given start: elastic ICP's fit ``loose`` under the start's prior, or, when that
    turned the pose by no more than ``s.given_hold_deg`` (the clouds agree with the start's
    rotation), the stage again from the same warm-up (``before``) with the start held firmly
    (:meth:`ElasticICPSettings.held`). From the true pose the looser prior lets the pose slide
    with the seen patch's own motion; from a start 5° off it must let the data turn it
    (benchmarks/results/accuracy-issue34.md, session 21). Recorded under
    ``extra["elastic_icp"]["given_hold"]``."""
    turned = loose.extra.get("elastic_icp", {}).get("pose_moved_deg")
    if s.given_hold_deg <= 0 or turned is None:  # off, or no elastic ICP ran
        return loose
    record = {"turned_deg": turned, "at_most_deg": s.given_hold_deg, "held": turned <= s.given_hold_deg}
    fit = _refine_elastic(case, s.held(), before, depth_corrections, centre, seed) if record["held"] else loose
    fit.extra["elastic_icp"]["given_hold"] = record
    return fit


def _refine_elastic(case, s: ElasticICPSettings, fit: Fit, depth_corrections, centre: Similarity, seed: int) -> Fit:
    """With ``[elastic_icp] iters > 0``: the fit's deformation replaced by elastic ICP's from
    the fit's pose and depth scales (:mod:`v2r.nonrigid.elastic_icp`; with ``pose = "prior"`` the pose
    moves too, under a prior centred on ``centre``: the TTO's own start, metric where the TTO's
    is, or the warm-up's pose); otherwise ``fit`` unchanged."""
    if s.iters == 0:
        return fit
    from .nonrigid.elastic_icp import elastic_icp
    from .geometry.volume import VolumeError

    try:
        e = elastic_icp(case, fit.transform, s, depth_corrections, seed, anchor=centre)
    except VolumeError as err:  # the documented fallback: the pose without a deformation, low-confidence
        why = f"no elastic model of the preop could be built ({err}); the result is the rigid pose, undeformed"
        return dataclasses.replace(fit, warnings=fit.warnings + (why,), doubts=fit.doubts + (why,),
                                   extra={**fit.extra, "elastic_icp": {"skipped": why}})
    notes = tuple(f"elastic model: {n}" for n in e.volume_model["notes"])
    return dataclasses.replace(fit, warped=e.warped, transform=e.transform, displacement_at=e.displacement_at,
                               extra={**fit.extra, "elastic_icp": e.to_json()}, warnings=fit.warnings + notes,
                               source=ELASTIC_ICP_SOURCE)


def _tto_progress(progress, s: TTOSettings):
    """fit_tto's progress(iteration, total, loss) as a pipeline Progress bar, named for what
    runs (the pose warm-up alone when the SIREN phase is off)."""
    label = STAGE_LABELS[_tto_stage(s)]

    def step(it, total, loss):
        if progress:
            progress(f"{label} {it}/{total}", loss, fraction=it / max(total, 1))
    return step


def _tto_fit(r, extra: dict | None = None, s: TTOSettings | None = None) -> Fit:
    """A :class:`v2r.tto.TTOResult` as a Fit: its details under ``extra["tto"]``
    (``siren_phase``: whether the joint SIREN phase ran, ``iters > 0``)."""
    norms = np.linalg.norm(r.displacement, axis=1)
    siren = s is None or s.iters > 0
    tto = {"iterations": r.iterations, "siren_phase": siren, "stopped": r.stopped, "diverged": r.diverged,
           "splat_dice_per_view": r.splat_dice, "depth_corrections": r.depth_corrections,
           "max_displacement_mm": float(norms.max()), "mean_displacement_mm": float(norms.mean()),
           "seconds": r.seconds, "loss_curve": r.curve}
    warnings = (f"TTO {r.stopped}",) if r.diverged else ()
    source = f"the TTO's {(s or TTOSettings()).deformation} field" if siren else "none (the pose warm-up only)"
    return Fit(r.warped, r.transform, {**(extra or {}), "tto": tto}, warnings, r.displacement_at, source=source)


def _tto_line(t: dict) -> str:
    """The TTO's summary (``extra["tto"]``) as ``v2r register`` prints it: the pose warm-up's
    line when the SIREN phase did not run (its max |Δ| would be 0 by construction)."""
    depth = "depth scale per view " + " ".join(f"{d['scale']:.3f}" for d in t["depth_corrections"])
    if not t.get("siren_phase", True):
        ranked = int((t.get("start") or {}).get("candidates_tried", 1))
        return f"pose warm-up: {t['iterations']} iterations, {ranked} candidate{'s' if ranked != 1 else ''} ranked; {depth}"
    return (f"TTO (SIREN phase): {t['iterations']} iterations, {t['stopped']}; max |Δ| "
            f"{t['max_displacement_mm']:.1f} mm; {depth}")


def _fit_cpd(case, settings: PipelineSettings, seed: int, seed_result: RigidSeed, progress) -> Fit:
    """Non-rigid Coherent Point Drift from the rigid seed (v2r.evaluation.peers, the benchmark's peer)."""
    from .evaluation.peers import fit_cpd_field

    r = fit_cpd_field(case, seed_result.transform, settings.cpd, seed)
    return Fit(r.warped, displacement_at=r.displacement_at, source="CPD's displacement field (Gaussian kernel)")


def _amortized_network(settings: PipelineSettings):
    from .amortized.checkpoint import load_network
    from .runtime.device import current

    return load_network(settings.amortized.checkpoint or None).to(current())


def _amortized_seed(ranking: str) -> Callable:
    """The amortized modes' seed: the network's matches through the rigid seed's PROSAC + ICP,
    checked against the FPFH seed (a NetworkSeed), a disagreement ranked by the rigid warm-up
    of section ``ranking`` (the mode names which one it reads)."""

    def seed_amortized(case, settings: PipelineSettings, seed: int) -> RigidSeed:
        from .amortized.register import network_seed

        return network_seed(case, _amortized_network(settings), settings.amortized, settings.rigid, seed,
                            getattr(settings, ranking))
    return seed_amortized


def _with_patient_network(fit: Callable) -> Callable:
    """An amortized mode's ``per_case``: with a patient network for the case's preop, the
    record whose ``fit`` runs it, seeded by FPFH (the network's own fit ranks the seed's
    candidates) and importing no torch; otherwise the record itself."""

    def per_case(case, settings: PipelineSettings) -> Mode:
        mode = modes.get(settings.mode)
        if _patient_network(case, settings) is None:
            return mode
        return dataclasses.replace(mode, fit=fit, seed=None, modules=_PATIENT_MODULES, per_case=None)
    return per_case


# The shipped network crosses livers: on a liver it never saw it adds little to its pose (issue 33).
NOT_TRAINED = ("the amortized network was not trained for this liver: the patient cache holds no patient "
               "network for this preop (`v2r prepare PREOP --train-network` trains one); the shipped "
               "network was used")
PATIENT_SOURCE = "the patient network's elastic modes (linear-elastic model, P1)"


def _patient_network(case, settings: PipelineSettings):
    """The patient network the cache holds for this case's preop ([amortized] network
    ``auto`` / ``patient``), or None (``shipped``, or none held under ``auto``)."""
    which = settings.amortized.network
    if which == "shipped":
        return None
    from .amortized.patient_store import patient_network

    pn = patient_network(case.preop.vertices, case.preop.faces)
    if pn is None and which == "patient":
        raise InputError(case.path, "no patient network for this preop in the patient cache "
                                    "([amortized] network = \"patient\"); run `v2r prepare PREOP --train-network`")
    return pn


def _patient_extra(pn, pf) -> dict:
    """result.json ``extra.amortized`` of a registration by the patient network."""
    m = pn.meta
    return {"network": {"which": "patient", "key": pn.key, "steps": m["steps_done"],
                        "stopped_by_clock": m["stopped_by_clock"], "validation_mm": m["best_val_mm"],
                        "trained_for_this_liver": True},
            "seed": {"source": "fpfh"}, "patient": pf.record, "timings_s": {"network": pf.seconds}}


def _patient_fit(case, settings: PipelineSettings, seed: int, seed_result):
    """The patient network's fit from the FPFH seed: (Fit, :class:`v2r.amortized.patient_register.PatientFit`, the network)."""
    from .amortized.patient_register import patient_fit

    pn = _patient_network(case, settings)
    pf = patient_fit(case, pn, seed_result, seed, settings.amortized.patient_passes,
                     settings.amortized.patient_modal_iters)
    return Fit(pf.warped, pf.transform, {"amortized": _patient_extra(pn, pf)}, pf.doubts, pf.displacement_at,
               pf.doubts, PATIENT_SOURCE, {"patient_network": pf.seconds}), pf, pn


def _fit_patient(case, settings: PipelineSettings, seed: int, seed_result, progress) -> Fit:
    """``amortized`` with the patient network: its passes from the seed's candidates (no torch)."""
    return _patient_fit(case, settings, seed, seed_result)[0]


def _amortized_extra(settings: PipelineSettings, seed_result, fit_seconds: float) -> dict:
    from .amortized.checkpoint import default_checkpoint

    conf = seed_result.match_confidence
    checkpoint = settings.amortized.checkpoint or str(default_checkpoint())
    return {"network": {"which": "shipped", "checkpoint": checkpoint, "trained_for_this_liver": False},
            "checkpoint": checkpoint,
            "network_matches": int(len(conf)),
            "match_confidence_median": float(np.median(conf)) if len(conf) else None,
            "fallback": bool(getattr(seed_result, "fallback", False)),
            "seed": getattr(seed_result, "check", {}),
            "timings_s": {**seed_result.network_timings, "field": fit_seconds}}


def _fit_amortized(case, settings: PipelineSettings, seed: int, seed_result, progress) -> Fit:
    """One forward pass of the shipped network's field at the seed."""
    from .amortized.register import amortized_fit

    fit = amortized_fit(case, _amortized_network(settings), seed_result)
    return Fit(fit.warped, extra={"amortized": _amortized_extra(settings, seed_result, fit.seconds)},
               warnings=(NOT_TRAINED,), displacement_at=fit.displacement_at, source="the network's field")


def _fit_amortized_tto(case, settings: PipelineSettings, seed: int, seed_result, progress) -> Fit:
    """The network's output (pose and field) as the start of the TTO (``settings.tto``): the
    start chosen among the seed's candidates as in ``tto`` (:func:`choose_start`), the
    network's Δ at that pose, then the TTO and elastic ICP from there (the shipped network)."""
    from .amortized.register import refine_with_tto

    t = time.perf_counter()
    start = choose_start(case, seed_result, settings.tto, seed, rigid=settings.rigid)
    r = refine_with_tto(case, _amortized_network(settings), seed_result, settings.tto, seed,
                        _tto_progress(progress, settings.tto), pose=start.pose)
    fit = _tto_from_start(case, settings, seed, start, r,
                          {"amortized": _amortized_extra(settings, seed_result, 0.0)}, started=t)
    return dataclasses.replace(fit, warnings=fit.warnings + (NOT_TRAINED,))


def _fit_patient_tto(case, settings: PipelineSettings, seed: int, seed_result, progress) -> Fit:
    """amortized+tto with the patient network: elastic ICP from the network's pose and node
    displacements (its prior centred on that pose), ``[amortized] patient_refine_iters``
    steps; no warm-up (the network's fit ranked the seed's candidates), no torch."""
    fit, pf, pn = _patient_fit(case, settings, seed, seed_result)
    s = dataclasses.replace(settings.elastic_icp, iters=settings.amortized.patient_refine_iters)
    if s.iters == 0:
        return fit
    from .nonrigid.elastic_icp import elastic_icp

    t = time.perf_counter()
    same_model = s.elastic_vertices == pn.meta["settings"]["elastic_vertices"]
    e = elastic_icp(case, pf.transform, s, None, seed, anchor=pf.transform,
                    start=pf.u_nodes if same_model else None)
    extra = {**fit.extra, "elastic_icp": {**e.to_json(), "from_network": same_model}}
    return dataclasses.replace(fit, warped=e.warped, transform=e.transform, displacement_at=e.displacement_at,
                               extra=extra, source=ELASTIC_ICP_SOURCE,
                               stages={**fit.stages, "elastic_icp": time.perf_counter() - t})


def _prepare_rigid(vertices, faces, settings: PipelineSettings, seed: int) -> None:
    from .rigid.seed import prepare_rigid

    prepare_rigid(vertices, faces, settings.rigid, seed)


def _prepare_tto(vertices, faces, settings: PipelineSettings, seed: int) -> None:
    from .geometry.sampling import surface_samples
    from .tto import elastic_settings

    s = settings.tto
    surface_samples(vertices, faces, s.max_points, seed)
    if s.deformation == "nodes" or s.elastic_weight > 0:
        from .nonrigid.elastic import elastic_model

        elastic_model(vertices, faces, elastic_settings(s))
    if settings.elastic_icp.iters:
        from .nonrigid.elastic_icp import preop_items

        preop_items(vertices, faces, settings.elastic_icp, seed)


def _load_network(settings: PipelineSettings) -> None:
    """The shipped (or a named) network, loaded before any work where it will serve: not
    where the patient's own may (``network = "auto"`` with the shipped checkpoint: that one
    loads when a case has none; the patient path needs no torch)."""
    a = settings.amortized
    if a.network == "shipped" or a.checkpoint:
        _amortized_network(settings)


# The shipped modes. Every one prepares the FPFH rigid seed (the amortized ones fall back to
# it); the tto fits' modules (torch among them) are imported while the seed runs in a child
# (the rigid and cpd fits need no torch; the amortized modes import it to load the shipped
# network first, and not at all with a patient network).
_TTO_MODULES = ("v2r.tto.fit", "v2r.tto.start", "v2r.nonrigid.elastic_icp")
_PATIENT_MODULES = ("v2r.amortized.patient_register", "v2r.nonrigid.elastic_icp")
for _mode in (
        Mode("rigid", _fit_rigid, ("rigid",), prepare=(_prepare_rigid,), deforms=False, compared="asked"),
        Mode("tto", _fit_tto, ("rigid", "start", "pose_warmup", "siren", "elastic_icp"), prepare=(_prepare_rigid, _prepare_tto),
             modules=_TTO_MODULES, summary="tto", summary_line=_tto_line, compared="default"),
        Mode("cpd", _fit_cpd, ("rigid", "cpd"), prepare=(_prepare_rigid,)),
        Mode("amortized", _fit_amortized, ("rigid", "amortized", "pose_ranking"), seed=_amortized_seed("pose_ranking"),
             per_case=_with_patient_network(_fit_patient), load=_load_network, prepare=(_prepare_rigid,), compared="default"),
        # its own [pose_warmup] ranks the seeds too: the warm-up it runs after them
        Mode("amortized+tto", _fit_amortized_tto, ("rigid", "amortized", "start", "pose_warmup", "siren", "elastic_icp"),
             seed=_amortized_seed("tto"), per_case=_with_patient_network(_fit_patient_tto), load=_load_network, prepare=(_prepare_rigid, _prepare_tto),
             modules=_TTO_MODULES, summary="tto", summary_line=_tto_line, compared="default")):
    modes.add(_mode)


def prepare(vertices: np.ndarray, faces: np.ndarray, settings: PipelineSettings, seed: int = 0) -> dict[str, str]:
    """Build every preop-only item that ``register`` with these settings and seed uses into
    the active patient cache (``v2r prepare``). vertices: (V, 3) preop mm; faces: (F, 3).
    Returns {item: status} (see :func:`v2r.io.cache.recording`)."""
    from .io import cache

    from .nonrigid.deformation import volume_mesh

    with cache.recording() as record:
        for step in modes.get(settings.mode).prepare:
            step(vertices, faces, settings, seed)
        volume_mesh(vertices, faces)  # every mode's outputs map Δ through it
    return dict(record)


def preflight(settings: PipelineSettings) -> None:
    """Load what the mode needs beyond the case (the amortized network) now, so that a
    missing or incompatible file stops with its InputError before any work is done."""
    load = modes.get(settings.mode).load
    if load is not None:
        load(settings)


def register(case, settings: PipelineSettings, seed: int = 0, progress: Progress | None = None,
             rigid: tuple[RigidSeed, float] | None = None, init: Similarity | None = None,
             checked: Callable[[RigidSeed], RigidSeed] | None = None) -> Registration:
    """Register a case: the rigid seed, then the fit of ``settings.mode``.

    case: a loaded :class:`v2r.io.case.Case`; seed: the only source of randomness.
    progress(stage, seconds) is called as each stage ends. rigid: a rigid seed already
    computed for this case, seed and ``settings.rigid``, with the seconds it took (the
    benchmark shares one between pipelines; its time is still counted), a :class:`Seeded`, or
    a function returning one of them (:func:`seed_ahead`'s ``result``, called inside the
    cache's record);
    the amortized modes ignore it and seed from the network's matches. init: a starting pose preop → world
    (``v2r register --init``) that replaces the global search: a fit starts from it as given
    (:func:`seed_stage`), the rigid mode polishes it by the seed's trimmed ICP. checked: for
    a seed whose placement check is still due (``RigidSeed.check_due``, :func:`seed_ahead`'s
    child runs it beside the fit), what gives it checked once the fit is done (``ask_checked``
    of that child); by default the check runs here then. It only doubts the seed: the fit is
    the same either way, and so is the result.
    """
    modes.get(settings.mode)  # an unknown mode: its one line before any work
    from .io import cache
    from .runtime.threads import one_blas_thread

    with cache.recording() as record, one_blas_thread():
        reg = _register(case, settings, seed, progress, rigid, init, checked)
    root = cache.active()
    reg.extra["cache"] = {"dir": None if root is None else str(root.root), "items": dict(record)}
    return reg


def check_init(settings: PipelineSettings, init: Similarity | None, case=None) -> None:
    """InputError when ``init`` (``--init``) cannot replace this mode's rigid search (for
    ``case``: an amortized mode with a patient network seeds by FPFH, which it can)."""
    mode = modes.get(settings.mode)
    if init is not None and (mode if case is None else modes.for_case(mode, case, settings)).seed is not None:
        others = ", ".join(n for n in modes.names() if modes.get(n).seed is None)
        raise InputError(None, f"--init replaces the rigid search, which mode {settings.mode!r} does with its "
                               f"network here (no patient network for this preop); use it with the {others} "
                               "modes, or train one (`v2r prepare PREOP --train-network`)")


class Seeded(NamedTuple):
    """:func:`seed_stage`'s answer: the rigid seed, the seconds it took, and, when it was
    scored in a child beside this process (:func:`seed_ahead`), the metrics of its pose
    (:class:`v2r.evaluation.metrics.SeedMetrics`, for the outputs; None otherwise)."""

    seed: RigidSeed
    seconds: float
    metrics: Optional[SeedMetrics] = None


def seed_stage(case, settings: PipelineSettings, seed: int = 0, init: Similarity | None = None,
               score: bool = False, check: bool = True) -> Seeded:
    """The first stage of :func:`register`: the rigid seed (from ``init`` when given, else the
    mode's own search) and the seconds it took; with ``score``, then the metrics of its pose
    (not counted in the seconds). check: False leaves the FPFH seed's placement check due
    (:func:`v2r.rigid.seed.placement_check`, after the fit)."""
    check_init(settings, init, case)
    t = time.perf_counter()
    if init is not None:
        # A fit refines the given pose itself (its warm-up, and elastic ICP's pose prior centred
        # on its start); the seed's rigid ICP would move it first towards the rigid fit of a
        # deformed patch: from the true pose, 6° and 12.7 mm off on the bench
        # (benchmarks/results/init-pose.md). The rigid mode's result is that ICP's.
        rs = seed_from(case, init, settings.rigid, refine=not modes.get(settings.mode).deforms, seed=seed,
                       method="init")
    elif (mode := modes.for_case(modes.get(settings.mode), case, settings)).seed is not None:
        rs = mode.seed(case, settings, seed)
    else:
        rs = rigid_seed(case, settings.rigid, seed, check=check)
    seconds = time.perf_counter() - t
    if not score:
        return Seeded(rs, seconds)
    from .evaluation.metrics import seed_metrics

    return Seeded(rs, seconds, seed_metrics(case, rs.transform))


def seed_ahead(case, settings: PipelineSettings, seed: int = 0, init: Similarity | None = None,
               cores: int = 1, beside: bool = False, serve=None, imports: tuple[str, ...] = ()):
    """:func:`seed_stage` started in a forked child (:mod:`v2r.runtime.ahead`) when it can overlap
    with what this process still has to do on a second free core (``cores``: how many are
    free), for a mode that seeds without the network: importing torch (when not imported
    yet), or, with ``beside``, other work the caller does meanwhile (the previous case's
    outputs in a batch). Otherwise it runs here when asked for. Pass its ``result`` as
    :func:`register`'s ``rigid``: the registration is the same either way. A child also
    scores the seed's pose for the outputs (``Seeded.metrics``) once the seed is in: before
    it answers without ``serve``, after it with (then only what it serves carries the metrics,
    and the seed's placement check also runs there after the answer: pass
    ``ask_checked(the Ahead)`` as :func:`register`'s ``checked``).
    serve: what the child then goes on serving (:meth:`v2r.runtime.ahead.Ahead.ask`;
    ``serve(the Seeded, *args)``, the Seeded with or without its metrics).
    imports: what the caller will import meanwhile besides the fit's modules (the outputs'),
    which is work to overlap while any of it is still to be imported."""
    import sys

    from .runtime import ahead

    mode = modes.for_case(modes.get(settings.mode), case, settings)
    imports_ahead = any(name not in sys.modules for name in (*mode.modules, *imports))
    fork = cores >= 2 and mode.seed is None and (beside or imports_ahead)
    score = fork and mode.deforms
    if serve is None or not score:  # scored before the answer: nothing else would come back
        return ahead.start(seed_stage, case, settings, seed, init, score, fork=fork)
    # scored and checked once the seed is sent, beside this process's fit (the patient
    # network's takes less than the scoring): the seed's Seeded comes unchecked and without
    # metrics, the served ones with them (ask_checked: the check, once the fit is done)
    return ahead.start(seed_stage, case, settings, seed, init, False, False, fork=fork,
                       serve=functools.partial(_serving, case, settings, seed, serve),
                       then=functools.partial(_scored, case, settings, seed))


# what register's ``checked`` asks a seed's serving child for (ask_checked)
_CHECKED = "the seed checked"


def ask_checked(early) -> Callable[[RigidSeed], RigidSeed]:
    """:func:`register`'s ``checked`` for the seed of :func:`seed_ahead`'s ``early`` (started
    with ``serve``): the seed as its child checked it beside the fit, or checked here when the
    child is gone or never forked."""
    return lambda rs: early.ask(_CHECKED).result()


def _serving(case, settings: PipelineSettings, seed: int, serve, seeded: Seeded, *args):
    """What a seed's child serves: the seed checked (:func:`ask_checked`; checked already
    when ``seeded`` went through :func:`_scored`), else the caller's ``serve``."""
    if len(args) == 1 and isinstance(args[0], str) and args[0] == _CHECKED:
        return placement_check(case, seeded.seed, settings.rigid, seed)
    return serve(seeded, *args)


def _scored(case, settings: PipelineSettings, seed: int, seeded: Seeded) -> Seeded:
    """``seeded`` with its placement check run (the fit waits for it first) and the metrics of
    its pose (:func:`v2r.evaluation.metrics.seed_metrics`)."""
    from .evaluation.metrics import seed_metrics

    return seeded._replace(seed=placement_check(case, seeded.seed, settings.rigid, seed),
                           metrics=seed_metrics(case, seeded.seed.transform))


def import_fit(settings: PipelineSettings, case=None, imports: tuple[str, ...] = ()) -> None:
    """Import what the mode's fit needs for ``case`` (:func:`v2r.modes.for_case`), and
    ``imports``, now (while :func:`seed_ahead`'s child runs the seed)."""
    import importlib

    mode = modes.get(settings.mode)
    for name in (*(mode.modules if case is None else modes.for_case(mode, case, settings).modules), *imports):
        importlib.import_module(name)


def _register(case, settings: PipelineSettings, seed: int, progress, rigid, init, checked) -> Registration:
    timings: dict[str, float] = {}
    mode = modes.for_case(modes.get(settings.mode), case, settings)
    if rigid is None or mode.seed is not None:
        rs, timings["rigid_seed"] = seed_stage(case, settings, seed, init)[:2]
    else:
        rs, timings["rigid_seed"] = (rigid() if callable(rigid) else rigid)[:2]
    if progress:
        progress("rigid seed", timings["rigid_seed"])
    rigid_vertices = rs.transform.apply(case.preop.vertices)

    t = time.perf_counter()
    fit = mode.fit(case, settings, seed, rs, progress)
    if mode.deforms:
        stages = fit.stages or {settings.mode: time.perf_counter() - t}
        timings.update(stages)
        if progress:
            for stage, seconds in stages.items():
                progress(STAGE_LABELS.get(stage, stage), seconds)
    if rs.check_due:
        t = time.perf_counter()
        rs = checked(rs) if checked is not None else placement_check(case, rs, settings.rigid, seed)
        timings["placement_check"] = time.perf_counter() - t  # what this process waited for it
        if progress:
            progress("placement check", timings["placement_check"])

    warnings = [*case.warnings, *fit.warnings]
    doubted = [r for r in rs.reasons if r not in fit.settled]
    if rs.low_confidence and (doubted or not fit.settled):
        warnings.append("low-confidence rigid seed: " + "; ".join(doubted)
                        + " (check the overlays; the registration may be wrong)")
    extra = {"rigid_seed": {"method": rs.method, "voxel_mm": rs.voxel_mm, "observed_points": rs.n_observed,
                            "matches": rs.n_matches, "prosac_samples": rs.samples_drawn,
                            "timings_s": rs.timings,
                            "candidates": [c.to_json() for c in rs.candidates],
                            **({} if rs.placed_rival is None else
                               {"placed_rival": {**rs.placed_rival.to_json(), "angle_deg": rs.placed_rival_deg}})},
             **fit.extra}
    transform = fit.transform if fit.transform is not None else rs.transform
    confidence = rs.confidence()
    if fit.settled:
        confidence = {**confidence, "low_confidence": bool(doubted), "reasons": doubted, "settled": list(fit.settled)}
    if fit.doubts:
        confidence = {**confidence, "low_confidence": True, "reasons": confidence["reasons"] + list(fit.doubts)}
    source = fit.source or ("zero (rigid)" if fit.displacement_at is None else f"the {settings.mode} fit's field")
    return Registration(settings.mode, settings.name, transform, rigid_vertices, np.asarray(fit.warped), timings,
                        confidence, tuple(warnings), extra, rs, rs.transform, fit.displacement_at, source)


# ---------------------------------------------------------------- loading settings

RESEARCH = "research"  # pipelines/research/: the paper's, its ablations, toggles and old defaults


def _shipped(folder: Path | None) -> Path:
    """``folder``, or ``PIPELINES_DIR`` read when called (a test may point it elsewhere)."""
    return PIPELINES_DIR if folder is None else folder


def shipped_pipelines(folder: Path | None = None) -> list[str]:
    """Names of the user pipelines shipped in ``pipelines/`` (the research ones:
    :func:`research_pipelines`)."""
    folder = _shipped(folder)
    return sorted(p.stem for p in folder.glob("*.toml")) if folder.is_dir() else []


def research_pipelines(folder: Path | None = None) -> list[str]:
    """Names of the research pipelines shipped in ``pipelines/research/``, as ``research/NAME``."""
    return [f"{RESEARCH}/{n}" for n in shipped_pipelines(_shipped(folder) / RESEARCH)]


def _shipped_files(folder: Path | None = None) -> dict[str, Path]:
    """Every name a shipped pipeline answers to: ``NAME`` for a user pipeline, ``research/NAME``
    and, where no user pipeline has it, the bare ``NAME`` for a research one (so bench runs and
    ``base =`` lines written before the move still find them)."""
    folder = _shipped(folder)
    research = {n.split("/", 1)[1]: folder / f"{n}.toml" for n in research_pipelines(folder)}
    return {**research, **{f"{RESEARCH}/{n}": f for n, f in research.items()},
            **{n: folder / f"{n}.toml" for n in shipped_pipelines(folder)}}


def _looks_like_path(text: str) -> bool:
    return text.endswith(".toml") or "/" in text or "\\" in text


def load_pipeline(name_or_path: str | Path, _chain: tuple = (), _folder: Path | None = None) -> PipelineSettings:
    """Settings of a shipped pipeline (``"rigid"``, ``"research/vis2reg-paper"``) or of a .toml file.

    A relative path is read from ``_folder`` when given (a ``base =`` line: the folder of the
    file that names it), else from the working directory.
    Raises InputError (one line) for an unknown name, an unreadable file, an unknown
    key or section (listing the valid ones), or a value of the wrong type or outside its
    range (``RANGES`` of each settings dataclass, :mod:`v2r.io.settings_check`).
    """
    text = str(name_or_path)
    shipped = _shipped_files()
    if not isinstance(name_or_path, Path) and text in shipped:
        path = shipped[text]
    elif isinstance(name_or_path, Path) or _looks_like_path(text):
        path = Path(name_or_path)
        if _folder is not None and not path.is_absolute():
            path = _folder / path
        if not path.is_file():
            raise missing(path, "pipeline file")
    else:
        valid = shipped_pipelines() + research_pipelines()
        raise InputError(None, f"unknown pipeline {text!r}; valid pipelines: {', '.join(valid) or '(none)'}"
                               " (or a path to a .toml file)")
    return settings_from_dict(read_toml(path, "pipeline file"), path, _chain)


def settings_from_dict(data: dict, path: Path | None = None, _chain: tuple = ()) -> PipelineSettings:
    """PipelineSettings from a parsed TOML table; unknown keys are InputErrors naming the valid ones.

    ``base = "NAME"`` starts from another shipped pipeline (or a .toml path, relative to this
    file's folder) and changes only the keys given, so an ablation states just what it ablates.
    """
    unknown = [k for k in data if k not in TOP_LEVEL and k not in ALL_SECTIONS]
    if unknown:
        was = (" ([tto] is now one section per stage: [start], [pose_warmup] and, for the joint phase, "
               "[siren]; docs/tto.md)") if unknown[0] == "tto" else ""
        raise InputError(path, f"unknown key {unknown[0]!r}{was}; valid keys: {', '.join(TOP_LEVEL)}, "
                               f"and sections [{'], ['.join(ALL_SECTIONS)}]")
    top = {}
    for k in TOP_LEVEL:
        if k in data:
            if not isinstance(data[k], str):
                raise InputError(path, f"'{k}' must be a string, got {data[k]!r}")
            top[k] = data[k]
    base = None
    if "base" in top:
        ref = top.pop("base")
        if ref in _chain:
            raise InputError(path, f"pipeline base {ref!r} includes itself")
        try:
            base = load_pipeline(ref, _chain + (ref,), Path(path).parent if path is not None else None)
        except InputError as e:
            if e.path is not None or path is None:
                raise
            raise InputError(path, f"base: {e.problem}") from None  # the file that names it
    if "name" not in top and path is not None:
        top["name"] = Path(path).stem
    mode = top.get("mode", base.mode if base is not None else "rigid")
    notes = base.notes if base is not None and "mode" not in top else ()
    if "mode" not in top and base is None:  # `v2r register` alone runs tto: say which this one runs
        notes = (f"{path if path is not None else 'the pipeline'} states no mode (nor a base): it runs mode "
                 f"\"rigid\", the rigid seed alone; write mode = \"rigid\" (or another) to say so",)
        top.setdefault("description", "the rigid seed alone (no mode given)")
    if modes.find(mode) is None:
        raise InputError(path, f"unknown mode {mode!r}; valid modes: {', '.join(modes.names())}")
    ignored = [k for k in data if k in ALL_SECTIONS and k not in modes.get(mode).sections]
    if ignored:  # it would be silently inert
        raise InputError(path, f"section [{ignored[0]}] is not read by mode {mode!r} (it reads "
                               f"[{'], ['.join(modes.get(mode).sections)}])")
    sections = {}
    for name, cls in SECTIONS.items():
        table = data.get(name, {})
        if not isinstance(table, dict):
            raise InputError(path, f"'{name}' must be a table [{name}]")
        start = getattr(base, name, None)
        if name == "pose_ranking":  # a rigid warm-up: [pose_warmup]'s keys, never a joint phase
            check_stage_keys(table, "pose_warmup", path, name, ("pose_warmup",),
                             " (a rigid warm-up: it takes [pose_warmup]'s keys)")
            if start is None:  # the default pipeline's warm-up, the one place its data terms are set
                start = _default_warmup() if name in modes.get(mode).sections else WARMUP_ONLY
        sections[name] = section_from_dict(cls, table, path, name, start)
        if name == "pose_ranking":
            sections[name] = without_priors(sections[name])
    sections["tto"] = tto_from_sections({k: data[k] for k in TTO_STAGES if k in data}, path,
                                        getattr(base, "tto", None))
    if sections["elastic_icp"].iters == 0 and set(data.get("elastic_icp", {})) - {"iters"}:
        raise InputError(path, "[elastic_icp] iters = 0 turns elastic ICP off: its other keys would have no effect")
    if base is not None:
        top = {"description": base.description, **top}
    top["mode"] = mode
    return PipelineSettings(**top, **sections, notes=notes)


def with_overrides(settings: PipelineSettings, *, scale: str | None = None,
                   checkpoint: str | Path | None = None) -> PipelineSettings:
    """CLI flags over the loaded settings (``--scale bounded|fixed``, ``--checkpoint PATH``)."""
    if scale is not None:
        try:
            settings = dataclasses.replace(settings, rigid=dataclasses.replace(settings.rigid, scale=scale))
        except ValueError as e:
            raise InputError(None, str(e)) from None
    if checkpoint is not None:
        if "amortized" not in modes.get(settings.mode).sections:
            raise InputError(None, f"--checkpoint applies to the amortized modes, not to mode {settings.mode!r}")
        settings = dataclasses.replace(settings, amortized=dataclasses.replace(settings.amortized,
                                                                               checkpoint=str(checkpoint)))
    return settings


def mode_named(text: str) -> str:
    """A mode from its own name or from the name of its shipped pipeline, the one spelling a user
    sees in ``--pipeline`` (``amortized-tto`` is the pipeline of mode ``amortized+tto``)."""
    if modes.find(text) is not None or text not in shipped_pipelines():
        return text
    return load_pipeline(text).mode


def pipeline_for_mode(mode: str) -> str:
    """The shipped pipeline of a mode: the one named like it, else the first whose mode it is."""
    modes.get(mode)
    names = shipped_pipelines() + research_pipelines()
    if mode in names:
        return mode
    for n in names:
        if load_pipeline(n).mode == mode:
            return n
    raise InputError(None, f"no shipped pipeline has mode {mode!r} (pass --pipeline PATH.toml)")


def _default_warmup() -> TTOSettings:
    """The shipped default's ``[pose_warmup]`` (pipelines/tto.toml) alone, over :data:`WARMUP_ONLY`:
    where a ``[pose_ranking]`` starts, so that it names only what differs."""
    tto = load_pipeline("tto").tto
    return dataclasses.replace(WARMUP_ONLY, **{k: getattr(tto, k) for k in TTO_STAGES["pose_warmup"]})


def settings_to_dict(settings: PipelineSettings) -> dict:
    """JSON-ready settings (tuples as lists) of the sections the mode reads, as the pipeline
    TOML names them (the TTO's stages apart, ``[siren]`` only when it runs; ``pose_ranking``
    with its warm-up's keys), the inverse of :func:`settings_from_dict`."""
    read = modes.get(settings.mode).sections
    d = {k: v for k, v in dataclasses.asdict(settings).items() if k not in SECTIONS and k != "tto" or k in read}
    d.pop("tto", None)
    d.pop("notes", None)
    if "pose_ranking" in d:
        d["pose_ranking"] = tto_to_sections(settings.pose_ranking, ("pose_warmup",))["pose_warmup"]
    d |= tto_to_sections(settings.tto, tuple(k for k in TTO_STAGES if k in read))
    if "elastic_icp" in d and settings.elastic_icp.iters == 0:
        d["elastic_icp"] = {"iters": 0}  # the stage does not run: none of its other keys acts
    return _lists(d)


def _lists(x):
    if isinstance(x, dict):
        return {k: _lists(v) for k, v in x.items()}
    if isinstance(x, (tuple, list)):
        return [_lists(v) for v in x]
    return x
