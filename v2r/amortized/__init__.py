"""The amortized Vis2Reg network (one concept per module), trained by ``v2r train``.

- ``edgeconv.py``: kNN graphs, point-pair edge attributes, EdgeConv, DGCNN.
- ``attention.py``: geometric structure embedding, geometric self-attention, cross-attention.
- ``sinkhorn.py``: log-domain Sinkhorn with a dustbin.
- ``correspondences.py``: mutual nearest neighbours of a soft assignment, with confidence.
- ``inputs.py``: P and Q as the network sees them.
- ``network.py``: E_m, the matcher, E_r and the field: :class:`Vis2RegNet`.
- ``supervision.py``: stage 1's ground-truth correspondences and assignment loss.
- ``objective.py``: stage 2's self-supervised objective (the six losses, as TTO).
- ``dataset.py``: training livers, augmented patients, the case cache.
- ``training.py``: the two-stage training loop, checkpoints, curves.
- ``checkpoint.py``: saving and loading checkpoints; the shipped one.
- ``register.py``: amortized registration of a case (network seed, field, + TTO).
- ``settings.py``: the ``[amortized]`` pipeline section.

Public names are imported lazily, so ``import v2r.amortized`` does not import torch.
"""

from __future__ import annotations

from ..runtime.lazy import lazy_attributes

_LAZY = {
    "AmortizedSettings": "settings",
    "Vis2RegNet": "network", "NetworkSettings": "network",
    "InputSettings": "inputs", "NetworkInputs": "inputs", "prepare_inputs": "inputs",
    "log_sinkhorn": "sinkhorn", "log_optimal_transport": "sinkhorn",
    "mutual_matches": "correspondences", "SoftMatches": "correspondences",
    "EdgeConv": "edgeconv", "DGCNN": "edgeconv", "knn_indices": "edgeconv",
    "load_network": "checkpoint", "save_checkpoint": "checkpoint", "read_checkpoint": "checkpoint",
    "default_checkpoint": "checkpoint",
    "network_seed": "register", "amortized_fit": "register", "refine_with_tto": "register",
    "NetworkSeed": "register",
    "TrainSettings": "training", "load_train_config": "training", "train": "training",
}

__all__ = sorted(_LAZY)


__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)
