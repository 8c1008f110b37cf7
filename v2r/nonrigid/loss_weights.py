"""The λ of the six Vis2Reg losses: a setting of the fit, kept free of torch so that
pipeline settings load without it (:mod:`v2r.nonrigid.losses` uses them)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LossWeights:
    """λ of each term (the paper's defaults). A pipeline setting, not a constant."""

    l3d: float = 0.5
    vis: float = 1.2
    sil: float = 1.0
    deform: float = 0.1
    smooth: float = 0.1
    topo: float = 0.3
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "l3d": "[0, inf)", "vis": "[0, inf)", "sil": "[0, inf)", "deform": "[0, inf)", "smooth": "[0, inf)",
        "topo": "[0, inf)"
    }
