"""The fit's objective on one case: the views at the working resolution, the preop surface
samples, and :class:`Problem`, which holds what is optimised and evaluates the loss.

``Problem.loss`` renders the warped model points into every view and combines the data
terms and priors: the one definition that :func:`v2r.tto.fit.fit_tto` minimises (and that
the amortized trainer shares through :func:`prepare_views` / :func:`view_terms`). Lengths in mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from ..geometry.camera import Camera
from ..nonrigid.field import warp
from ..nonrigid.losses import ViewTerms, knn_graph, registration_loss
from ..render.points import downsample_mask, point_spacing, render_points, splat_radius, visible_domain
from ..geometry.transform import Similarity
from .parts import Deformation, DepthCalibration, RigidRefinement, plus, sparse_torch, to_camera
from .settings import TTOSettings
from ..geometry.sampling import surface_samples
from ..render.masks import dilate_mask, robust_valid


@dataclass(frozen=True, eq=False)
class ViewTarget:
    """One view at the working resolution.

    camera: working-resolution camera. camera_from_world: (4, 4) float32 tensor.
    mask: (h, w) float32 liver coverage in [0, 1] (area-averaged). valid: (h, w) float32
    weight of the silhouette term (0 where the liver may be hidden), or None. points:
    (M, 3) float32 observed cloud, this camera's frame, mm. rays: (M, 2) its x/z, y/z.
    """

    camera: Camera
    camera_from_world: torch.Tensor
    mask: torch.Tensor
    valid: torch.Tensor | None
    points: torch.Tensor
    rays: torch.Tensor


class ViewData(NamedTuple):
    """What a view contributes that does not depend on the pose: the working-resolution camera,
    its camera_from_world (4, 4) float32 tensor, the trusted pixels (h, w) float32 or None, and
    the observed cloud (M, 3) float32 camera mm, denoised and subsampled, with its rays (M, 2)."""

    camera: Camera
    camera_from_world: torch.Tensor
    valid: torch.Tensor | None
    points: torch.Tensor
    rays: torch.Tensor


def view_data(case, settings: TTOSettings, rng: np.random.Generator) -> list[ViewData]:
    """Each view's pose-independent part (:class:`ViewData`); ``rng`` subsamples the clouds."""
    out = []
    for v in case.views:
        cam = v.camera.scaled_to(settings.resolution)
        if v.ignore is not None:
            valid_full = ~v.ignore
        elif settings.silhouette == "robust":
            valid_full = robust_valid(v.mask, settings.closing_fraction)
        else:
            valid_full = None
        valid = None if valid_full is None else torch.from_numpy(
            (downsample_mask(valid_full, cam.size) > 0.999).astype(np.float32))
        q = v.points
        if settings.outlier_removal:
            from ..rigid.features import statistical_inliers

            q = q[statistical_inliers(q)]
        if len(q) > settings.obs_points:
            q = q[np.sort(rng.choice(len(q), settings.obs_points, replace=False))]
        qt = torch.as_tensor(q, dtype=torch.float32)
        out.append(ViewData(cam, torch.as_tensor(cam.camera_from_world, dtype=torch.float32), valid,
                            qt, qt[:, :2] / qt[:, 2:3]))
    return out


def prepare_views(case, settings: TTOSettings, rng: np.random.Generator | None,
                  splat_radius_mm: float = 0.0, seed_points_world: np.ndarray | None = None,
                  data: list[ViewData] | None = None) -> list[ViewTarget]:
    """The case's views at the working resolution, clouds denoised and subsampled.

    splat_radius_mm, seed_points_world: with ``silhouette_dilation``, the expected splat
    radius (mm) and the seed-posed model points (N, 3) world, which give its size in pixels:
    the one part that depends on the pose. data: the views' :func:`view_data`, where it was
    made already (then ``rng`` is not used).
    """
    data = view_data(case, settings, rng) if data is None else data
    out = []
    for v, d in zip(case.views, data):
        full_mask = v.mask
        if settings.silhouette_dilation > 0 and seed_points_world is not None:
            z = np.median((seed_points_world @ v.camera.camera_from_world[:3, :3].T + v.camera.camera_from_world[:3, 3])[:, 2])
            r_full = splat_radius_mm * max(v.camera.fx, v.camera.fy) / max(z, 1e-6)
            full_mask = dilate_mask(v.mask, settings.silhouette_dilation * r_full)
        mask = torch.from_numpy(downsample_mask(full_mask, d.camera.size))
        out.append(ViewTarget(d.camera, d.camera_from_world, mask, d.valid, d.points, d.rays))
    return out


class ProblemParts(NamedTuple):
    """What :class:`Problem` needs that depends on the case, the settings and the seed but not
    on the pose, built once for the many poses a ranking tries (:meth:`build`).

    vertices: (V, 3) float64 preop mm; faces: (F, 3); samples: (N, 3) float64 preop mm, even on
    the surface; bary: their (N, V) barycentric matrix; spacing: the samples' mean spacing in
    preop mm; knn: their kNN graph; normals: (N, 3) float32 outward unit normals; elastic: the
    elastic model or None; views: each view's :class:`ViewData`.
    """

    vertices: np.ndarray
    faces: np.ndarray
    samples: np.ndarray
    bary: object
    spacing: float
    knn: object
    normals: torch.Tensor
    elastic: object
    views: list

    @classmethod
    def build(cls, case, settings: TTOSettings, seed: int = 0) -> "ProblemParts":
        s = settings
        rng = np.random.default_rng(seed)
        verts_np = np.asarray(case.preop.vertices, dtype=np.float64)
        faces_np = np.asarray(case.preop.faces)
        x_np, bary = surface_samples(verts_np, faces_np, s.max_points, seed)
        elastic = None
        if s.deformation == "nodes" or s.elastic_weight > 0:
            from ..nonrigid.elastic import elastic_model

            elastic = elastic_model(verts_np, faces_np, elastic_settings(s))
        return cls(verts_np, faces_np, x_np, bary, point_spacing(x_np), knn_graph(x_np, s.knn),
                   sample_normals(verts_np, faces_np, bary, s.normal_radius_mm), elastic, view_data(case, s, rng))


def elastic_settings(s: TTOSettings):
    """The :class:`v2r.nonrigid.elastic.ElasticSettings` of the TTO's elastic model."""
    from ..nonrigid.elastic import ElasticSettings

    return ElasticSettings(young_kpa=s.young_kpa, poisson=s.poisson, max_surface_vertices=s.elastic_vertices,
                           coarse_vertices=s.elastic_vertices)


def sample_normals(vertices: np.ndarray, faces: np.ndarray, bary, radius_mm: float = 0.0) -> torch.Tensor:
    """(N, 3) float32 unit outward normals at the samples of :func:`surface_samples`
    (``bary`` its (N, V) barycentric matrix), preop frame, at the scale of ``radius_mm``
    (:func:`v2r.geometry.mesh.interpolated_normals`; 0: the vertices' own)."""
    from ..geometry.mesh import interpolated_normals

    return torch.as_tensor(interpolated_normals(vertices, faces, bary, radius_mm), dtype=torch.float32)


def view_terms(world: torch.Tensor, targets: list[ViewTarget], s: TTOSettings, spacing: float,
               normals_world: torch.Tensor | None = None, observed: list | None = None,
               data_world: torch.Tensor | None = None) -> list[ViewTerms]:
    """Render the warped model points (N, 3) world mm into every view: the loss inputs.

    spacing: the points' spacing in world mm (sets the splat radius). normals_world: (N, 3)
    their unit normals, world frame (needed by ``data_term = "plane"``). observed: per view
    the (M, 3) observed cloud to use instead of ``targets[i].points`` (depth-corrected).
    data_world: (N, 3) the same points for the surface data terms only (e.g. with the
    pose's gradient stopped); None = ``world``.
    """
    views = []
    for i, tv in enumerate(targets):
        pc = to_camera(world, tv.camera_from_world)
        obs = tv.points if observed is None else observed[i]
        radius = splat_radius(pc, tv.camera, spacing, s.splat_scale)
        sil, depth, _ = render_points(pc, tv.camera, radius, s.points_per_pixel)
        vis = (visible_domain(depth, sil, tv.mask, tv.camera, gate=s.gate, valid=tv.valid) if s.weights.vis
               else pc[:0])
        normals = normals_world @ tv.camera_from_world[:3, :3].T if s.data_term == "plane" else None
        pd = pc if data_world is None else to_camera(data_world, tv.camera_from_world)
        views.append(ViewTerms(pd, obs, vis, sil, tv.mask, tv.valid, normals))
    return views


class Problem:
    """One case's fit objective and what it optimises, from a seed pose.

    Built once per fit from the pose-independent :class:`ProblemParts` (the even surface samples
    x (N, 3) preop mm with their barycentric link to the vertices, the views at the working
    resolution, the elastic model when the settings use it; ``parts``, shared by the poses a
    ranking tries, or built here), the views' masks at this pose, and the three modules that are optimised — :class:`RigidRefinement`
    (``refine``), :class:`DepthCalibration` (``depth``) and :class:`Deformation` (``deform``).
    :meth:`loss` is the objective; :meth:`warped` and :meth:`displacement_at` read the
    result out. ``seed_transform`` is the pose the refinement is relative to (with
    ``depth_scale = "absolute"`` the seed's scale is dropped about the part the views see).
    initial_displacement: None, or a function (N, 3) preop mm -> (N, 3) Δ₀ mm that the
    deformation adds to (the amortized network's field).
    """

    def __init__(self, case, seed_transform: Similarity, settings: TTOSettings, seed: int = 0,
                 initial_displacement=None, parts: ProblemParts | None = None):
        s = self.settings = settings
        parts = ProblemParts.build(case, s, seed) if parts is None else parts
        verts_np, x_np, bary = parts.vertices, parts.samples, parts.bary
        self.x = torch.as_tensor(x_np, dtype=torch.float32)
        self.vertices = torch.as_tensor(verts_np, dtype=torch.float32)
        self.spacing = parts.spacing * seed_transform.scale
        self.targets = prepare_views(case, s, None, self.spacing * s.splat_scale, seed_transform.apply(x_np),
                                     data=parts.views)
        self.knn = parts.knn

        self.elastic = parts.elastic
        if self.elastic is not None:
            self.energy_norm = float(self.elastic.settings.young_kpa * self.elastic.node_volumes.sum())
        self.deform = Deformation(s.deformation, verts_np, s, self.elastic, seed, anchor_points=self.x)
        self.initial_displacement = initial_displacement
        self.base_x = self.base_v = self.base_u = None
        if initial_displacement is not None:
            def base(p): return torch.as_tensor(np.asarray(initial_displacement(p)), dtype=torch.float32)

            self.base_x, self.base_v = base(x_np), base(verts_np)
            self.base_u = base(np.asarray(self.elastic.nodes, dtype=np.float64)) if self.elastic is not None else None
        self.interp_x = self.interp_v = None
        if s.deformation == "nodes":
            self.interp_x = sparse_torch(bary @ self.elastic.interp)
            self.interp_v = sparse_torch(self.elastic.interp)
        # Model normals for the point-to-plane term: the preop's outward normals, carried by the
        # current rotation (the deformation's effect on normals is second order).
        self.normals0 = parts.normals

        if s.depth_scale == "absolute":
            # The preop liver is metric: the seed's scale is dropped, the seen part kept in place
            # (rigid.seed.metric_pose); the views' depth scales start at 1 (the depth is metric
            # in expectation).
            from ..rigid.seed import metric_pose

            seed_transform = metric_pose(case, seed_transform)
        self.seed_transform = seed_transform
        self.s0 = torch.tensor(seed_transform.scale, dtype=torch.float32)
        self.r0 = torch.as_tensor(seed_transform.rotation, dtype=torch.float32)
        self.t0 = torch.as_tensor(seed_transform.translation, dtype=torch.float32)
        self.refine = RigidRefinement(seed_transform.apply(x_np).mean(0),
                                      0.0 if s.depth_scale == "absolute" else s.max_scale_change)
        self.depth = DepthCalibration(len(self.targets), s.depth_scale, 1.0, s.depth_scale_bound,
                                      s.depth_tilt_bound, s.depth_tilt)
        self.pose_anchor = (torch.zeros(3), torch.zeros(3))

    @property
    def modules(self) -> tuple[torch.nn.Module, ...]:
        return self.deform, self.refine, self.depth

    def rigid_groups(self) -> list[dict]:
        """Optimiser parameter groups of the rigid refinement and the depth corrections."""
        s = self.settings
        return [{"params": [self.refine.omega], "lr": s.lr_rotation},
                {"params": [self.refine.delta], "lr": s.lr_translation},
                {"params": [self.refine.sigma], "lr": s.lr_scale},
                {"params": [self.depth.alpha] + ([self.depth.tilts] if self.depth.tilts is not None else []),
                 "lr": s.lr_depth if s.calibrates_depth else 0.0}]

    def anchor_pose(self) -> None:
        """Centre the pose prior on the current pose (``pose_prior_from = "warmup"``)."""
        self.pose_anchor = (self.refine.omega.detach().clone(), self.refine.delta.detach().clone())

    def loss(self, with_deformation: bool):
        """The objective at the current parameters.

        Returns (total (), {term: float}, Δ (N, 3) at the samples mm, the per-view
        :class:`v2r.nonrigid.losses.ViewTerms`). Without the deformation (the rigid warm-up) Δ is
        the initial displacement alone, and the pose prior is off when it is centred on the
        warm-up's end.
        """
        s, x = self.settings, self.x
        if with_deformation:
            delta, u = self.deform(x, self.interp_x)
        else:
            delta, u = torch.zeros_like(x), None
        delta, u = plus(delta, self.base_x), u if u is None else plus(u, self.base_u)
        warped = warp(x, delta, self.s0, self.r0, self.t0)
        world = self.refine(warped)
        # "silhouette": in the joint phase the surface data shape Δ but cannot move the pose,
        # which a rigid motion of the whole liver would otherwise take up for free.
        data_world = self.refine(warped, detach=True) if with_deformation and s.pose_from == "silhouette" else None
        _, r_ref = self.refine.parts()
        if data_world is not None:
            r_ref = r_ref.detach()
        normals_world = self.normals0 @ (r_ref @ self.r0).T
        observed = ([self.depth(i, tv.points, tv.rays) for i, tv in enumerate(self.targets)]
                    if s.calibrates_depth else None)
        views = view_terms(world, self.targets, s, self.spacing, normals_world, observed, data_world)
        total, terms = registration_loss(views, x, delta, self.knn, s.weights, s.symmetric_l3d, s.data_term,
                                         s.robust_mm)
        if s.elastic_weight > 0 and u is not None:
            terms["elastic"] = self.elastic.energy(u) / self.energy_norm
            total = total + s.elastic_weight * terms["elastic"]
        if s.pose_prior_weight > 0 and (with_deformation or s.pose_prior_from == "start"):
            # The start pose is believed to within a few degrees and mm: a rigid motion of the
            # whole liver must be paid for by the data, not be free as it is for the elastic prior.
            w0, d0 = self.pose_anchor
            prior = ((self.refine.omega - w0) ** 2).sum() / math.radians(s.pose_prior_deg) ** 2
            if s.pose_prior_mm > 0:
                prior = prior + ((self.refine.delta - d0) ** 2).sum() / s.pose_prior_mm ** 2
            terms["pose_prior"] = prior
            total = total + s.pose_prior_weight * terms["pose_prior"]
        if s.depth_prior_weight > 0 and s.calibrates_depth:
            terms["depth_prior"] = (self.depth.scales() ** 2).mean() / s.depth_prior_sigma ** 2
            total = total + s.depth_prior_weight * terms["depth_prior"]
        return total, {k: float(v.detach()) for k, v in terms.items()}, delta, views

    def transform(self) -> Similarity:
        """The refined similarity preop -> world."""
        return self.refine.similarity().compose(self.seed_transform)

    @torch.no_grad()
    def vertex_displacement(self) -> torch.Tensor:
        """(V, 3) Δ at the preop vertices, preop frame, mm."""
        d, _ = self.deform(self.vertices, self.interp_v)
        return plus(d, self.base_v)

    @torch.no_grad()
    def warped(self, displacement: torch.Tensor | None = None) -> np.ndarray:
        """(V, 3) the registered vertices, world mm; displacement: :meth:`vertex_displacement`
        when the caller has it already (a field at every vertex of a full-resolution preop
        costs ~0.4 s)."""
        d = self.vertex_displacement() if displacement is None else displacement
        return self.refine(warp(self.vertices, d, self.s0, self.r0, self.t0)).double().numpy()

    def displacement_at(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) Δ at any preop points (N, 3) mm, inside the volume too, preop frame mm.

        "siren": the field at the points, with the module's own rigid-part removal (its
        rigid part comes from the nodes or anchor points, not from the query points).
        "nodes": the node displacements interpolated in the elastic model's tet mesh
        (:func:`v2r.nonrigid.elastic.surface_link`, which extrapolates linearly a little outside it).
        The initial displacement Δ₀ is added as in the loss."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        interp = None
        if self.deform.kind == "nodes":
            from ..nonrigid.elastic import surface_link

            interp = sparse_torch(surface_link(p, self.elastic.nodes, self.elastic.tets)[0])
        with torch.no_grad():
            d, _ = self.deform(torch.as_tensor(p, dtype=torch.float32), interp)
            if self.initial_displacement is not None:
                d = d + torch.as_tensor(np.asarray(self.initial_displacement(p)), dtype=torch.float32)
        return d.double().numpy()
