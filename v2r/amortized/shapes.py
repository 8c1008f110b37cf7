"""New training livers ("patients") from a few real ones: shape augmentation.

Three kinds of new shape, each a mesh with the faces and vertex order of the liver it
starts from, in mm:

- a *morph* (:func:`morph_liver`): anisotropic scaling by factors in ``scale`` (0.85–1.2)
  along three random orthogonal axes about the centre, then a large deformation, either
  smooth (:func:`v2r.synth.cases.smooth_deformation`, ``smooth_mm``) or biomechanical
  (:func:`v2r.synth.fem.fem_deformation`, ``fem_mm``: a linear-elastic response to
  instrument tractions and pressure with the posterior side held);
- an *interpolation* between two livers (:func:`interpolate_livers`): liver A moved a
  fraction t of the way towards liver B's shape. The correspondence is deliberately
  simple: B is aligned to A by a similarity (principal axes, the sign choice with the
  lowest Chamfer distance, then scaled ICP), each vertex of A goes to its closest point on
  B, and that displacement is smoothed over A (Gaussian weights of its neighbours) so that
  the morph is one smooth field rather than a projection that folds concave regions. It is
  not an anatomical correspondence: what it makes is a plausible liver between the two, and
  a morphed patient of it;
- the real liver itself.

Every patient records its *sources*: the real livers it was made from (two for an
interpolation). :func:`check_source_split` proves that no training patient has a source
among the validation or test livers, so validation is on a liver never seen in any form.
Deterministic for the generator given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..errors import InputError
from ..geometry.transform import rotation_from_axis_angle


@dataclass(frozen=True)
class ShapeSettings:
    """How patients are made from the real livers (``[data.shapes]`` of a training config).

    scale: (low, high) factors of the anisotropic scaling (along three random orthogonal
    axes). fem_fraction: share of the morphs that are biomechanical (the rest smooth).
    smooth_mm / fem_mm: (low, high) maximum displacement of a smooth / biomechanical morph.
    interpolations: patients per pair of training livers made by interpolation (each then
    morphed too); interpolation_t: (low, high) fraction of the way from A to B.
    morph_smoothing: σ of the smoothing of the closest-point correspondence, as a fraction
    of A's bounding-box diagonal.
    """

    scale: tuple[float, float] = (0.85, 1.2)
    fem_fraction: float = 0.5
    smooth_mm: tuple[float, float] = (10.0, 35.0)
    fem_mm: tuple[float, float] = (10.0, 30.0)
    interpolations: int = 4
    interpolation_t: tuple[float, float] = (0.25, 0.75)
    morph_smoothing: float = 0.04
    # valid ranges of the fields (v2r.io.settings_check: [ closed, ( open)
    RANGES = {
        "scale": "(0, inf)", "fem_fraction": "[0, 1]", "smooth_mm": "[0, inf)", "fem_mm": "[0, inf)",
        "interpolations": "[0, inf)", "interpolation_t": "[0, 1]", "morph_smoothing": "(0, 1)"
    }

    def __post_init__(self):
        for name in ("scale", "smooth_mm", "fem_mm", "interpolation_t"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: low {lo} is above high {hi}")


def anisotropic_scaling(vertices: np.ndarray, rng: np.random.Generator, scale: tuple[float, float]) -> np.ndarray:
    """(V, 3) mm scaled about the centroid by factors drawn in ``scale`` along three random
    orthogonal axes."""
    v = np.asarray(vertices, dtype=np.float64)
    c = v.mean(0)
    axis = rng.normal(size=3)
    r = rotation_from_axis_angle(axis / np.linalg.norm(axis) * rng.uniform(0, np.pi))
    return (v - c) @ r @ np.diag(rng.uniform(*scale, 3)) @ r.T + c


def morph_liver(mesh: trimesh.Trimesh, rng: np.random.Generator, s: ShapeSettings) -> tuple[trimesh.Trimesh, str]:
    """A new liver: ``mesh`` anisotropically scaled, then deformed smoothly or
    biomechanically (see the module doc). Returns (mesh, "smooth" | "fem")."""
    from ..synth.cases import smooth_deformation
    from ..synth.fem import fem_deformation

    faces = np.asarray(mesh.faces)
    v = anisotropic_scaling(mesh.vertices, rng, s.scale)
    kind = "fem" if rng.random() < s.fem_fraction else "smooth"
    if kind == "fem":
        v = v + fem_deformation(v, faces, rng, float(rng.uniform(*s.fem_mm))).displacement
    else:
        v = v + smooth_deformation(v, rng, float(rng.uniform(*s.smooth_mm)))
    return trimesh.Trimesh(v, faces, process=False), kind


def _closest_on_surface(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    hit = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    return hit["points"].numpy().astype(np.float64)


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.spatial import cKDTree

    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def align_similarity(moving: trimesh.Trimesh, fixed: trimesh.Trimesh, samples: int = 2000,
                     seed: int = 0) -> np.ndarray:
    """4 × 4 similarity taking ``moving`` onto ``fixed``: principal axes (the four proper
    sign choices, the one with the lowest Chamfer distance kept), then scaled
    point-to-point ICP (Open3D) on surface samples. Both meshes in mm."""
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    pm = np.asarray(trimesh.sample.sample_surface_even(moving, samples, seed=seed)[0], np.float64)
    pf = np.asarray(trimesh.sample.sample_surface_even(fixed, samples, seed=seed)[0], np.float64)
    cm, cf = pm.mean(0), pf.mean(0)
    _, _, am = np.linalg.svd(pm - cm, full_matrices=False)
    _, _, af = np.linalg.svd(pf - cf, full_matrices=False)
    k = np.sqrt(((pf - cf) ** 2).sum(1).mean() / ((pm - cm) ** 2).sum(1).mean())
    best = None
    for signs in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
        r = af.T @ np.diag(signs) @ am
        if np.linalg.det(r) < 0:
            r = af.T @ np.diag(signs) @ np.diag([1, 1, -1]) @ am
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = k * r, cf - k * r @ cm
        cost = _chamfer(pm @ m[:3, :3].T + m[:3, 3], pf)
        if best is None or cost < best[0]:
            best = (cost, m)
    src, dst = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    src.points, dst.points = o3d.utility.Vector3dVector(pm), o3d.utility.Vector3dVector(pf)
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True)
    diag = float(np.linalg.norm(np.ptp(pf, 0)))
    res = o3d.pipelines.registration.registration_icp(
        src, dst, 0.1 * diag, best[1], est, o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=60))
    return np.asarray(res.transformation)


def correspondence_morph(a: trimesh.Trimesh, b: trimesh.Trimesh, smoothing: float = 0.04,
                         seed: int = 0) -> tuple[np.ndarray, float]:
    """The displacement (V_a, 3) mm that moves A's vertices onto B's shape, in A's frame and at
    A's size, and B's size relative to A (the similarity's scale). See the module doc."""
    from scipy.spatial import cKDTree

    m = align_similarity(b, a, seed=seed)
    s = float(np.cbrt(np.linalg.det(m[:3, :3])))
    bv = np.asarray(b.vertices, np.float64) @ m[:3, :3].T + m[:3, 3]
    x = np.asarray(a.vertices, np.float64)
    d = _closest_on_surface(trimesh.Trimesh(bv, b.faces, process=False), x) - x
    sigma = smoothing * float(np.linalg.norm(np.ptp(x, 0)))
    tree = cKDTree(x)
    for _ in range(2):
        nbr = tree.query_ball_point(x, 2.5 * sigma)
        out = np.empty_like(d)
        for i, idx in enumerate(nbr):
            w = np.exp(-((x[idx] - x[i]) ** 2).sum(1) / (2 * sigma**2))
            out[i] = (w[:, None] * d[idx]).sum(0) / w.sum()
        d = out
    return d, 1.0 / s


def interpolate_livers(a: trimesh.Trimesh, b: trimesh.Trimesh, t: float, smoothing: float = 0.04,
                       seed: int = 0) -> trimesh.Trimesh:
    """Liver A moved a fraction ``t`` in [0, 1] of the way to liver B's shape (its size too,
    geometrically: A's centroid fixed). A's faces and vertex order; mm."""
    return blend(a, *correspondence_morph(a, b, smoothing, seed), t)


def blend(a: trimesh.Trimesh, d: np.ndarray, size: float, t: float) -> trimesh.Trimesh:
    """A's vertices moved by ``t · d`` and scaled by ``size ** t`` about A's centroid (the
    interpolant of :func:`correspondence_morph`'s output)."""
    x = np.asarray(a.vertices, np.float64)
    c = x.mean(0)
    return trimesh.Trimesh((x + t * d - c) * size**t + c, np.asarray(a.faces), process=False)


@dataclass(frozen=True, eq=False)
class ShapePatient:
    """A generated liver: name, mesh (mm), sources (the real livers it was made from), and
    how it was made ("real", "smooth", "fem", "interpolation+smooth", …)."""

    name: str
    mesh: trimesh.Trimesh
    sources: tuple[str, ...]
    kind: str


def generate_patients(livers: list[tuple[str, trimesh.Trimesh]], count: int, s: ShapeSettings,
                      rng: np.random.Generator, interpolate: bool = True) -> list[ShapePatient]:
    """``count`` patients per liver (the liver itself first, then morphs of it) and, when
    ``interpolate``, ``s.interpolations`` morphed interpolations per pair of livers (their
    sources: both). Livers are (name, mesh in mm)."""
    out = []
    for name, mesh in livers:
        out.append(ShapePatient(f"{name}-00", mesh, (name,), "real"))
        for k in range(1, count):
            m, kind = morph_liver(mesh, rng, s)
            out.append(ShapePatient(f"{name}-{k:02d}", m, (name,), kind))
    if interpolate:
        for i in range(len(livers)):
            for j in range(i + 1, len(livers)):
                (na, a), (nb, b) = livers[i], livers[j]
                d, size = correspondence_morph(a, b, s.morph_smoothing)
                for k in range(s.interpolations):
                    mid = blend(a, d, size, float(rng.uniform(*s.interpolation_t)))
                    m, kind = morph_liver(mid, rng, s)
                    out.append(ShapePatient(f"{na}+{nb}-{k:02d}", m, (na, nb), "interpolation+" + kind))
    return out


def check_source_split(train: list, held_out_sources: set[str]) -> None:
    """InputError if a training patient (anything with ``name`` and ``sources``) was made
    from a validation or test liver, in any form."""
    for p in train:
        leaked = set(p.sources) & set(held_out_sources)
        if leaked:
            raise InputError(None, f"training patient {p.name!r} is made from held-out liver {sorted(leaked)[0]!r}")
