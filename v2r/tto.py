"""Test-time optimisation (TTO): the displacement field fitted to one case.

Starting at the rigid seed, a small rigid refinement (rotation, translation, log-scale)
and the field Δ(x) are optimised against the six visibility-aware losses, views rendered
at a low working resolution:

1. rigid warm-up: field and its regularisers frozen, the data terms move the pose;
2. joint: field + pose, all six terms, AdamW with a cosine schedule, gradient clipping
   (SIREN with ω₀ = 30 can diverge without it), early stopping on a loss plateau.

The best iterate is kept; a NaN loss or an exploding Δ stops the fit at the best iterate
and says so. Everything is seeded: the same case, settings and seed give the same result
(bit-identical with ``torch.set_num_threads(1)``). Lengths in mm.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .camera import Camera
from .field import DisplacementField, FieldSettings, remove_rigid_part, rigid_part, warp
from .losses import LossWeights, ViewTerms, knn_graph, registration_loss
from .render import downsample_mask, point_spacing, render_points, splat_radius, visible_domain
from .transform import Similarity


@dataclass(frozen=True)
class TTOSettings:
    """The per-case optimisation (pipeline section ``[tto]``).

    max_points: preop points the field is fitted on (the mesh's vertices if it has no
    more, else an even surface sampling). resolution: the longer side of the working
    images, pixels. points_per_pixel: K of the rasterizer. splat_scale: splat radius in
    units of the projected point spacing. obs_points: observed points kept per view.
    warmup_iters / iters: rigid warm-up and joint iterations. lr_field: AdamW learning
    rate of the field; lr_rotation (rad), lr_translation (mm), lr_scale (log): of the
    rigid refinement. max_scale_change: the refinement's scale stays within
    exp(±max_scale_change) of the seed's. grad_clip: max gradient norm of the field.
    patience / min_improvement: stop when the smoothed loss has not improved by this
    relative amount for this many iterations. max_displacement_mm: |Δ| beyond this
    counts as divergence. gate: the visible domain's mask gate (False = the paper's
    "without gate" ablation). symmetric_l3d: L3D symmetric instead of one-way (the
    "sym-3d" ablation). anchor_rigid: subtract the field's best-fitting rigid motion so
    the refinement alone carries the pose. knn: neighbours of the regularisers.
    """

    max_points: int = 6000
    resolution: int = 160
    points_per_pixel: int = 16
    splat_scale: float = 1.0
    obs_points: int = 3000
    warmup_iters: int = 30
    iters: int = 170
    lr_field: float = 1e-4
    lr_rotation: float = 2e-3
    lr_translation: float = 0.3
    lr_scale: float = 1e-3
    weight_decay: float = 0.0
    max_scale_change: float = 0.1
    grad_clip: float = 1.0
    patience: int = 25
    min_improvement: float = 2e-3
    max_displacement_mm: float = 60.0
    gate: bool = True
    symmetric_l3d: bool = False
    anchor_rigid: bool = False
    knn: int = 8
    weights: LossWeights = field(default_factory=LossWeights)
    field: FieldSettings = field(default_factory=FieldSettings)


# ---------------------------------------------------------------- small torch geometry

def axis_angle_to_matrix(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (3,) rotation vector, radians -> (3, 3); smooth at 0."""
    theta2 = (omega * omega).sum()
    k = torch.zeros(3, 3, dtype=omega.dtype)
    k = torch.stack([torch.stack([k[0, 0], -omega[2], omega[1]]),
                     torch.stack([omega[2], k[1, 1], -omega[0]]),
                     torch.stack([-omega[1], omega[0], k[2, 2]])])
    # sin(θ)/θ and (1 − cos θ)/θ² by their Taylor series near 0 keep the gradient finite.
    small = theta2 < 1e-8
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / torch.where(small, torch.ones_like(theta2), theta2))
    return torch.eye(3, dtype=omega.dtype) + a * k + b * (k @ k)


# ---------------------------------------------------------------- what is fitted

@dataclass(frozen=True, eq=False)
class ViewTarget:
    """One view at the working resolution.

    camera: working-resolution camera. camera_from_world: (4, 4) float32 tensor.
    mask: (h, w) float32 liver coverage in [0, 1] (area-averaged). valid: (h, w) float32,
    1 where the silhouette is known (ignore mask), or None. points: (M, 3) float32 observed
    cloud, this camera's frame, mm.
    """

    camera: Camera
    camera_from_world: torch.Tensor
    mask: torch.Tensor
    valid: torch.Tensor | None
    points: torch.Tensor


def working_points(mesh, max_points: int, seed: int) -> np.ndarray:
    """(N, 3) preop points the field is fitted on, mm: the vertices, or an even surface
    sampling of ``max_points`` when the mesh has more vertices."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if len(v) <= max_points:
        return v
    import trimesh

    pts, _ = trimesh.sample.sample_surface_even(mesh, max_points, seed=seed)
    return np.asarray(pts, dtype=np.float64)


def prepare_views(case, settings: TTOSettings, rng: np.random.Generator) -> list[ViewTarget]:
    out = []
    for v in case.views:
        cam = v.camera.scaled_to(settings.resolution)
        mask = torch.from_numpy(downsample_mask(v.mask, cam.size))
        valid = None
        if v.ignore is not None:
            valid = torch.from_numpy(downsample_mask(~v.ignore, cam.size))
        q = v.points
        if len(q) > settings.obs_points:
            q = q[np.sort(rng.choice(len(q), settings.obs_points, replace=False))]
        out.append(ViewTarget(cam, torch.as_tensor(cam.camera_from_world, dtype=torch.float32), mask, valid,
                              torch.as_tensor(q, dtype=torch.float32)))
    return out


def to_camera(points_world: torch.Tensor, camera_from_world: torch.Tensor) -> torch.Tensor:
    """(N, 3) world -> (N, 3) camera frame, mm."""
    return points_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]


class RigidRefinement(torch.nn.Module):
    """A bounded similarity correction applied after the seed, about the posed centroid c:
    ``y ↦ s R(ω) (y − c) + c + δ`` with ``s = exp(m · tanh(σ))``."""

    def __init__(self, centre: np.ndarray, max_scale_change: float):
        super().__init__()
        self.omega = torch.nn.Parameter(torch.zeros(3))
        self.delta = torch.nn.Parameter(torch.zeros(3))
        self.sigma = torch.nn.Parameter(torch.zeros(()))
        self.register_buffer("centre", torch.as_tensor(centre, dtype=torch.float32))
        self.max_scale_change = max_scale_change

    def parts(self):
        return torch.exp(self.max_scale_change * torch.tanh(self.sigma)), axis_angle_to_matrix(self.omega)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        s, r = self.parts()
        return s * (y - self.centre) @ r.T + self.centre + self.delta

    def similarity(self) -> Similarity:
        """The correction as a numpy Similarity (world -> world)."""
        with torch.no_grad():
            s, r = self.parts()
            c = self.centre.double().numpy()
            r = r.double().numpy()
            return Similarity(float(s), r, c + self.delta.double().numpy() - float(s) * r @ c)


# ---------------------------------------------------------------- the fit

@dataclass(frozen=True, eq=False)
class TTOResult:
    """transform: refined similarity preop -> world. warped: (V, 3) world, mm.
    displacement: (V, 3) Δ at the vertices, preop frame, mm. curve: per-iteration loss
    terms. splat_dice: per-view Dice of the final splat silhouette at the working resolution.
    stopped: why the loop ended. diverged: True when a NaN or an exploding Δ stopped it."""

    transform: Similarity
    warped: np.ndarray
    displacement: np.ndarray
    curve: list
    iterations: int
    stopped: str
    diverged: bool
    splat_dice: list
    seconds: float


def fit_tto(case, seed_transform: Similarity, settings: TTOSettings = TTOSettings(), seed: int = 0,
            progress=None, initial_displacement=None) -> TTOResult:
    """Fit the rigid refinement and Δ to ``case`` from ``seed_transform`` (preop -> world).

    progress(iteration, total, loss) is called every iteration when given.
    initial_displacement: None, or a function (V, 3) preop points, mm -> (V, 3) Δ₀ in mm
    (e.g. the amortized network's field): the fit starts from Δ = Δ₀ and its field learns
    Δ − Δ₀ (the regularisers see the whole Δ).
    """
    t0 = time.perf_counter()
    torch.manual_seed(seed)  # nothing random should depend on it, but keep any stray op seeded
    rng = np.random.default_rng(seed)
    x_np = working_points(case.preop, settings.max_points, seed)
    x = torch.as_tensor(x_np, dtype=torch.float32)
    targets = prepare_views(case, settings, rng)
    spacing = point_spacing(x_np) * seed_transform.scale
    knn = knn_graph(x_np, settings.knn)

    field_ = DisplacementField.for_points(np.asarray(case.preop.vertices), settings.field, seed)
    base = torch.zeros_like(x) if initial_displacement is None else \
        torch.as_tensor(initial_displacement(x_np), dtype=torch.float32)
    s0 = torch.tensor(seed_transform.scale, dtype=torch.float32)
    r0 = torch.as_tensor(seed_transform.rotation, dtype=torch.float32)
    t0_ = torch.as_tensor(seed_transform.translation, dtype=torch.float32)
    refine = RigidRefinement(seed_transform.apply(x_np).mean(0), settings.max_scale_change)

    def forward(with_field: bool):
        delta = field_(x) if with_field else torch.zeros_like(x)
        if with_field and settings.anchor_rigid:
            delta = remove_rigid_part(delta, x, *rigid_part(delta, x))
        delta = delta + base
        world = refine(warp(x, delta, s0, r0, t0_))
        per_view = []
        for tv in targets:
            pc = to_camera(world, tv.camera_from_world)
            radius = splat_radius(pc, tv.camera, spacing, settings.splat_scale)
            sil, depth, _ = render_points(pc, tv.camera, radius, settings.points_per_pixel)
            vis = visible_domain(depth, sil, tv.mask, tv.camera, gate=settings.gate, valid=tv.valid)
            per_view.append(ViewTerms(pc, tv.points, vis, sil, tv.mask, tv.valid))
        total, terms = registration_loss(per_view, x, delta, knn, settings.weights, settings.symmetric_l3d)
        return total, {k: float(v.detach()) for k, v in terms.items()}, delta, per_view

    rigid_params = [{"params": [refine.omega], "lr": settings.lr_rotation},
                    {"params": [refine.delta], "lr": settings.lr_translation},
                    {"params": [refine.sigma], "lr": settings.lr_scale}]
    curve: list[dict] = []
    stopped, diverged = "finished", False
    n_total = settings.warmup_iters + settings.iters

    # 1. rigid warm-up
    opt = torch.optim.Adam(rigid_params)
    for it in range(settings.warmup_iters):
        total, terms, _, _ = forward(False)
        if not torch.isfinite(total):
            stopped, diverged = f"non-finite loss in the rigid warm-up at iteration {it}", True
            break
        opt.zero_grad()
        total.backward()
        opt.step()
        curve.append({"iteration": it, "phase": "rigid", "total": float(total), **terms})
        if progress:
            progress(it + 1, n_total, float(total))

    # 2. joint optimisation, keeping the best iterate
    groups = [{"params": list(field_.parameters()), "lr": settings.lr_field,
               "weight_decay": settings.weight_decay}] + [dict(g, weight_decay=0.0) for g in rigid_params]
    opt = torch.optim.AdamW(groups)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(settings.iters, 1))
    best = (math.inf, _snapshot(field_, refine), -1)
    smooth, best_smooth, since = None, math.inf, 0
    for it in range(settings.iters if not diverged else 0):
        total, terms, delta, _ = forward(True)
        dmax = float(delta.detach().norm(dim=1).max())
        if not torch.isfinite(total) or dmax > settings.max_displacement_mm:
            stopped = (f"diverged at iteration {it}: " + ("non-finite loss" if not torch.isfinite(total)
                       else f"|Δ| = {dmax:.1f} mm > {settings.max_displacement_mm:g} mm") + "; kept the best iterate")
            diverged = True
            break
        value = float(total)
        if value < best[0]:
            best = (value, _snapshot(field_, refine), it)
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(field_.parameters(), settings.grad_clip)
        opt.step()
        sched.step()
        curve.append({"iteration": settings.warmup_iters + it, "phase": "joint", "total": value,
                      "max_displacement_mm": dmax, **terms})
        if progress:
            progress(settings.warmup_iters + it + 1, n_total, value)
        smooth = value if smooth is None else 0.8 * smooth + 0.2 * value
        if smooth < best_smooth * (1 - settings.min_improvement):
            best_smooth, since = smooth, 0
        else:
            since += 1
            if since >= settings.patience:
                stopped = f"converged at iteration {settings.warmup_iters + it} (loss plateau)"
                break
    if best[2] >= 0:
        _restore(field_, refine, best[1])

    with torch.no_grad():
        total, terms, _, per_view = forward(True)
        from .metrics import dice

        splat_dice = [dice(p.silhouette.numpy() >= 0.5, p.mask.numpy() >= 0.5,
                           None if p.valid is None else p.valid.numpy() >= 0.5) for p in per_view]
        verts = torch.as_tensor(np.asarray(case.preop.vertices), dtype=torch.float32)
        dv = field_(verts)
        if settings.anchor_rigid:
            dv = remove_rigid_part(dv, verts, *rigid_part(field_(x), x))
        if initial_displacement is not None:
            dv = dv + torch.as_tensor(initial_displacement(verts.double().numpy()), dtype=torch.float32)
        warped = refine(warp(verts, dv, s0, r0, t0_)).double().numpy()
    transform = refine.similarity().compose(seed_transform)
    return TTOResult(transform, warped, dv.double().numpy(), curve, len(curve), stopped, diverged,
                     splat_dice, time.perf_counter() - t0)


def _snapshot(*modules):
    return [{k: v.detach().clone() for k, v in m.state_dict().items()} for m in modules]


def _restore(field_, refine, snap):
    field_.load_state_dict(snap[0])
    refine.load_state_dict(snap[1])
