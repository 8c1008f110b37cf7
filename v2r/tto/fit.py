"""The fit loop: :func:`fit_tto` minimises :class:`v2r.tto.problem.Problem`'s loss.

1. rigid warm-up: deformation and its regularisers frozen, the data terms move the pose
   (and the depth corrections), Adam;
2. joint: everything, AdamW with a cosine schedule, gradient clipping on the field (SIREN
   with ω₀ = 30 can diverge without it), early stopping on a loss plateau.

The best iterate is kept; a NaN loss or an exploding Δ stops the fit at the best iterate
and says so. Lengths in mm.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..geometry.transform import Similarity
from .problem import Problem
from .settings import TTOSettings


@dataclass(frozen=True, eq=False)
class TTOResult:
    """transform: refined similarity preop -> world. warped: (V, 3) world, mm.
    displacement: (V, 3) Δ at the vertices, preop frame, mm. curve: per-iteration loss
    terms. splat_dice: per-view Dice of the final splat silhouette at the working
    resolution. depth_corrections: per view {scale, tilt_x, tilt_y}. stopped: why the
    loop ended. diverged: True when a NaN or an exploding Δ stopped it.
    displacement_at: a function (N, 3) preop points, mm -> (N, 3) Δ there, mm, defined inside
    the volume too (:meth:`v2r.tto.problem.Problem.displacement_at`). start: the pose the fit
    started from, preop -> world: the seed's, made metric where the depth is absolute
    (:func:`v2r.rigid.seed.metric_pose`), which elastic ICP's pose prior is centred on."""

    transform: Similarity
    warped: np.ndarray
    displacement: np.ndarray
    curve: list
    iterations: int
    stopped: str
    diverged: bool
    splat_dice: list
    depth_corrections: list
    seconds: float
    displacement_at: object = None
    start: Similarity | None = None


def fit_tto(case, seed_transform: Similarity, settings: TTOSettings = TTOSettings(), seed: int = 0,
            progress=None, initial_displacement=None, parts=None) -> TTOResult:
    """Fit the rigid refinement, depth corrections and Δ to ``case`` from ``seed_transform``.

    seed_transform: preop -> world similarity (the rigid seed). progress(iteration,
    total, loss) is called every iteration when given.
    initial_displacement: None, or a function (N, 3) preop points, mm -> (N, 3) Δ₀ in mm
    (e.g. the amortized network's field): the fit starts from Δ = Δ₀ (the rigid warm-up
    included) and its deformation learns Δ − Δ₀; the losses and the elastic energy see
    the whole Δ, the rigid anchoring only the learned part.
    parts: the case's pose-independent :class:`v2r.tto.problem.ProblemParts` for ``settings`` and
    ``seed``, where several poses are fitted (None: built here).
    Everything is seeded: the same case, settings and seed give the same result
    (bit-identical with ``torch.set_num_threads(1)``).
    """
    t_start = time.perf_counter()
    s = settings
    problem = Problem(case, seed_transform, s, seed, initial_displacement, parts)
    curve: list[dict] = []
    stopped, diverged = "finished", False
    n_total = s.warmup_iters + s.iters

    # 1. rigid warm-up (and depth corrections)
    opt = RigidAdam(problem.rigid_groups())
    for it in range(s.warmup_iters):
        total, terms, _, _ = problem.loss(False)
        if not torch.isfinite(total):
            stopped, diverged = f"non-finite loss in the rigid warm-up at iteration {it}", True
            break
        opt.zero_grad()
        total.backward()
        opt.step()
        curve.append({"iteration": it, "phase": "rigid", "total": float(total.detach()), **terms})
        if progress:
            progress(it + 1, n_total, float(total.detach()))

    # 2. joint optimisation, keeping the best iterate
    if s.pose_prior_from == "warmup":
        problem.anchor_pose()
    best = (math.inf, None, -1)
    joint = s.iters if not diverged else 0
    if joint:
        lr = s.lr_nodes if s.deformation == "nodes" else s.lr_field
        field_params = list(problem.deform.parameters())
        groups = [{"params": field_params, "lr": lr, "weight_decay": s.weight_decay}] + \
            [dict(g, weight_decay=0.0) for g in problem.rigid_groups()]
        opt = torch.optim.AdamW(groups)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(s.iters, 1))
        best = (math.inf, _snapshot(*problem.modules), -1)
    smooth, best_smooth, since = None, math.inf, 0
    for it in range(joint):
        total, terms, delta, _ = problem.loss(True)
        dmax = float(delta.detach().norm(dim=1).max())
        if not torch.isfinite(total) or dmax > s.max_displacement_mm:
            stopped = (f"diverged at iteration {s.warmup_iters + it}: "
                       + ("non-finite loss" if not torch.isfinite(total)
                          else f"|Δ| = {dmax:.1f} mm > {s.max_displacement_mm:g} mm") + "; kept the best iterate")
            diverged = True
            break
        value = float(total.detach())
        if value < best[0]:
            best = (value, _snapshot(*problem.modules), it)
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(field_params, s.grad_clip)
        opt.step()
        sched.step()
        curve.append({"iteration": s.warmup_iters + it, "phase": "joint", "total": value,
                      "max_displacement_mm": dmax, **terms})
        if progress:
            progress(s.warmup_iters + it + 1, n_total, value)
        smooth = value if smooth is None else 0.8 * smooth + 0.2 * value
        if smooth < best_smooth * (1 - s.min_improvement):
            best_smooth, since = smooth, 0
        else:
            since += 1
            if since >= s.patience:
                stopped = f"converged at iteration {s.warmup_iters + it} (loss plateau)"
                break
    if best[2] >= 0:
        _restore(problem.modules, best[1])

    with torch.no_grad():
        from ..evaluation.metrics import dice

        _, _, _, views = problem.loss(True)
        splat_dice = [dice(v.silhouette.numpy() >= 0.5, v.mask.numpy() >= 0.5,
                           None if v.valid is None else v.valid.numpy() >= 0.5) for v in views]
        delta = problem.vertex_displacement()
        displacement = delta.double().numpy()
        warped = problem.warped(delta)
    return TTOResult(problem.transform(), warped, displacement, curve, len(curve), stopped, diverged,
                     splat_dice, problem.depth.to_json(), time.perf_counter() - t_start,
                     problem.displacement_at, problem.seed_transform)


class RigidAdam:
    """Adam with torch.optim.Adam's update and defaults (β = 0.9, 0.999; ε = 1e-8; no weight
    decay) over the rigid warm-up's few small tensors. Why not torch.optim.Adam: an
    optimizer's first construction imports torch._dynamo, about 2 s on a laptop CPU, longer
    than the whole warm-up it drives (the default pipeline runs nothing else of torch.optim).
    groups: [{"params": [tensor, ...], "lr": float}, ...] as torch.optim takes them."""

    def __init__(self, groups: list[dict], betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.groups = [(list(g["params"]), float(g["lr"])) for g in groups]
        self.betas, self.eps, self.steps = betas, eps, 0
        self.moments = {id(p): (torch.zeros_like(p), torch.zeros_like(p)) for ps, _ in self.groups for p in ps}

    def zero_grad(self) -> None:
        for ps, _ in self.groups:
            for p in ps:
                p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        self.steps += 1
        b1, b2 = self.betas
        c1, c2 = 1.0 - b1 ** self.steps, math.sqrt(1.0 - b2 ** self.steps)
        for ps, lr in self.groups:
            for p in ps:
                if p.grad is None:
                    continue
                m, v = self.moments[id(p)]
                m.lerp_(p.grad, 1.0 - b1)
                v.mul_(b2).addcmul_(p.grad, p.grad, value=1.0 - b2)
                p.addcdiv_(m, (v.sqrt() / c2).add_(self.eps), value=-lr / c1)


def _snapshot(*modules):
    return [{k: v.detach().clone() for k, v in m.state_dict().items()} for m in modules]


def _restore(modules, snap):
    for m, st in zip(modules, snap):
        m.load_state_dict(st)
