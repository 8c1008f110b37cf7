"""Amortized registration of one case: the network's matches seed the rigid stage, its field warps.

1. :func:`network_seed`: P and Q (``inputs.py``), the matcher's soft assignment, mutual
   nearest neighbours with confidence, then the rigid seed's own PROSAC + trimmed ICP +
   mask-consistent choice on those matches (:func:`v2r.rigid.rigid_seed` with
   ``matches=``); then the FPFH seed, and where the two disagree the data decide
   (:func:`check_against_fpfh`: no silent flips). Returns a :class:`NetworkSeed`: the rigid
   seed plus what the network saw and how the check went.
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

from ..errors import InputError
from ..nonrigid.field import warp
from ..rigid import ExternalMatches, RigidSeed, RigidSettings, rigid_seed
from ..geometry.transform import Similarity
from ..tto.settings import TTOSettings
from .correspondences import mutual_matches
from .inputs import NetworkInputs, interpolation_weights, prepare_inputs
from .network import Vis2RegNet, as_tensors
from .settings import AmortizedSettings


@dataclass(frozen=True, eq=False)
class NetworkSeed(RigidSeed):
    """A :class:`v2r.rigid.RigidSeed` found from the network's matches, with what it saw.

    inputs: the network's P and Q. match_confidence: (K,) confidence of the matches given
    to PROSAC. network_timings: seconds of the input sampling, the matcher's forward pass,
    PROSAC + ICP, and of the FPFH seed and the check when they ran. fallback: True when the
    pose is the FPFH seed's, the network's being doubtful. check: what
    :func:`check_against_fpfh` found (source "network" | "fallback" | "fpfh", agree,
    disagreement None | "network" | "fpfh" | "unresolved", the rotation between the two
    seeds, the warm-up losses when they were compared).
    """

    inputs: NetworkInputs | None = None
    match_confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))
    network_timings: dict = field(default_factory=dict)
    fallback: bool = False
    check: dict = field(default_factory=dict)


def _device(net: Vis2RegNet):
    """The device the network's weights are on (``net.to(device)``; v2r.runtime.device)."""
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
                 rigid: RigidSettings = RigidSettings(), seed: int = 0,
                 tto: TTOSettings = TTOSettings()) -> NetworkSeed:
    """The rigid seed of ``case`` from the network's correspondences (see the module doc),
    checked against the FPFH seed (:func:`check_against_fpfh`); ``tto``: the warm-up that
    settles a disagreement."""
    t0 = time.perf_counter()
    x = prepare_inputs(case, net.settings.inputs, seed)
    if len(x.obs_points) <= net.settings.k:  # the matcher's kNN graph over Q needs k neighbours per point
        raise InputError(case.path, f"the amortized network needs more than {net.settings.k} observed points; "
                                    f"this case's clouds give {len(x.obs_points)}: register it with --mode tto "
                                    "or rigid")
    t1 = time.perf_counter()
    matches = network_matches(net, x, settings)
    t2 = time.perf_counter()
    rs = rigid_seed(case, replace(rigid, method="prosac"), seed, matches=matches)
    timings = {"inputs": t1 - t0, "match": t2 - t1, "prosac_icp": time.perf_counter() - t2}
    record = {"source": "network", "checked": False, "agree": None, "disagreement": None}
    if settings.check_seed or (settings.fallback and rs.low_confidence):
        t3 = time.perf_counter()
        fpfh = rigid_seed(case, rigid, seed)
        timings["fpfh_seed"] = time.perf_counter() - t3
        t4 = time.perf_counter()
        rs, record = check_against_fpfh(case, rs, fpfh, settings, tto, seed)
        timings["check"] = time.perf_counter() - t4
    return NetworkSeed(**{f.name: getattr(rs, f.name) for f in fields(RigidSeed)}, inputs=x,
                       match_confidence=matches.confidence, network_timings=timings,
                       fallback=record["source"] == "fallback", check=record)


def check_against_fpfh(case, net_seed: RigidSeed, fpfh: RigidSeed, settings: AmortizedSettings,
                       tto: TTOSettings, seed: int = 0) -> tuple[RigidSeed, dict]:
    """The network's seed or the FPFH seed, by the data; returns (seed, JSON-ready record).

    - the network's seed is doubtful and the FPFH seed is not (``settings.fallback``): the
      FPFH seed, source "fallback" — a learned matcher fails on livers unlike its training
      set, and a wrong pose can still score a fair Dice; FPFH does not share its failure modes;
    - without ``settings.check_seed``, the network's seed otherwise;
    - the two rotations within ``settings.agree_deg``: the network's, ``agree``;
    - else both poses get the TTO's rigid warm-up (:func:`v2r.tto.start.rank_poses`) and the
      lower loss is kept (``disagreement`` "network" or "fpfh"); a runner-up within
      ``tto.candidate_margin`` is "unresolved": the lower is still kept, low-confidence.
    """
    from ..geometry.transform import rotation_angle_deg
    from ..tto.start import rank_poses

    angle = float(rotation_angle_deg(net_seed.transform.rotation, fpfh.transform.rotation))
    record = {"source": "network", "checked": bool(settings.check_seed), "agree": angle <= settings.agree_deg,
              "disagreement": None, "rotation_between_deg": angle}
    if settings.fallback and net_seed.low_confidence and not fpfh.low_confidence:
        return fpfh, {**record, "source": "fallback"}
    if not settings.check_seed or record["agree"]:
        return net_seed, record
    rank = rank_poses(case, [net_seed.transform, fpfh.transform], tto, seed)
    record["warmup_losses"] = {"network": rank.losses[0], "fpfh": rank.losses[1]}
    chosen = (net_seed, fpfh)[rank.best]
    record["source"] = ("network", "fpfh")[rank.best]
    record["disagreement"] = "unresolved" if rank.ambiguous else record["source"]
    if rank.ambiguous:
        reason = (f"the network's and the FPFH seed are {angle:.0f} deg apart and fit the views about equally "
                  f"(warm-up loss {rank.losses[0]:.4g} vs {rank.losses[1]:.4g})")
        chosen = replace(chosen, low_confidence=True, reasons=tuple(chosen.reasons) + (reason,))
    return chosen, record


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


def refine_with_tto(case, net: Vis2RegNet, seed_result: NetworkSeed, tto_settings, seed: int = 0, progress=None,
                    pose: Similarity | None = None):
    """A TTO that starts where the network ends: the seed pose (or ``pose``, e.g. another of
    its candidates the data prefer) and the network's Δ at that pose, with TTO's fit taking
    what is left (:func:`v2r.tto.fit_tto` with ``initial_displacement``: its rigid warm-up
    poses the network-deformed liver). Returns the :class:`v2r.tto.TTOResult`."""
    from ..tto import fit_tto

    x, pose = seed_result.inputs, seed_result.transform if pose is None else pose
    return fit_tto(case, pose, tto_settings, seed, progress,
                   initial_displacement=lambda pts: network_displacement(net, x, pose, pts))
