"""Which pose the data prefer: candidate poses scored by the TTO's own rigid warm-up.

:func:`rank_poses` gives each pose the fit's rigid warm-up (``fit_tto`` with no joint
iterations: silhouettes with the ignore logic, robust surface distance of the observed
clouds to the posed model, per-view depth consistency — the fit's own objective without
the deformation) and ranks them by the lowest loss reached; a runner-up within
``candidate_margin`` (relative) of the best makes the ranking ambiguous. It is the one
scorer of poses: :func:`choose_start` (the TTO's start among the rigid seed's candidates)
and the amortized modes' check of the network's seed against the FPFH seed
(:func:`v2r.amortized.register.network_seed`) both use it.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from ..runtime.threads import spread
from ..geometry.transform import Similarity
from .settings import TTOSettings


# the rigid seeds a global search found (PROSAC on FPFH or on the network's matches); the
# others (--init, the true pose) are starts a user gave, never searched around
SEARCHED = ("prosac", "network")


class PoseRanking(NamedTuple):
    """losses: the warm-up's lowest loss per pose (given order); best, second: indices of the
    lowest and the runner-up; ambiguous: the runner-up within the margin of the best; fits:
    the warm-ups themselves (:class:`v2r.tto.fit.TTOResult`, given order)."""

    losses: list[float]
    best: int
    second: int
    ambiguous: bool
    fits: list


class Start(NamedTuple):
    """The fit's start (:func:`choose_start`): pose preop → world; record: JSON-ready;
    doubts: reasons for low confidence; warmup: the chosen pose's rigid warm-up when the
    candidates were ranked (a fit of ``iters = 0`` from ``pose``: the same result), else None;
    given: the seed was a pose the fit was given (``--init``, a benchmark's true pose), not
    one a search found (``SEARCHED``); settled: the seed's doubts the ranking settled (its
    reasons, as the seed gave them: ``TTOSettings.settle_rival_deg``)."""

    pose: Similarity
    record: dict
    doubts: tuple
    warmup: object = None
    given: bool = False
    settled: tuple = ()


def rank_poses(case, poses: list[Similarity], s: TTOSettings, seed: int = 0) -> PoseRanking:
    """Rank two or more poses preop → world by the rigid warm-up of ``s`` (see the module doc)."""
    from .fit import fit_tto
    from .problem import ProblemParts

    if len(poses) < 2:
        raise ValueError("rank_poses needs at least two poses")
    probe = dataclasses.replace(s, iters=0)
    parts = ProblemParts.build(case, probe, seed)  # once: only the masks' dilation depends on the pose
    fits = spread(lambda pose: fit_tto(case, pose, probe, seed, parts=parts), poses)
    losses = [min(p["total"] for p in r.curve) if r.curve else float("inf") for r in fits]
    order = np.argsort(losses, kind="stable")
    best, second = int(order[0]), int(order[1])
    return PoseRanking([float(x) for x in losses], best, second,
                       bool(losses[second] <= losses[best] * (1.0 + s.candidate_margin)), fits)


def distinct_candidates(seed_result, s: TTOSettings) -> list:
    """The rigid seed's candidates the start ranks: up to ``s.candidates``, in the seed's order,
    each at least ``s.candidate_deg`` in rotation from those kept before it."""
    from ..geometry.transform import rotation_angle_deg

    kept = []
    for c in seed_result.candidates or ():
        if len(kept) >= s.candidates:
            break
        if all(rotation_angle_deg(c.transform.rotation, k.transform.rotation) >= s.candidate_deg for k in kept):
            kept.append(c)
    return kept


def screened(case, turned: list, s: TTOSettings, seed: int = 0) -> list:
    """The rescue's turned starts that join the ranking: all of them, or with more than
    ``s.rescue_keep`` (and ``s.rescue_screen_iters`` > 0) the ``rescue_keep`` whose warm-up of
    ``rescue_screen_iters`` iterations ends lowest, in the given order. The whole warm-up of
    each start is what a rescue costs (~0.6 s; an ambiguous seed turns into 40-60 starts)."""
    if s.rescue_screen_iters <= 0 or len(turned) <= s.rescue_keep:
        return turned
    short = dataclasses.replace(s, warmup_iters=min(s.rescue_screen_iters, s.warmup_iters))
    losses = rank_poses(case, [c.transform for c in turned], short, seed).losses
    best = np.sort(np.argsort(losses, kind="stable")[: s.rescue_keep])
    return [turned[i] for i in best]


def choose_start(case, seed_result, s: TTOSettings, seed: int = 0, rigid=None) -> Start:
    """The start pose of the fit: the rigid seed's winner, or another of its candidates that
    the data prefer.

    Up to ``s.candidates`` candidates at least ``s.candidate_deg`` apart in rotation are
    ranked by :func:`rank_poses`; the lowest final loss wins. When a seed of a global search
    (``SEARCHED``: FPFH's or the network's matches) is ambiguous (``seed_result.rival_deg``)
    and ``s.rescue`` is on, the kept candidates turned by ``s.rescue_turns_deg`` and refined
    with ``rigid`` (the seed's :class:`v2r.rigid.RigidSettings`) join the ranking
    (:func:`v2r.rigid.seed.turned_candidates`), screened first when there are many
    (:func:`screened`). When the ranking is ambiguous the choice is
    doubtful and said so; when it is not, a rival nearer than ``s.settle_rival_deg`` is no
    longer a doubt of the seed's (``Start.settled``).
    """
    from ..geometry.transform import rotation_angle_deg

    kept = distinct_candidates(seed_result, s)
    given = seed_result.method not in SEARCHED
    made = turned = []
    # Only an ambiguous searched seed (another pose tens of degrees away fits about as well) is
    # searched around: there the search itself is in doubt. A seed doubted for its fit (a low
    # silhouette Dice, a high residual) has one pose the data single out, and more starts
    # only give the warm-up's objective more wrong poses to prefer (docs/tto.md).
    if s.rescue and rigid is not None and seed_result.rival_deg is not None and not given and kept:
        from ..rigid.seed import turned_candidates

        made = turned_candidates(case, kept, rigid, s.rescue_turns_deg, seed)
        turned = screened(case, made, s, seed)
        kept = kept + turned
    if len(kept) <= 1:
        return Start(seed_result.transform, {"candidates_tried": 1, "chosen": 0}, (), given=given)
    rank = rank_poses(case, [c.transform for c in kept], s, seed)
    losses, best, second = rank.losses, rank.best, rank.second
    record = {"candidates_tried": len(kept), "turned_candidates": len(turned),
              "turned_screened": len(made) - len(turned), "chosen": best, "warmup_losses": losses,
              "rotation_from_seed_deg": [float(rotation_angle_deg(c.transform.rotation, kept[0].transform.rotation))
                                         for c in kept]}
    doubts = settled = ()
    if rank.ambiguous:
        apart = rotation_angle_deg(kept[best].transform.rotation, kept[second].transform.rotation)
        doubts = (f"ambiguous start: candidate poses {apart:.0f} deg apart fit the "
                  f"views about equally (loss {losses[best]:.4g} vs {losses[second]:.4g})",)
    elif made and seed_result.rival_deg < s.settle_rival_deg:  # the rescue ran: a searched seed with a rival
        from ..rigid.seed import rival_reason

        reason = rival_reason(seed_result.rival_deg)
        settled = (reason,) if reason in seed_result.reasons else ()
        if settled:
            record["settled"] = (f"the seed's rival {seed_result.rival_deg:.0f} deg away: the ranking's runner-up "
                                 f"ends {losses[second] / losses[best] - 1.0:.0%} above its winner")
    return Start(kept[best].transform, record, doubts, rank.fits[best], given, settled)


def fit_from(case, start: Start, s: TTOSettings, seed: int = 0, progress=None):
    """The TTO from ``start`` (:func:`v2r.tto.fit.fit_tto`), with the settings its kind wants
    (:meth:`TTOSettings.for_start`: a given start's rotation held or free); with ``s.iters = 0``
    and the candidates ranked, the chosen pose's warm-up is that very fit and is not run again."""
    from .fit import fit_tto

    if start.warmup is not None and s.iters == 0:
        return start.warmup
    return fit_tto(case, start.pose, s.for_start(start.given), seed, progress)
