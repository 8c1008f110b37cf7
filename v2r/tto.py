"""Test-time optimisation (TTO): the deformation fitted to one case.

Starting at the rigid seed, a bounded rigid refinement (rotation, translation, log-scale),
optional per-view depth corrections and the deformation Δ are optimised against the
visibility-aware losses, views rendered at a low working resolution:

1. rigid warm-up: deformation and its regularisers frozen, the data terms move the pose
   (and the depth corrections);
2. joint: everything, AdamW with a cosine schedule, gradient clipping (SIREN with
   ω₀ = 30 can diverge without it), early stopping on a loss plateau.

The paper's configuration is one point of :class:`TTOSettings` (``pipelines/vis2reg-paper.toml``).
Beyond it, measured on realistic partial views (``docs/tto.md``):

- ``deformation = "nodes"``: Δ is the displacement of the nodes of a coarse linear-elastic
  model of the preop liver (:mod:`v2r.elastic`), interpolated to the surface, penalised
  by its elastic energy, so the unseen liver follows the seen part physically;
- ``data_term = "plane"``: observation → model distances along the model's normals with
  a robust kernel (``robust_mm``), free of the point-to-point Chamfer's floor at the
  vertex spacing, which drags vertices tangentially;
- ``depth_scale`` / ``depth_tilt``: each view's cloud gets a bounded scale (relative to the others:
  the liver's scale carries the common part) and optionally a tilt, so biased monocular
  depth stops pulling the surface;
- ``silhouette = "robust"``: pixels that may hide the liver (``ignore.png``, or without it
  the holes and notches that a morphological closing fills) are left out of Lsil.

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

DEFORMATIONS = ("siren", "nodes")
DATA_TERMS = ("point", "plane")
DEPTH_SCALES = ("none", "relative", "absolute")
SILHOUETTES = ("full", "robust")


@dataclass(frozen=True)
class TTOSettings:
    """The per-case optimisation (pipeline section ``[tto]``).

    Deformation. deformation: "siren" (the paper's field Δ(x) = SIREN(PE(x))) or "nodes"
    (free displacements of the elastic model's nodes). elastic_weight: λ of the elastic
    energy, normalised as ``E(u) / (Young's modulus · volume)``, i.e. a mean ½ strain²
    (0 = off; with "siren" the field is evaluated at the nodes). elastic_vertices: surfaces
    with more vertices are decimated to about this many before tetrahedralisation (fewer
    nodes, faster). young_kpa, poisson: the material (only ν shapes the prior; E cancels
    in the normalisation). anchor_rigid: subtract the
    deformation's best-fitting rigid motion, so the refinement alone carries the pose
    (elasticity is blind to rigid motion and would let it drift).

    Data. data_term: "point" (the paper's squared point-to-point CD→) or "plane" (squared
    point-to-plane distance to the nearest model point's normal). robust_mm: Geman-McClure
    scale of the data residuals, mm (0 = plain squares). depth_scale: "none"; "relative"
    (a per-view depth scale, mean-free across the views, the liver's similarity scale
    carrying the common part); "absolute" (the preop liver is metric, so its scale is
    pinned at 1, the seed's scale dropped about the posed centroid, and each view's depth
    gets its own scale, starting at 1). depth_tilt: a per-view tilt of the depth across the
    image too. depth_scale_bound / depth_tilt_bound bound them (fractions of the depth).
    outlier_removal: statistical outlier removal on each Q_v first (the paper denoises Q).

    Silhouette. silhouette: "full" (every pixel, or the case's ignore mask) or "robust"
    (also, without an ignore mask, leave out the holes and notches of the mask that a
    closing with a disk of ``closing_fraction`` of the image width fills).
    silhouette_dilation: the splat silhouette's 0.5 contour lies ~0.7 splat radii outside
    the outermost points, so the mask is dilated by this many splat radii before it is
    compared (0 = the paper; without it Lsil shrinks the liver, by ~12 % of the area for a
    small silhouette).

    Rendering. max_points: preop points rendered and fitted (all vertices if the mesh has
    no more). resolution: the longer side of the working images, pixels. points_per_pixel:
    K. splat_scale: splat radius in units of the projected point spacing. obs_points:
    observed points kept per view. gate / symmetric_l3d: the paper's ablations.

    Schedule. warmup_iters, iters; lr_field (SIREN) or lr_nodes (mm per step); rigid
    refinement lr_rotation (rad), lr_translation (mm), lr_scale (log) and lr_depth;
    max_scale_change bounds the scale to exp(±·) of the seed's; grad_clip (field
    parameters); patience / min_improvement: early stopping on the smoothed loss;
    max_displacement_mm: |Δ| beyond this counts as divergence. knn: neighbours of the
    kNN regularisers. weights: the paper's six λ.
    """

    deformation: str = "siren"
    elastic_weight: float = 0.0
    elastic_vertices: int = 5000
    young_kpa: float = 4.0
    poisson: float = 0.45
    anchor_rigid: bool = False
    data_term: str = "point"
    robust_mm: float = 0.0
    depth_scale: str = "none"
    depth_tilt: bool = False
    depth_scale_bound: float = 0.1
    depth_tilt_bound: float = 0.05
    outlier_removal: bool = False
    silhouette: str = "full"
    closing_fraction: float = 0.1
    silhouette_dilation: float = 0.0
    max_points: int = 6000
    resolution: int = 160
    points_per_pixel: int = 16
    splat_scale: float = 1.0
    obs_points: int = 3000
    gate: bool = True
    symmetric_l3d: bool = False
    warmup_iters: int = 30
    iters: int = 170
    lr_field: float = 1e-4
    lr_nodes: float = 0.3
    lr_rotation: float = 2e-3
    lr_translation: float = 0.3
    lr_scale: float = 1e-3
    lr_depth: float = 2e-2
    weight_decay: float = 0.0
    max_scale_change: float = 0.1
    grad_clip: float = 1.0
    patience: int = 25
    min_improvement: float = 2e-3
    max_displacement_mm: float = 60.0
    knn: int = 8
    weights: LossWeights = field(default_factory=LossWeights)
    field: FieldSettings = field(default_factory=FieldSettings)

    def __post_init__(self):
        for name, value, valid in (("deformation", self.deformation, DEFORMATIONS),
                                   ("data_term", self.data_term, DATA_TERMS),
                                   ("depth_scale", self.depth_scale, DEPTH_SCALES),
                                   ("silhouette", self.silhouette, SILHOUETTES)):
            if value not in valid:
                raise ValueError(f"{name} {value!r} is not one of {', '.join(valid)}")


# ---------------------------------------------------------------- small torch geometry

def axis_angle_to_matrix(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (3,) rotation vector, radians -> (3, 3); smooth at 0."""
    z = torch.zeros((), dtype=omega.dtype)
    k = torch.stack([torch.stack([z, -omega[2], omega[1]]),
                     torch.stack([omega[2], z, -omega[0]]),
                     torch.stack([-omega[1], omega[0], z])])
    theta2 = (omega * omega).sum()
    # sin θ / θ and (1 − cos θ) / θ² by their Taylor series near 0 keep the gradient finite.
    small = theta2 < 1e-8
    safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(safe)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / safe)
    return torch.eye(3, dtype=omega.dtype) + a * k + b * (k @ k)


def to_camera(points_world: torch.Tensor, camera_from_world: torch.Tensor) -> torch.Tensor:
    """(N, 3) world -> (N, 3) camera frame, mm."""
    return points_world @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]


# ---------------------------------------------------------------- what is fitted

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


def robust_valid(mask: np.ndarray, closing_fraction: float) -> np.ndarray:
    """(H, W) bool: pixels whose silhouette is trusted when no ignore mask is given.

    Outside the mask, the pixels that a closing with a disk of ``closing_fraction`` of the
    image width adds (holes and narrow notches, where an instrument may hide the liver)
    are not trusted; everything else is. The mask's own pixels always count, so missing
    coverage inside the mask is penalised fully.
    """
    import cv2

    m = np.asarray(mask, np.uint8)
    d = max(3, int(round(closing_fraction * m.shape[1])) | 1)
    closed = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d)))
    return ~((closed > 0) & (m == 0))


def dilate_mask(mask: np.ndarray, radius_px: float) -> np.ndarray:
    """(H, W) bool: ``mask`` grown by ``radius_px`` pixels (Euclidean distance transform)."""
    import cv2

    if radius_px <= 0:
        return np.asarray(mask, bool)
    outside = cv2.distanceTransform((~np.asarray(mask, bool)).astype(np.uint8), cv2.DIST_L2, 5)
    return outside <= radius_px


def prepare_views(case, settings: TTOSettings, rng: np.random.Generator,
                  splat_radius_mm: float = 0.0, seed_points_world: np.ndarray | None = None) -> list[ViewTarget]:
    """The case's views at the working resolution, clouds denoised and subsampled.

    splat_radius_mm, seed_points_world: with ``silhouette_dilation``, the expected splat
    radius (mm) and the seed-posed model points (N, 3) world, which give its size in pixels.
    """
    out = []
    for v in case.views:
        cam = v.camera.scaled_to(settings.resolution)
        full_mask = v.mask
        if settings.silhouette_dilation > 0 and seed_points_world is not None:
            z = np.median((seed_points_world @ v.camera.camera_from_world[:3, :3].T + v.camera.camera_from_world[:3, 3])[:, 2])
            r_full = splat_radius_mm * max(v.camera.fx, v.camera.fy) / max(z, 1e-6)
            full_mask = dilate_mask(v.mask, settings.silhouette_dilation * r_full)
        mask = torch.from_numpy(downsample_mask(full_mask, cam.size))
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
            from .rigid.features import statistical_inliers

            q = q[statistical_inliers(q)]
        if len(q) > settings.obs_points:
            q = q[np.sort(rng.choice(len(q), settings.obs_points, replace=False))]
        qt = torch.as_tensor(q, dtype=torch.float32)
        out.append(ViewTarget(cam, torch.as_tensor(cam.camera_from_world, dtype=torch.float32), mask, valid,
                              qt, qt[:, :2] / qt[:, 2:3]))
    return out


def surface_samples(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int):
    """:func:`even_surface_samples` through the patient cache (:mod:`v2r.cache`)."""
    from .cache import fetch

    v, f = np.asarray(vertices), np.asarray(faces)
    return fetch(SURFACE_SAMPLES, (v, f, int(count), int(seed)), lambda: even_surface_samples(v, f, count, seed))


def even_surface_samples(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int):
    """An even sampling of the preop surface, the points the losses see.

    Returns (points (N, 3) mm, B): B is the (N, V) sparse barycentric matrix with
    ``points = B @ vertices``, so a displacement known at the vertices is known at the
    samples. Even (Poisson-disk-like) samples rather than the vertices: the splat radius
    follows the mean spacing, so a clumpy or coarse vertex set renders a silhouette too
    large (28 % too large for a 1170-vertex liver) and the silhouette term then shrinks
    and shifts the liver.
    """
    import scipy.sparse as sp
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pts, fidx = trimesh.sample.sample_surface_even(mesh, count, seed=seed)
    tri = np.asarray(faces)[fidx]
    bary = trimesh.triangles.points_to_barycentric(np.asarray(vertices)[tri], pts)
    bary = np.clip(bary, 0.0, 1.0)
    bary /= bary.sum(1, keepdims=True)
    n = len(pts)
    b = sp.csr_matrix((bary.ravel(), (np.repeat(np.arange(n), 3), tri.ravel())), shape=(n, len(vertices)))
    return np.asarray(b @ vertices), b


def _samples_kind():
    from .cache import Kind, sparse_from_arrays, sparse_to_arrays

    return Kind("surface-samples", 1, lambda it: {"points": it[0], **sparse_to_arrays("bary", it[1])},
                lambda d: (d["points"], sparse_from_arrays("bary", d)))


SURFACE_SAMPLES = _samples_kind()


def elastic_settings(s: TTOSettings):
    """The :class:`v2r.elastic.ElasticSettings` of the TTO's elastic model."""
    from .elastic import ElasticSettings

    return ElasticSettings(young_kpa=s.young_kpa, poisson=s.poisson, max_surface_vertices=s.elastic_vertices,
                           coarse_vertices=s.elastic_vertices)


def sample_normals(vertices: np.ndarray, faces: np.ndarray, bary) -> torch.Tensor:
    """(N, 3) float32 unit outward normals at the samples of :func:`surface_samples`
    (``bary`` its (N, V) barycentric matrix), preop frame."""
    from .mesh import outward_vertex_normals

    n = np.asarray(bary @ outward_vertex_normals(vertices, faces))
    return torch.as_tensor(n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12), dtype=torch.float32)


def view_terms(world: torch.Tensor, targets: list[ViewTarget], s: TTOSettings, spacing: float,
               normals_world: torch.Tensor | None = None, observed: list | None = None) -> list[ViewTerms]:
    """Render the warped model points (N, 3) world mm into every view: the loss inputs.

    spacing: the points' spacing in world mm (sets the splat radius). normals_world: (N, 3)
    their unit normals, world frame (needed by ``data_term = "plane"``). observed: per view
    the (M, 3) observed cloud to use instead of ``targets[i].points`` (depth-corrected).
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
        views.append(ViewTerms(pc, obs, vis, sil, tv.mask, tv.valid, normals))
    return views


def sparse_torch(m, dtype=torch.float32) -> torch.Tensor:
    """A scipy sparse matrix as a torch sparse COO tensor."""
    c = m.tocoo()
    idx = torch.from_numpy(np.vstack([c.row, c.col]).astype(np.int64))
    return torch.sparse_coo_tensor(idx, torch.as_tensor(c.data, dtype=dtype), c.shape).coalesce()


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


class DepthCalibration(torch.nn.Module):
    """Per-view bounded depth corrections: ``q' = q · k_v (1 + a_v + b_v x/z + c_v y/z)``.

    k_v: a fixed base factor (1 unless given).
    a_v = A tanh(α_v), made mean-free over the views in the "relative" mode (a free common
    scale would duplicate the liver's). b_v, c_v = B tanh(·) with ``tilt``. A, B are
    fractions of the depth.
    """

    def __init__(self, n_views: int, mode: str, base: float, scale_bound: float, tilt_bound: float, tilt: bool):
        super().__init__()
        self.mode, self.base = mode, float(base)
        self.alpha = torch.nn.Parameter(torch.zeros(n_views))
        self.tilts = torch.nn.Parameter(torch.zeros(n_views, 2)) if tilt else None
        self.scale_bound, self.tilt_bound = scale_bound, tilt_bound

    def scales(self) -> torch.Tensor:
        if self.mode == "none":
            return torch.zeros_like(self.alpha)
        a = self.scale_bound * torch.tanh(self.alpha)
        return a - a.mean() if self.mode == "relative" else a

    def tilt(self) -> torch.Tensor:
        if self.tilts is None:
            return torch.zeros(len(self.alpha), 2)
        return self.tilt_bound * torch.tanh(self.tilts)

    def forward(self, v: int, points: torch.Tensor, rays: torch.Tensor) -> torch.Tensor:
        f = self.base * (1.0 + self.scales()[v] + (rays * self.tilt()[v]).sum(-1))
        return points * f[:, None]

    def to_json(self) -> list[dict]:
        with torch.no_grad():
            a, t = self.scales(), self.tilt()
            return [{"scale": float(self.base * (1.0 + a[i])), "tilt_x": float(t[i, 0]), "tilt_y": float(t[i, 1])}
                    for i in range(len(a))]


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(V, 3) unit area-weighted vertex normals of a mesh; faces (F, 3) consistently wound."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    fn = torch.linalg.cross(b - a, c - a)
    n = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), fn.repeat_interleave(3, 0))
    return n / n.norm(dim=1, keepdim=True).clamp(min=1e-12)


# ---------------------------------------------------------------- the fit

@dataclass(frozen=True, eq=False)
class TTOResult:
    """transform: refined similarity preop -> world. warped: (V, 3) world, mm.
    displacement: (V, 3) Δ at the vertices, preop frame, mm. curve: per-iteration loss
    terms. splat_dice: per-view Dice of the final splat silhouette at the working
    resolution. depth_corrections: per view {scale, tilt_x, tilt_y}. stopped: why the
    loop ended. diverged: True when a NaN or an exploding Δ stopped it."""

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


class Deformation(torch.nn.Module):
    """Δ at a set of preop points (the surface samples, or the vertices at the end), mm,
    and the node displacement the elastic energy sees.

    "siren": Δ = DisplacementField(x) (and at the nodes for the energy).
    "nodes": Δ = P u with u (n, 3) free node displacements of the elastic model, P the
    interpolation from the nodes to the points (sparse).
    With ``anchor`` the best-fitting rigid motion (over the nodes, volume-weighted, or over
    the points when there is no elastic model) is removed.
    """

    def __init__(self, kind: str, vertices: np.ndarray, settings: TTOSettings, elastic, seed: int):
        super().__init__()
        self.kind, self.anchor, self.elastic = kind, settings.anchor_rigid, elastic
        if kind == "nodes":
            self.u = torch.nn.Parameter(torch.zeros(elastic.n_nodes, 3))
        else:
            self.field = DisplacementField.for_points(vertices, settings.field, seed)
        if elastic is not None:
            self.register_buffer("nodes", torch.as_tensor(elastic.nodes, dtype=torch.float32))
            self.register_buffer("node_weights", torch.as_tensor(elastic.node_volumes, dtype=torch.float32))

    def forward(self, points: torch.Tensor, interp: torch.Tensor | None = None):
        """points: (N, 3) preop mm; interp: (N, n) sparse node -> point interpolation ("nodes").
        Returns (Δ (N, 3) mm, u (n, 3) at the nodes or None)."""
        if self.kind == "nodes":
            u = self.u
            if self.anchor:
                u = remove_rigid_part(u, self.nodes, *rigid_part(u, self.nodes, self.node_weights))
            return torch.sparse.mm(interp, u), u
        d = self.field(points)
        u = self.field(self.nodes) if self.elastic is not None else None
        if self.anchor:
            if u is not None:
                rp = rigid_part(u, self.nodes, self.node_weights)
                u = remove_rigid_part(u, self.nodes, *rp)
            else:
                rp = rigid_part(self.field(self.anchor_points), self.anchor_points)
            d = remove_rigid_part(d, points, *rp)
        return d, u


def fit_tto(case, seed_transform: Similarity, settings: TTOSettings = TTOSettings(), seed: int = 0,
            progress=None, initial_displacement=None) -> TTOResult:
    """Fit the rigid refinement, depth corrections and Δ to ``case`` from ``seed_transform``.

    seed_transform: preop -> world similarity (the rigid seed). progress(iteration,
    total, loss) is called every iteration when given.
    initial_displacement: None, or a function (N, 3) preop points, mm -> (N, 3) Δ₀ in mm
    (e.g. the amortized network's field): the fit starts from Δ = Δ₀ (the rigid warm-up
    included) and its deformation learns Δ − Δ₀; the losses and the elastic energy see
    the whole Δ, the rigid anchoring only the learned part.
    """
    t_start = time.perf_counter()
    s = settings
    torch.manual_seed(seed)  # nothing random should depend on it, but keep any stray op seeded
    rng = np.random.default_rng(seed)
    verts_np = np.asarray(case.preop.vertices, dtype=np.float64)
    faces_np = np.asarray(case.preop.faces)
    x_np, bary = surface_samples(verts_np, faces_np, s.max_points, seed)
    x = torch.as_tensor(x_np, dtype=torch.float32)
    verts = torch.as_tensor(verts_np, dtype=torch.float32)
    spacing = point_spacing(x_np) * seed_transform.scale
    targets = prepare_views(case, s, rng, spacing * s.splat_scale, seed_transform.apply(x_np))
    knn = knn_graph(x_np, s.knn)

    elastic = None
    if s.deformation == "nodes" or s.elastic_weight > 0:
        from .elastic import elastic_model

        elastic = elastic_model(verts_np, faces_np, elastic_settings(s))
        energy_norm = float(elastic.settings.young_kpa * elastic.node_volumes.sum())
    deform = Deformation(s.deformation, verts_np, s, elastic, seed)
    deform.anchor_points = x
    base_x = base_v = base_u = None
    if initial_displacement is not None:
        def base(p): return torch.as_tensor(np.asarray(initial_displacement(p)), dtype=torch.float32)

        base_x, base_v = base(x_np), base(verts_np)
        base_u = base(np.asarray(elastic.nodes, dtype=np.float64)) if elastic is not None else None
    interp_x = interp_v = None
    if s.deformation == "nodes":
        interp_x = sparse_torch(bary @ elastic.interp)
        interp_v = sparse_torch(elastic.interp)
    # Model normals for the point-to-plane term: the preop's outward normals, carried by the
    # current rotation (the deformation's effect on normals is second order).
    normals0 = sample_normals(verts_np, faces_np, bary)

    depth_base = 1.0
    if s.depth_scale == "absolute":
        # The preop liver is metric: its scale is 1, and the seed's scale (which soaks up
        # depth bias and deformation alike) is dropped, keeping the posed centroid in place;
        # the views' depth scales start at 1 (the depth is metric in expectation).
        c = x_np.mean(0)
        seed_transform = Similarity(1.0, seed_transform.rotation,
                                    seed_transform.apply(c[None])[0] - seed_transform.rotation @ c)
    s0 = torch.tensor(seed_transform.scale, dtype=torch.float32)
    r0 = torch.as_tensor(seed_transform.rotation, dtype=torch.float32)
    t0 = torch.as_tensor(seed_transform.translation, dtype=torch.float32)
    refine = RigidRefinement(seed_transform.apply(x_np).mean(0),
                             0.0 if s.depth_scale == "absolute" else s.max_scale_change)
    depth_cal = DepthCalibration(len(targets), s.depth_scale, depth_base, s.depth_scale_bound, s.depth_tilt_bound,
                                 s.depth_tilt)
    calibrate = s.depth_scale != "none" or s.depth_tilt

    def forward(with_deformation: bool):
        if with_deformation:
            delta, u = deform(x, interp_x)
        else:
            delta, u = torch.zeros_like(x), None
        delta, u = _plus(delta, base_x), u if u is None else _plus(u, base_u)
        world = refine(warp(x, delta, s0, r0, t0))
        _, r_ref = refine.parts()
        normals_world = normals0 @ (r_ref @ r0).T
        observed = [depth_cal(i, tv.points, tv.rays) for i, tv in enumerate(targets)] if calibrate else None
        views = view_terms(world, targets, s, spacing, normals_world, observed)
        total, terms = registration_loss(views, x, delta, knn, s.weights, s.symmetric_l3d, s.data_term, s.robust_mm)
        if s.elastic_weight > 0 and u is not None:
            terms["elastic"] = elastic.energy(u) / energy_norm
            total = total + s.elastic_weight * terms["elastic"]
        return total, {k: float(v.detach()) for k, v in terms.items()}, delta, views

    rigid_params = [{"params": [refine.omega], "lr": s.lr_rotation},
                    {"params": [refine.delta], "lr": s.lr_translation},
                    {"params": [refine.sigma], "lr": s.lr_scale},
                    {"params": [depth_cal.alpha] + ([depth_cal.tilts] if depth_cal.tilts is not None else []),
                     "lr": s.lr_depth if calibrate else 0.0}]
    curve: list[dict] = []
    stopped, diverged = "finished", False
    n_total = s.warmup_iters + s.iters

    # 1. rigid warm-up (and depth corrections)
    opt = torch.optim.Adam(rigid_params)
    for it in range(s.warmup_iters):
        total, terms, _, _ = forward(False)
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
    lr = s.lr_nodes if s.deformation == "nodes" else s.lr_field
    groups = [{"params": list(deform.parameters()), "lr": lr, "weight_decay": s.weight_decay}] + \
        [dict(g, weight_decay=0.0) for g in rigid_params]
    opt = torch.optim.AdamW(groups)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(s.iters, 1))
    modules = (deform, refine, depth_cal)
    best = (math.inf, _snapshot(*modules), -1)
    smooth, best_smooth, since = None, math.inf, 0
    for it in range(s.iters if not diverged else 0):
        total, terms, delta, _ = forward(True)
        dmax = float(delta.detach().norm(dim=1).max())
        if not torch.isfinite(total) or dmax > s.max_displacement_mm:
            stopped = (f"diverged at iteration {s.warmup_iters + it}: "
                       + ("non-finite loss" if not torch.isfinite(total)
                          else f"|Δ| = {dmax:.1f} mm > {s.max_displacement_mm:g} mm") + "; kept the best iterate")
            diverged = True
            break
        value = float(total.detach())
        if value < best[0]:
            best = (value, _snapshot(*modules), it)
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(list(deform.parameters()), s.grad_clip)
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
        _restore(modules, best[1])

    with torch.no_grad():
        from .metrics import dice

        _, _, _, views = forward(True)
        splat_dice = [dice(v.silhouette.numpy() >= 0.5, v.mask.numpy() >= 0.5,
                           None if v.valid is None else v.valid.numpy() >= 0.5) for v in views]
        d_all, _ = deform(verts, interp_v)
        d_all = _plus(d_all, base_v)
        warped = refine(warp(verts, d_all, s0, r0, t0)).double().numpy()
    transform = refine.similarity().compose(seed_transform)
    return TTOResult(transform, warped, d_all.double().numpy(), curve, len(curve), stopped, diverged,
                     splat_dice, depth_cal.to_json(), time.perf_counter() - t_start)


def _plus(a: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    """a + b, or a when b is None (an optional initial displacement)."""
    return a if b is None else a + b


def _snapshot(*modules):
    return [{k: v.detach().clone() for k, v in m.state_dict().items()} for m in modules]


def _restore(modules, snap):
    for m, st in zip(modules, snap):
        m.load_state_dict(st)
