"""Amortized registration of one case: the network's matches seed the rigid stage, its field warps.

1. :func:`network_seed`: P and Q (``inputs.py``), the matcher's soft assignment, mutual
   nearest neighbours with confidence, then the rigid seed's own PROSAC + trimmed ICP +
   mask-consistent choice on those matches (:func:`v2r.rigid.rigid_seed` with
   ``matches=``). Returns a :class:`NetworkSeed`: the rigid seed plus what the network saw.
2. :func:`network_displacement`: E_r given that pose, the field Δ at the preop vertices.

One forward pass, no per-case optimisation; with ``amortized+tto`` (:func:`refine_with_tto`)
the result starts a short TTO. Deterministic: the same case, checkpoint and seed give the
same result (bit-identical with one torch thread). Lengths in mm.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch

from ..field import warp
from ..rigid import ExternalMatches, RigidSeed, RigidSettings, rigid_seed
from ..transform import Similarity
from .correspondences import mutual_matches
from .inputs import NetworkInputs, interpolation_weights, prepare_inputs
from .network import Vis2RegNet, as_tensors
from .settings import AmortizedSettings


@dataclass(frozen=True, eq=False)
class NetworkSeed(RigidSeed):
    """A :class:`v2r.rigid.RigidSeed` found from the network's matches, with what it saw.

    inputs: the network's P and Q. match_confidence: (K,) confidence of the matches given
    to PROSAC. network_timings: seconds of the input sampling and the matcher's forward pass
    (and of the FPFH fallback). fallback: True when the pose is the FPFH seed's, the
    network's being doubtful.
    """

    inputs: NetworkInputs | None = None
    match_confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    network_timings: dict = field(default_factory=dict)
    fallback: bool = False


def _device(net: Vis2RegNet):
    """The device the network's weights are on (``net.to(device)``; v2r.device)."""
    return next(net.parameters()).device


def network_matches(net: Vis2RegNet, x: NetworkInputs, settings: AmortizedSettings) -> ExternalMatches:
    """The matcher's mutual nearest neighbours between P and Q, most confident first."""
    t = as_tensors(x, net.settings.k, _device(net))
    with torch.no_grad():
        z = net.match(t)
    m = mutual_matches(z, settings.min_confidence, settings.max_matches, settings.dustbin)
    return ExternalMatches(x.model_points[m.model], x.model_normals[m.model], x.obs_points[m.obs],
                           x.obs_normals[m.obs], m.confidence, method="network")


def network_seed(case, net: Vis2RegNet, settings: AmortizedSettings = AmortizedSettings(),
                 rigid: RigidSettings = RigidSettings(), seed: int = 0) -> NetworkSeed:
    """The rigid seed of ``case`` from the network's correspondences (see the module doc)."""
    t0 = time.perf_counter()
    x = prepare_inputs(case, net.settings.inputs, seed)
    t1 = time.perf_counter()
    matches = network_matches(net, x, settings)
    t2 = time.perf_counter()
    rs = rigid_seed(case, replace(rigid, method="prosac"), seed, matches=matches)
    timings = {"inputs": t1 - t0, "match": t2 - t1}
    fallback = False
    if settings.fallback and rs.low_confidence:
        # A learned matcher fails on livers unlike its training set, and a wrong pose can
        # still score a fair Dice; the FPFH seed does not share its failure modes.
        t3 = time.perf_counter()
        fpfh = rigid_seed(case, rigid, seed)
        timings["fallback"] = time.perf_counter() - t3
        if not fpfh.low_confidence:
            rs, fallback = fpfh, True
    return NetworkSeed(**{f.name: getattr(rs, f.name) for f in fields(RigidSeed)}, inputs=x,
                       match_confidence=matches.confidence, network_timings=timings, fallback=fallback)


def network_displacement(net: Vis2RegNet, x: NetworkInputs, pose: Similarity, points: np.ndarray) -> np.ndarray:
    """Δ (V, 3) mm of the network's field at preop points (V, 3) mm, Q seen through ``pose``."""
    dev = _device(net)
    t = as_tensors(x, net.settings.k, dev)
    idx, w = interpolation_weights(x.model_points, points)
    with torch.no_grad():
        f = net.registration_features(t, pose)
        d = net.displacement(t, f, torch.as_tensor(points, dtype=torch.float32, device=dev),
                             (torch.from_numpy(idx).to(dev), torch.from_numpy(w).to(dev)), pose)
    return d.double().cpu().numpy()


@dataclass(frozen=True, eq=False)
class AmortizedFit:
    """warped: (V, 3) world mm; displacement: (V, 3) Δ at the vertices, preop frame, mm;
    seconds: of the field's forward pass; displacement_at: the network's Δ at any preop
    points (N, 3) mm (the same field, its features propagated from P to the points)."""

    warped: np.ndarray
    displacement: np.ndarray
    seconds: float
    displacement_at: object = None


def amortized_fit(case, net: Vis2RegNet, seed_result: NetworkSeed) -> AmortizedFit:
    """The network's field on ``case`` at its seed: the registered liver."""
    t = time.perf_counter()
    verts = np.asarray(case.preop.vertices, dtype=np.float64)
    disp = network_displacement(net, seed_result.inputs, seed_result.transform, verts)
    tf = seed_result.transform
    warped = warp(torch.as_tensor(verts), torch.as_tensor(disp), torch.tensor(tf.scale, dtype=torch.float64),
                  torch.as_tensor(tf.rotation), torch.as_tensor(tf.translation)).numpy()
    return AmortizedFit(warped, disp, time.perf_counter() - t,
                        lambda p: network_displacement(net, seed_result.inputs, tf, p))


def refine_with_tto(case, net: Vis2RegNet, seed_result: NetworkSeed, tto_settings, seed: int = 0, progress=None):
    """A TTO that starts where the network ends: the seed pose and the network's Δ, with
    TTO's field fitting what is left (:func:`v2r.tto.fit_tto` with ``initial_displacement``).
    Returns the :class:`v2r.tto.TTOResult`."""
    from ..tto import fit_tto

    x, pose = seed_result.inputs, seed_result.transform
    return fit_tto(case, pose, tto_settings, seed, progress,
                   initial_displacement=lambda pts: network_displacement(net, x, pose, pts))
