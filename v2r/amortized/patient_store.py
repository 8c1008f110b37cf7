"""The patient network in the patient cache (:mod:`v2r.cache`), beside the other preop-only items.

An entry ``patient-network-<key>.npz`` is keyed by the preop's content and the training
settings; its run folder ``patient-network-<key>.train/`` beside it holds the simulated
cases, the checkpoint a run resumes from and the validation curve (``curve.csv``,
``curve.png``). A small index entry keyed by the preop alone names the latest network
trained for it, so that ``v2r register`` finds it without knowing the settings it was
trained with.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING, Callable, NamedTuple, Optional

import numpy as np

from ..io import cache
from .patient import PatientNetSettings, PatientNetwork, network_arrays, network_from_arrays
from . import patient_settings
from .patient_settings import PatientTrainSettings

if TYPE_CHECKING:
    from .patient_training import TrainRecord

NETWORK = cache.Kind("patient-network", 1, network_arrays, network_from_arrays)
INDEX = cache.Kind("patient-network-index", 1, lambda d: {"record": np.array(json.dumps(d))},
                   lambda a: json.loads(str(a["record"])))


def _parts(vertices, faces, s: PatientTrainSettings) -> tuple:
    parts = (np.asarray(vertices, np.float64), np.asarray(faces, np.int64), repr(s))
    # the simulations' copy only where there is one: a network trained before it keeps its key
    if not patient_settings.simulated_on_copy(len(vertices)):
        return parts
    return (*parts, f"simulated on a copy of {patient_settings.SIMULATION_MAX_VERTICES} vertices")


def _preop_parts(vertices, faces) -> tuple:
    return (np.asarray(vertices, np.float64), np.asarray(faces, np.int64))


def run_folder(vertices, faces, s: PatientTrainSettings) -> Optional[Path]:
    """The run folder of this preop and settings in the active cache (None: no cache on disk)."""
    path = cache.entry_path(NETWORK, _parts(vertices, faces, s))
    return None if path is None else path.with_suffix(".train")


class Trained(NamedTuple):
    """network: the patient network; folder: its run folder (None without a cache on disk);
    record: the run's record (None when the cache already held the network); status: what
    the cache did (``hit``, ``miss``, ...)."""

    network: PatientNetwork
    folder: Optional[Path]
    record: Optional[TrainRecord]
    status: str


def train_into_cache(vertices, faces, s: PatientTrainSettings, workers: int = 1, deadline_s: float | None = None,
                     progress: Optional[Callable[[str, int, int, dict], None]] = None) -> Trained:
    """The patient network of this preop and settings: from the cache, else trained (resuming
    a run folder's checkpoint) and stored; then named as the preop's network in the index."""
    parts = _parts(vertices, faces, s)
    folder = run_folder(vertices, faces, s)
    made: list[TrainRecord] = []

    def build():
        from .patient_training import train_patient  # torch: only when training

        net, rec = train_patient(vertices, faces, s, folder, workers, deadline_s, progress)
        made.append(rec)
        return net

    with cache.recording() as record:
        net = cache.fetch(NETWORK, parts, build)
    key = cache.key_of(NETWORK, parts)
    cache.put(INDEX, _preop_parts(vertices, faces), {"key": key, "settings": dataclasses.asdict(s)})
    return Trained(dataclasses.replace(net, key=key), folder, made[0] if made else None,
                   record.get(NETWORK.name, "memory"))


def patient_network(vertices, faces) -> Optional[PatientNetwork]:
    """The network the cache holds for this preop (the latest trained), or None. Its elastic
    model is the one elastic ICP uses (from the cache too)."""
    from ..nonrigid.elastic_icp import ElasticICPSettings, preop_items

    pre = _preop_parts(vertices, faces)
    if not cache.held(INDEX, pre):
        return None
    try:
        index = cache.fetch(INDEX, pre, _missing)
        s = settings_from_json(index["settings"])
        parts = _parts(vertices, faces, s)
        if not cache.held(NETWORK, parts):
            return None
        net = cache.fetch(NETWORK, parts, _missing)
    except _Missing:
        return None
    model = preop_items(pre[0], pre[1], ElasticICPSettings(elastic_vertices=s.elastic_vertices), s.seed)[0]
    if model.n_nodes != net.modes_nodes.shape[1]:  # an elastic model built otherwise since: not this network's
        return None
    return dataclasses.replace(net, model=model, key=index["key"])


def training_warnings(meta: dict, planned_steps: int) -> list[str]:
    """What a patient network's training record (``PatientNetwork.meta``) says a user should
    know before registering with it: the clock stopped it short of ``planned_steps``, or no
    step improved on the untrained network's validation error (step 0: the seed's error, no
    correction learnt; a longer budget, ``--minutes``, is what helps)."""
    out = []
    if meta["stopped_by_clock"]:
        out.append(f"the clock stopped the training at step {meta['steps_done']} of {planned_steps}; the "
                   f"network is its best so far and another run may differ")
    if meta["best_step"] == 0 and meta["steps_done"] > 0:
        out.append(f"no step of the {meta['steps_done']} improved on the untrained network's validation error "
                   f"({meta['best_val_mm']:.2f} mm, the seed's {meta['seed_val_mm']:.2f} mm): this network "
                   "corrects nothing; train it longer (--minutes)")
    return out


def settings_from_json(d: dict) -> PatientTrainSettings:
    """The inverse of ``dataclasses.asdict`` on :class:`PatientTrainSettings`."""
    return PatientTrainSettings(**{**d, "net": PatientNetSettings(**d["net"])})


class _Missing(Exception):
    pass


def _missing():
    raise _Missing()
