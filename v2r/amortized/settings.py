"""Settings of the amortized pipeline modes (section ``[amortized]`` of a pipeline's TOML).

Kept free of torch so that loading a pipeline stays light.
"""

from __future__ import annotations

from dataclasses import dataclass

NETWORKS = ("auto", "patient", "shipped")


@dataclass(frozen=True)
class AmortizedSettings:
    """How ``amortized`` and ``amortized+tto`` register a case.

    checkpoint: the network's checkpoint file ("" = the one shipped with v2r,
    ``v2r/amortized/checkpoints/vis2reg-cpu.pt``). min_confidence: matches whose
    assignment probability is below this are dropped before PROSAC. max_matches: at most
    this many matches, the most confident. dustbin: a point whose most probable partner is
    the dustbin proposes no match (False: its best real partner is still proposed, ranked
    by its low confidence). fallback: when the seed from the network's matches has low
    confidence (:attr:`v2r.rigid.RigidSeed.low_confidence`), the FPFH seed is computed too
    and taken if it is confident (``extra.amortized.fallback`` says so); the network's
    field then works from that pose. check_seed: the FPFH seed is computed for every case
    and compared with the network's (:func:`v2r.amortized.register.network_seed`): within
    ``agree_deg`` of rotation they agree; beyond it the TTO's rigid warm-up
    (:func:`v2r.tto.start.rank_poses`, the pipeline's ``[tto]`` settings) keeps the one the
    data prefer, and when neither is clearly better (within ``[tto] candidate_margin``) the
    result is low-confidence (``extra.amortized.seed`` says which). The short TTO of
    ``amortized+tto`` is the pipeline's
    ``[tto]`` section (``pipelines/amortized-tto.toml``: the default ``tto`` pipeline's,
    with fewer iterations).

    network: which network registers: ``auto`` the patient's when the patient cache holds
    one for this preop (``v2r prepare PREOP --train-network``), else the shipped one with a
    warning; ``patient`` (none is an error) or ``shipped``. With the patient's network the
    seed is the FPFH seed; ``patient_passes`` forward passes from each of its distinct
    candidates, then ``patient_modal_iters`` Gauss-Newton steps of the data on the pose and
    the modes under the liver's simulated prior (the data pick a candidate:
    :mod:`v2r.amortized.patient_register`), and
    ``amortized+tto`` then runs ``patient_refine_iters`` steps of elastic ICP from the
    network's pose and deformation instead of the TTO's warm-up and ``[elastic_icp] iters``.
    """

    checkpoint: str = ""
    min_confidence: float = 0.0
    max_matches: int = 1000
    dustbin: bool = True
    fallback: bool = True
    check_seed: bool = True
    agree_deg: float = 5.0
    network: str = "auto"
    patient_passes: int = 2
    patient_modal_iters: int = 4
    patient_refine_iters: int = 3

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "min_confidence": "[0, 1]", "max_matches": "[3, inf)", "agree_deg": "[0, 180]",
        "patient_passes": "[1, 10]", "patient_modal_iters": "[0, 100]", "patient_refine_iters": "[0, 100]"
    }

    def __post_init__(self):
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {self.min_confidence}")
        if self.network not in NETWORKS:
            raise ValueError(f"network must be one of {', '.join(NETWORKS)}, got {self.network!r}")
        if self.max_matches < 3:
            raise ValueError(f"max_matches must be >= 3, got {self.max_matches}")
