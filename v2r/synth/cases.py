"""Synthetic cases with ground truth: pose, deformation, ray-cast views, instruments, depth noise.

Everything is drawn from one seeded ``numpy.random.Generator``, so a mesh, a seed
and the settings give the same case every time. Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import trimesh

from ..geometry.camera import Camera, backproject_depth, look_at, pixel_grid
from ..io.case import Case, GroundTruth, View
from ..geometry.mesh import outward_vertex_normals, referenced_vertices, vertex_areas
from ..render.raycast import raycast_mesh, visible_vertices
from .fem import FemSettings, fem_deformation
from .hyperelastic import NeoHookeanSettings, neo_hookean_deformation
from ..geometry.transform import Similarity, rigid_inverse, rotation_from_axis_angle, transform_points, without_rigid_motion

# The real laparoscope of the P2ILF challenge (patient 2, MIT licence; see
# docs/data-sources.md): 1920 x 1080, focal 952.07 px. Its lens distortion
# (k1..k3) is left out: synthetic views are ideal pinhole images.
P2ILF_CAMERA = Camera(1920, 1080, 952.06967601396957, 952.06967601396957,
                      884.47392341747241, 553.68748726315528)

DEFORMATIONS = ("none", "smooth", "fem", "neohookean")
# Default maximum displacement per deformation, mm (SynthSettings.amplitude_mm = None); for
# neohookean, the instruments' deepest indentation (the field is not rescaled to it).
DEFAULT_AMPLITUDE_MM = {"none": (0.0, 0.0), "smooth": (5.0, 20.0), "fem": (5.0, 30.0), "neohookean": (10.0, 40.0)}
# How far the seen fraction may fall from the drawn target before the case says so.
VISIBLE_TOLERANCE = 0.1


@dataclass(frozen=True)
class SynthSettings:
    """How :func:`synthesize` draws a case. Ranges are (low, high), drawn uniformly.

    deform: ``none``, ``smooth`` (RBF pushes and a bending), ``fem`` (linear elasticity
    under instrument and pressure loads, :mod:`v2r.synth.fem`; its loads in ``fem``) or
    ``neohookean`` (finite-strain neo-Hookean under displacement-driven indenters,
    :mod:`v2r.synth.hyperelastic`; its supports in ``neohookean.supports``).
    amplitude_mm: the maximum displacement, mm; for ``neohookean`` the deepest indentation;
    None = the deformation's default (``DEFAULT_AMPLITUDE_MM``: 5-20 smooth, 5-30 fem,
    10-40 neohookean). targets: subsurface targets drawn
    inside the volume and written to ``gt/targets.ply`` / ``gt/targets_deformed.ply``
    (0 = none).
    """

    views: int = 3
    deform: str = "smooth"
    amplitude_mm: tuple[float, float] | None = None
    fem: FemSettings = FemSettings()
    neohookean: NeoHookeanSettings = NeoHookeanSettings()
    visible_fraction: tuple[float, float] = (0.10, 0.40)
    distance_mm: tuple[float, float] = (80.0, 200.0)
    camera: Camera = P2ILF_CAMERA
    width: int = 960
    height: int = 540
    occluders: tuple[int, int] = (0, 2)
    noise: bool = True
    noise_sigma_mm: tuple[float, float] = (0.5, 1.5)
    depth_bias: float = 0.03
    depth_tilt: float = 0.02
    outlier_fraction: tuple[float, float] = (0.01, 0.04)
    view_motion_mm: float = 4.0
    view_motion_deg: float = 3.0
    scale: float = 1.0
    max_points: int = 8000
    write_depth: bool = False
    write_image: bool = True
    write_ignore: bool = True
    targets: int = 64

    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "views": "[1, 100]", "amplitude_mm": "[0, 500]", "visible_fraction": "(0, 1]",
        "distance_mm": "(0, inf)", "width": "[16, 8192]", "height": "[16, 8192]", "occluders": "[0, 10]",
        "noise_sigma_mm": "[0, inf)", "depth_bias": "[0, 1)", "depth_tilt": "[0, 1)",
        "outlier_fraction": "[0, 1)", "view_motion_mm": "[0, inf)", "view_motion_deg": "[0, 180]",
        "scale": "(0, 10]", "max_points": "[1, inf)", "targets": "[0, 10000]"
    }

    def __post_init__(self):
        if self.deform not in DEFORMATIONS:
            raise ValueError(f"unknown deformation {self.deform!r}; choose from {', '.join(DEFORMATIONS)}")
        if self.views < 1:
            raise ValueError("views must be >= 1")

    @property
    def amplitude_range(self) -> tuple[float, float]:
        """(low, high) mm: ``amplitude_mm`` or the deformation's default."""
        return DEFAULT_AMPLITUDE_MM[self.deform] if self.amplitude_mm is None else tuple(self.amplitude_mm)


# ---------------------------------------------------------------- deformation

def interior_targets(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, count: int = 64,
                     margin_fraction: float = 0.05) -> np.ndarray:
    """(count, 3) points inside the closed surface, at least ``margin_fraction`` of the
    bounding-box diagonal (and 5 mm) from it: stand-ins for tumours and vessels, preop mm."""
    from .fem import _inside, _surface_distance

    x = np.asarray(vertices, dtype=np.float64)
    used = x[np.unique(np.asarray(faces))]  # far unreferenced vertices do not widen the box drawn in
    lo, hi = used.min(0), used.max(0)
    margin = max(5.0, margin_fraction * float(np.linalg.norm(hi - lo)))
    found = np.zeros((0, 3))
    for _ in range(20):
        p = rng.uniform(lo, hi, size=(20 * count, 3))
        p = p[_inside(x, faces, p)]
        p = p[_surface_distance(x, faces, p) >= margin]
        found = np.concatenate([found, p])
        if len(found) >= count:
            return found[:count]
    raise ValueError(f"found only {len(found)} points {margin:.1f} mm inside the surface (a thin or open mesh?)")


def smooth_deformation(vertices: np.ndarray, rng: np.random.Generator, amplitude_mm: float,
                       inside: np.ndarray | None = None, used: np.ndarray | None = None):
    """A smooth, organ-scale displacement field at the vertices, (V, 3) mm.

    Gaussian RBF pushes and pulls (σ ≈ 15-30 % of the liver's diagonal) plus a
    low-order bending (a quadratic sag along a random axis). The rigid part is
    removed, so the ground-truth pose is the best rigid fit, and the maximum
    displacement is scaled to ``amplitude_mm``. inside: (T, 3) further points (subsurface
    targets): the same field is evaluated there, and (disp, inside_disp) is returned. used:
    the vertices on some face (None: all), the only ones that size, centre or anchor it.
    """
    x = np.asarray(vertices, dtype=np.float64)
    surface = x if used is None else x[used]
    pts = x if inside is None else np.concatenate([x, np.asarray(inside, dtype=np.float64)])
    c = surface.mean(0)
    diag = float(np.linalg.norm(np.ptp(surface, 0)))
    disp = np.zeros_like(pts)
    for _ in range(int(rng.integers(2, 5))):
        centre = surface[rng.integers(len(surface))]
        sigma = diag * rng.uniform(0.15, 0.30)
        a = rng.normal(size=3)
        a *= rng.uniform(0.5, 1.0) / np.linalg.norm(a)
        w = np.exp(-((pts - centre) ** 2).sum(1) / (2 * sigma**2))
        disp += w[:, None] * a
    e = rng.normal(size=3)
    e /= np.linalg.norm(e)
    b = np.cross(e, rng.normal(size=3))
    b /= np.linalg.norm(b)
    s = (pts - c) @ e / (0.5 * diag)
    disp += rng.uniform(0.3, 0.8) * (s**2)[:, None] * b
    n = len(x)
    d, d_in = without_rigid_motion(x, disp[:n], pts[n:], disp[n:], used)
    k = amplitude_mm / max(np.linalg.norm(d if used is None else d[used], axis=1).max(), 1e-9)
    return d * k if inside is None else (d * k, d_in * k)


# ---------------------------------------------------------------- occluders and noise

@dataclass(frozen=True)
class Instrument:
    """A laparoscopic tool: a bar from ``entry`` (on the image border) to ``tip``, pixels."""

    entry: tuple[float, float]
    tip: tuple[float, float]
    width_px: float


def draw_instruments(instruments: list[Instrument], size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool pixels covered by the tools."""
    import cv2

    img = np.zeros(size, np.uint8)
    for t in instruments:
        p0 = tuple(int(round(v)) for v in t.entry)
        p1 = tuple(int(round(v)) for v in t.tip)
        w = max(1, int(round(t.width_px)))
        cv2.line(img, p0, p1, 255, w, lineType=cv2.LINE_8)
        cv2.circle(img, p1, max(1, w // 2), 255, -1)
    return img > 0


def random_instruments(rng: np.random.Generator, n: int, hit: np.ndarray) -> list[Instrument]:
    """``n`` tools entering from the border with their tips on liver pixels of ``hit``."""
    h, w = hit.shape
    vs, us = np.nonzero(hit)
    tools = []
    for _ in range(n):
        k = rng.integers(len(us)) if len(us) else None
        tip = (float(us[k]), float(vs[k])) if k is not None else (w / 2, h / 2)
        side = rng.integers(4)
        r = rng.uniform(0.1, 0.9)
        entry = [(r * w, -10.0), (w + 10.0, r * h), (r * w, h + 10.0), (-10.0, r * h)][side]
        tools.append(Instrument(entry, tip, rng.uniform(0.04, 0.08) * w))
    return tools


def jitter_instruments(rng: np.random.Generator, tools: list[Instrument], px: float) -> list[Instrument]:
    """The same tools a moment later: tips moved by a few pixels."""
    return [replace(t, tip=(t.tip[0] + rng.normal() * px, t.tip[1] + rng.normal() * px)) for t in tools]


@dataclass(frozen=True)
class DepthNoise:
    """Monocular-style depth error: ``z' = z (scale + tilt_u u' + tilt_v v' + low) + N(0, σ)``,
    with u', v' in [-1, 1] across the image, ``low`` a smooth field, and a fraction of outliers."""

    scale: float = 1.0
    tilt_u: float = 0.0
    tilt_v: float = 0.0
    low_amplitude: float = 0.0
    low_phase: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    sigma_mm: float = 0.0
    outlier_fraction: float = 0.0

    def to_json(self) -> dict:
        return {"scale": self.scale, "tilt_u": self.tilt_u, "tilt_v": self.tilt_v,
                "low_amplitude": self.low_amplitude, "sigma_mm": self.sigma_mm,
                "outlier_fraction": self.outlier_fraction}

    def factor(self, camera: Camera) -> np.ndarray:
        """(H, W) the multiplicative part of the error."""
        uv = pixel_grid(camera)
        u = 2 * uv[..., 0] / max(camera.width - 1, 1) - 1
        v = 2 * uv[..., 1] / max(camera.height - 1, 1) - 1
        a, b, c, d = self.low_phase
        low = np.cos(np.pi * (0.7 * u + a)) * np.cos(np.pi * (0.6 * v + b)) + np.sin(np.pi * (0.5 * (u + v) + c + d))
        return self.scale + self.tilt_u * u + self.tilt_v * v + self.low_amplitude * 0.5 * low

    def apply(self, depth: np.ndarray, camera: Camera, rng: np.random.Generator) -> np.ndarray:
        hit = depth > 0
        out = depth * self.factor(camera) + rng.normal(size=depth.shape) * self.sigma_mm
        bad = hit & (rng.random(depth.shape) < self.outlier_fraction)
        out[bad] = depth[bad] * rng.uniform(0.8, 1.2, size=int(bad.sum()))
        return np.where(hit, np.maximum(out, 1e-3), 0.0)


def random_depth_noise(rng: np.random.Generator, s: SynthSettings) -> DepthNoise:
    if not s.noise:
        return DepthNoise()
    return DepthNoise(
        scale=1.0 + rng.uniform(-s.depth_bias, s.depth_bias),
        tilt_u=rng.uniform(-s.depth_tilt, s.depth_tilt),
        tilt_v=rng.uniform(-s.depth_tilt, s.depth_tilt),
        low_amplitude=rng.uniform(0.0, 0.5 * s.depth_bias),
        low_phase=tuple(float(p) for p in rng.uniform(0, 2, 4)),
        sigma_mm=rng.uniform(*s.noise_sigma_mm),
        outlier_fraction=rng.uniform(*s.outlier_fraction),
    )


# ---------------------------------------------------------------- image

def shade(ray, tool_mask: np.ndarray, vertex_normals: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """A plausible laparoscopic-looking RGB frame: a head-lit liver over tissue, grey tools.

    vertex_normals: (V, 3) in the camera frame, interpolated across each hit triangle.
    """
    h, w = tool_mask.shape
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    bg = np.stack([150 + 30 * np.sin(9 * xx + 3 * yy), 70 + 15 * np.cos(7 * yy), 75 + 10 * np.sin(5 * xx)], -1)
    tri = faces[np.maximum(ray.triangle, 0)]
    b = ray.barycentric
    n = ((1 - b[..., :1] - b[..., 1:]) * vertex_normals[tri[..., 0]]
         + b[..., :1] * vertex_normals[tri[..., 1]] + b[..., 1:] * vertex_normals[tri[..., 2]])
    lam = np.abs(n[..., 2]) / np.maximum(np.linalg.norm(n, axis=-1), 1e-9)
    liver = np.array([140.0, 55.0, 45.0])[None, None] * (0.35 + 0.65 * lam[..., None])
    liver += 90.0 * (lam[..., None] ** 30)  # specular highlight from the head light
    img = np.where(ray.hit[..., None], liver, bg)
    img = np.where(tool_mask[..., None], np.array([170.0, 170.0, 175.0]) * (0.6 + 0.4 * xx[..., None]), img)
    vignette = 1.0 - 0.5 * ((xx - 0.5 * w / max(h, w)) ** 2 + (yy - 0.5 * h / max(h, w)) ** 2)
    return np.clip(img * vignette[..., None], 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- pose

def _first_hit(mesh: trimesh.Trimesh, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    ray = np.concatenate([origin, direction]).astype(np.float32)[None]
    t = float(scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
    return origin + t * direction if np.isfinite(t) else mesh.vertices.mean(0)


def _view_poses(rng: np.random.Generator, s: SynthSettings) -> list[np.ndarray]:
    """world_from_camera of each view relative to view0 (identity): small laparoscope motion."""
    poses = [np.eye(4)]
    for _ in range(1, s.views):
        m = np.eye(4)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        m[:3, :3] = rotation_from_axis_angle(axis * np.deg2rad(rng.uniform(0.3, 1.0) * s.view_motion_deg))
        t = rng.normal(size=3)
        m[:3, 3] = t / np.linalg.norm(t) * rng.uniform(0.3, 1.0) * s.view_motion_mm
        poses.append(m)
    return poses


def seen_fraction(vertices_world, faces, cameras, occluded, areas) -> tuple[float, np.ndarray]:
    """Area fraction of the surface seen by at least one camera outside its occluders."""
    seen = np.zeros(len(vertices_world), bool)
    for cam, occ in zip(cameras, occluded):
        seen |= visible_vertices(vertices_world, faces, cam, None if occ is None else ~occ)
    return float(areas[seen].sum() / areas.sum()), seen


# ---------------------------------------------------------------- the case

def synthesize(mesh: trimesh.Trimesh, seed: int = 0, settings: SynthSettings = SynthSettings(),
               source: str = "") -> Case:
    """Draw a synthetic case with ground truth from a preop mesh (mm)."""
    s = settings
    rng = np.random.default_rng(seed)
    x = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces)
    areas = vertex_areas(mesh)
    amplitude = 0.0
    disp = np.zeros_like(x)
    fem_meta = posterior = None
    # Subsurface targets from their own generator, so the rest of the case does not depend on them.
    targets = interior_targets(x, faces, np.random.default_rng([seed, 7]), s.targets) if s.targets else None
    target_disp = np.zeros_like(targets) if targets is not None else None
    if s.deform == "smooth":
        amplitude = float(rng.uniform(*s.amplitude_range))
        used = referenced_vertices(faces, len(x))
        if targets is None:
            disp = smooth_deformation(x, rng, amplitude, used=used)
        else:
            disp, target_disp = smooth_deformation(x, rng, amplitude, targets, used)
    elif s.deform in ("fem", "neohookean"):
        amplitude = float(rng.uniform(*s.amplitude_range))
        fem = (fem_deformation(x, faces, rng, amplitude, s.fem, targets) if s.deform == "fem" else
               neo_hookean_deformation(x, faces, rng, amplitude, s.neohookean, targets))
        disp, fem_meta, posterior = fem.displacement, fem.meta, fem.posterior
        if targets is not None:
            target_disp = fem.target_displacement
    deformed_local = s.scale * (x + disp)  # the deformed, scaled liver, still in the preop frame
    dm = trimesh.Trimesh(deformed_local, faces, process=False)
    base_cam = s.camera.resized(s.width, s.height)
    view_poses = _view_poses(rng, s)
    n_tools = int(rng.integers(s.occluders[0], s.occluders[1] + 1))
    target = float(rng.uniform(*s.visible_fraction))

    cams = [replace(base_cam, world_from_camera=wp) for wp in view_poses]
    best = None
    for _attempt in range(12):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        p = _first_hit(dm, deformed_local.mean(0) + d * 1e4, -d)
        aim = p + rng.normal(size=3) * 10.0
        up = rng.normal(size=3)

        def pose_at(dist):
            """cam0 (= world) from the preop frame, camera ``dist`` mm off the surface."""
            return rigid_inverse(look_at(p + d * dist, aim, up))

        # Tools hit the liver as seen from the middle of the distance range.
        mid = pose_at(0.5 * sum(s.distance_mm))
        ray0 = raycast_mesh(transform_points(mid, deformed_local), faces, base_cam)
        if not ray0.hit.any():
            continue
        tools = random_instruments(rng, n_tools, ray0.hit)
        tools_per_view = [tools] + [jitter_instruments(rng, tools, 0.01 * s.width) for _ in range(1, s.views)]
        occ = [draw_instruments(t, base_cam.size) for t in tools_per_view]

        def fraction(dist):
            m = pose_at(dist)
            return seen_fraction(transform_points(m, deformed_local), faces, cams, occ, areas)[0]

        lo, hi = s.distance_mm
        f_lo, f_hi = fraction(lo), fraction(hi)
        if f_lo <= target <= f_hi:
            for _ in range(7):
                mid_d = 0.5 * (lo + hi)
                if fraction(mid_d) < target:
                    lo = mid_d
                else:
                    hi = mid_d
            dist = 0.5 * (lo + hi)
        else:
            dist = lo if abs(f_lo - target) < abs(f_hi - target) else hi
        err = abs(fraction(dist) - target)
        if best is None or err < best[0]:
            best = (err, pose_at(dist), tools_per_view, occ, dist)
        if err < 0.02:
            break
    _, cam0_from_local, tools_per_view, occ, dist = best

    # world = R (s (x + disp)) + t: the rigid part of the ground truth.
    gt_tf = Similarity(s.scale, cam0_from_local[:3, :3], cam0_from_local[:3, 3])
    deformed_world = transform_points(cam0_from_local, deformed_local)
    frac, _ = seen_fraction(deformed_world, faces, cams, occ, areas)

    local_normals = outward_vertex_normals(deformed_local, faces)
    views, noises = [], []
    for i, (cam, tool_mask) in enumerate(zip(cams, occ)):
        ray = raycast_mesh(deformed_world, faces, cam)
        mask = ray.hit & ~tool_mask
        noise = random_depth_noise(rng, s)
        depth = noise.apply(np.where(mask, ray.depth, 0.0), cam, rng).astype(np.float32)
        pts = backproject_depth(depth, cam, mask)
        if len(pts) > s.max_points:
            pts = pts[np.sort(rng.choice(len(pts), s.max_points, replace=False))]
        image = None
        if s.write_image:
            normals_cam = local_normals @ (cam.camera_from_world[:3, :3] @ cam0_from_local[:3, :3]).T
            image = shade(ray, tool_mask, normals_cam, faces)
        ignore = tool_mask if s.write_ignore and tool_mask.any() else None
        views.append(View(f"view{i}", cam, mask, pts, depth if s.write_depth else None, image, ignore))
        noises.append(noise.to_json())

    synth_meta = {
        "seed": int(seed), "source_mesh": source, "deform": s.deform, "amplitude_mm": amplitude,
        "scale": s.scale, "camera_distance_mm": float(dist), "visible_fraction": frac,
        "instruments": len(tools_per_view[0]), "depth_noise": noises,
    }
    if fem_meta is not None:
        synth_meta["fem"] = fem_meta
    notes = (f"synthetic v2r case from {source or 'a mesh'}: seed {seed}, deformation {s.deform} "
             f"({amplitude:.1f} mm max), {s.views} views, {frac:.0%} of the surface seen")
    targets_world = None if targets is None else gt_tf.apply(targets + target_disp)
    warnings = ()
    if abs(frac - target) > VISIBLE_TOLERANCE:
        # The camera distances bound what can be seen: say so rather than hand over another case.
        warnings = (f"{frac:.0%} of the surface is seen, not the {target:.0%} asked for (--visible-fraction "
                    f"{s.visible_fraction[0]:g}-{s.visible_fraction[1]:g}): cameras {s.distance_mm[0]:g}-"
                    f"{s.distance_mm[1]:g} mm off the surface cannot see more or less",)
    # an FEM case's liver is held at its posterior: its preop frame says which way that is
    return Case(trimesh.Trimesh(x, faces, process=False), tuple(views),
                GroundTruth(gt_tf, deformed_world, targets, targets_world), notes, None, {"synth": synth_meta}, warnings,
                posterior)
