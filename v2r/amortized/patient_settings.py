"""The patient network's training settings (:class:`PatientTrainSettings`), and the budget a
``--minutes`` gives (:func:`budget_for_minutes`).

Kept free of torch: ``v2r register`` reads them to find a trained network in the patient
cache (its key covers them), and the network itself runs in numpy
(:mod:`v2r.amortized.patient`), so the amortized modes never import torch for it. Lengths in mm.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .patient import PatientNetSettings

# Measured on this project's 2-core machine (benchmarks/results/patient-network.md): a
# simulated case at 480 x 270 ~0.35 s (smooth) / ~1.2 s (FEM) of one core when idle, about
# three times that with the other engineers' jobs beside it; a step of 32 samples ~0.15 s.
CASES_PER_MINUTE = 20
STEPS_PER_MINUTE = 250
# A simulated case costs about its preop's size (FEM ~2 s at 4k vertices, ~18 s at 64k, one
# core): a larger preop is simulated on a copy of this size (decimated, its vertices linked
# back), so the budget holds for a segmentation exported at full resolution.
SIMULATION_MAX_VERTICES = 5000


def simulated_on_copy(n_vertices: int) -> bool:
    """Whether a preop of ``n_vertices`` is simulated on a decimated copy (and its network's
    cache key says so, :mod:`v2r.amortized.patient_store`)."""
    return n_vertices > SIMULATION_MAX_VERTICES


@dataclass(frozen=True)
class PatientTrainSettings:
    """One training run. cases / val_cases: simulated cases to train / validate on. steps:
    optimiser steps of ``batch`` samples. max_deg / max_mm: the largest seed error drawn about
    the truth. loss_vertices: fixed preop vertices the loss reads. views: per case.
    val_every / checkpoint_every: steps. elastic_vertices: the elastic model's surface size
    (elastic ICP's, so that ``amortized+tto`` starts on the same nodes)."""

    net: PatientNetSettings = field(default_factory=PatientNetSettings)
    cases: int = 420
    val_cases: int = 24
    steps: int = 9000
    batch: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-2
    max_deg: float = 12.0
    max_mm: float = 15.0
    loss_vertices: int = 1024
    views: int = 3
    obs_points: int = 2500
    sim_width: int = 480
    sim_height: int = 270
    val_every: int = 250
    checkpoint_every: int = 250
    elastic_vertices: int = 300
    seed: int = 0

    RANGES = {"cases": "[1, 100000]", "val_cases": "[1, 10000]", "steps": "[0, 10000000]", "batch": "[1, 4096]",
              "lr": "(0, 1)", "weight_decay": "[0, 1)", "max_deg": "[0, 90]", "max_mm": "[0, 200]", "loss_vertices": "[8, 100000]",
              "views": "[1, 20]", "obs_points": "[16, 1000000]", "sim_width": "[16, 8192]", "sim_height": "[16, 8192]", "val_every": "[1, inf)",
              "checkpoint_every": "[1, inf)", "elastic_vertices": "[20, 100000]"}


def budget_for_minutes(minutes: float, settings: PatientTrainSettings = PatientTrainSettings()) -> PatientTrainSettings:
    """``settings`` with its cases and steps for a run of about ``minutes`` on 2 cores (the
    rates above): a step count, not a clock, so the same seed gives the same network."""
    cases = max(4, int(round(CASES_PER_MINUTE * minutes)))
    return dataclasses.replace(settings, cases=cases, val_cases=max(2, min(24, cases // 15)),
                               steps=max(1, int(round(STEPS_PER_MINUTE * minutes))))
