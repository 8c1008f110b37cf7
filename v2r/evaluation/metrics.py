"""Registration metrics. Lengths in mm, angles in degrees.

Every figure carries its exact definition in its name (``result.json`` keys):

- ``dice``: silhouette Dice of the *ray-cast* mesh against the mask, ignored pixels skipped.
- ``chamfer_obs_to_surface_mm``: mean over all observed points (every view, world frame)
  of the distance to the registered mesh *surface* (one-way, mm);
  ``l3d_obs_to_surface_mm2``: the same with squared distances (the paper's L3D form, mm²).
- ``chamfer_sym_visible_mm``: per view, the symmetric Chamfer between Q_v and the visible
  domain V_v of the registered mesh (its ray-cast depth inside the mask, back-projected),
  as the mean of the two one-way mean distances (mm), averaged over views;
  ``chamfer_sym_visible_sq_sum_mm2``: the sum of the two one-way mean *squared* distances
  (PyTorch3D's ``chamfer_distance`` convention, mm²), averaged over views.
- ``rre_deg`` = arccos((tr(R_gtᵀ R) − 1) / 2), ``rte_mm`` = ‖t − t_gt‖ (as GeoTransformer).
  ``rte_mm`` is the error at the preop frame's *origin*, which may lie far from the liver
  (SOFA's liver2 sits 1.4 m from it, where 0.1° of rotation error is 2.5 mm), so
  ``rte_centre_mm`` = ‖T(c) − T_gt(c)‖ at the preop bounding-box centre c is reported too.
- ``tre_*``: per-vertex distance between the registered and the true deformed liver.
- ``target_tre_*``: distance between predicted and true positions of subsurface targets
  (:func:`target_tre`).
- ``tre_at_true_pose_mean_mm``, ``target_tre_at_true_pose_mean_mm``: the same means with the
  result's deformation carried by the true pose instead of its own (:func:`at_true_pose`): the
  error of the deformation alone.
"""

from __future__ import annotations

import hashlib
from typing import NamedTuple, Optional

import numpy as np
from scipy.spatial import cKDTree

from ..geometry.camera import Camera
from ..render.raycast import raycast_mesh, visible_vertices
from ..runtime.threads import workers
from ..geometry.transform import Similarity, rotation_angle_deg


def dice(pred: np.ndarray, target: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Dice of two (H, W) bool masks over the ``valid`` pixels (all if None). Two empty masks
    give 1; NaN when no pixel is valid (nothing is known, so nothing agrees or disagrees)."""
    pred = np.asarray(pred, bool)
    target = np.asarray(target, bool)
    if valid is not None:
        if not np.any(valid):
            return float("nan")
        pred = pred & valid
        target = target & valid
    denom = pred.sum() + target.sum()
    return 1.0 if denom == 0 else float(2.0 * (pred & target).sum() / denom)


def mean_known(values) -> float:
    """Mean of the finite values (the views whose Dice is known); NaN when there is none."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else float("nan")


def silhouette(vertices: np.ndarray, faces: np.ndarray, camera: Camera) -> np.ndarray:
    """(H, W) bool: pixels whose ray hits the mesh. vertices: (V, 3) world frame, mm."""
    return raycast_mesh(vertices, faces, camera).hit


def mesh_dice(vertices: np.ndarray, faces: np.ndarray, view) -> float:
    """Dice of the ray-cast silhouette of a world-frame mesh against ``view.mask``,
    skipping ``view.ignore`` pixels."""
    return dice(silhouette(vertices, faces, view.camera), view.mask, view.valid)


def nearest_distances(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(N,) distance from each of src (N, 3) to its nearest point of dst (M, 3), mm."""
    return cKDTree(np.asarray(dst, dtype=np.float64)).query(np.asarray(src, dtype=np.float64), workers=workers())[0]


def chamfer(a: np.ndarray, b: np.ndarray) -> dict[str, float]:
    """Chamfer figures between point sets a (N, 3) and b (M, 3), mm / mm².

    ``a_to_b_mm``: mean nearest distance from a to b; ``a_to_b_mm2``: mean squared;
    ``sym_mm``: mean of the two one-way means; ``sym_sq_sum_mm2``: sum of the two
    one-way mean squared distances (PyTorch3D's convention).
    """
    ab = nearest_distances(a, b)
    ba = nearest_distances(b, a)
    return {
        "a_to_b_mm": float(ab.mean()), "a_to_b_mm2": float((ab**2).mean()),
        "sym_mm": float(0.5 * (ab.mean() + ba.mean())),
        "sym_sq_sum_mm2": float((ab**2).mean() + (ba**2).mean()),
    }


def surface_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) unsigned distance from points (N, 3) to a triangle mesh's surface, mm."""
    from ..runtime.open3d_light import open3d_module
    o3d = open3d_module()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
    q = o3d.core.Tensor(np.asarray(points, dtype=np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def visible_points(vertices: np.ndarray, faces: np.ndarray, view, cap: int = 5000,
                   ray=None) -> np.ndarray:
    """The visible domain of a world-frame mesh in ``view``: its ray-cast depth at the
    mask's pixels, back-projected; (≤ cap, 3) in the view's camera frame, mm.
    Subsampled with a fixed stride so the result is deterministic. ray: this mesh's
    :func:`raycast_mesh` in the view, when already cast."""
    from ..geometry.camera import backproject_depth

    ray = raycast_mesh(vertices, faces, view.camera) if ray is None else ray
    pts = backproject_depth(ray.depth, view.camera, ray.hit & view.mask)
    if len(pts) > cap:
        pts = pts[np.linspace(0, len(pts) - 1, cap).astype(np.int64)]
    return pts


def data_fit(case, warped: np.ndarray, rays=None) -> dict[str, float]:
    """Chamfer figures of a registered mesh (warped: (V, 3) world, mm) against the
    observations; definitions in the module doc. rays: its per-view ray casts, if cast."""
    faces = np.asarray(case.preop.faces)
    obs = np.concatenate([v.points_world for v in case.views])
    d = surface_distances(obs, warped, faces)
    out = {"chamfer_obs_to_surface_mm": float(d.mean()), "l3d_obs_to_surface_mm2": float((d**2).mean())}
    sym, sq = [], []
    for i, v in enumerate(case.views):
        vis = visible_points(warped, faces, v, ray=None if rays is None else rays[i])
        if len(vis) == 0:
            continue
        c = chamfer(v.points, vis)
        sym.append(c["sym_mm"])
        sq.append(c["sym_sq_sum_mm2"])
    out["chamfer_sym_visible_mm"] = float(np.mean(sym)) if sym else float("nan")
    out["chamfer_sym_visible_sq_sum_mm2"] = float(np.mean(sq)) if sq else float("nan")
    return out


def rre_deg(r_est: np.ndarray, r_gt: np.ndarray) -> float:
    """Relative rotation error, degrees."""
    return rotation_angle_deg(r_gt, r_est)


def rte_mm(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Relative translation error, mm."""
    return float(np.linalg.norm(np.asarray(t_est) - np.asarray(t_gt)))


def rigid_errors(est: Similarity, gt: Similarity, centre: np.ndarray | None = None) -> dict[str, float]:
    """RRE (°), RTE (mm) at the origin and, given the preop centre c (3,) mm, at c; scale error."""
    out = {"rre_deg": rre_deg(est.rotation, gt.rotation), "rte_mm": rte_mm(est.translation, gt.translation),
           "scale_error": float(est.scale / gt.scale - 1.0)}
    if centre is not None:
        c = np.asarray(centre, dtype=np.float64)[None]
        out["rte_centre_mm"] = rte_mm(est.apply(c)[0], gt.apply(c)[0])
    return out


def seen_vertices(vertices: np.ndarray, faces: np.ndarray, views) -> np.ndarray:
    """(V,) bool: vertices of a world-frame mesh that some view sees inside its liver mask
    (unoccluded, in the image, not under an instrument)."""
    seen = np.zeros(len(vertices), bool)
    for v in views:
        seen |= visible_vertices(vertices, faces, v.camera, v.mask)
    return seen


def _summary(d: np.ndarray, prefix: str) -> dict[str, float]:
    if len(d) == 0:
        return {f"{prefix}_mean_mm": float("nan"), f"{prefix}_median_mm": float("nan"),
                f"{prefix}_p95_mm": float("nan")}
    return {f"{prefix}_mean_mm": float(d.mean()), f"{prefix}_median_mm": float(np.median(d)),
            f"{prefix}_p95_mm": float(np.percentile(d, 95))}


def tre(warped: np.ndarray, deformed: np.ndarray, seen: np.ndarray | None = None) -> dict[str, float]:
    """Target registration error per vertex: warped (V, 3) vs true deformed (V, 3), mm.

    Returns mean, median, 95th percentile over all vertices and, when ``seen`` (V,) bool is
    given, over the seen and unseen vertices, plus the seen fraction.
    """
    d = np.linalg.norm(np.asarray(warped) - np.asarray(deformed), axis=1)
    out = _summary(d, "tre")
    if seen is not None:
        seen = np.asarray(seen, bool)
        out |= _summary(d[seen], "tre_seen") | _summary(d[~seen], "tre_unseen")
        out["seen_vertex_fraction"] = float(seen.mean())
    return out


def target_tre(predicted: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """TRE of subsurface targets: predicted (N, 3) and true (N, 3) positions, world frame, mm,
    in the same order. The prediction should come from the registration's volume
    deformation, ``VolumeDeformation.build(...).apply(targets_preop)`` (:mod:`v2r.nonrigid.deformation`,
    the implementation ``v2r warp`` uses), so the benchmark scores what a user would get.
    Returns ``target_tre_{mean,median,p95,max}_mm`` and ``targets`` (N)."""
    p, t = np.asarray(predicted, dtype=np.float64), np.asarray(true, dtype=np.float64)
    if p.shape != t.shape or p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"predicted {p.shape} and true {t.shape} must be the same (N, 3)")
    d = np.linalg.norm(p - t, axis=1)
    out = _summary(d, "target_tre")
    out["target_tre_max_mm"] = float(d.max()) if len(d) else float("nan")
    out["targets"] = int(len(d))
    return out


def at_true_pose(case, transform: Similarity, warped: np.ndarray,
                 target_displacement: np.ndarray | None = None) -> dict[str, float]:
    """The result's deformation alone, carried by the true pose instead of its own: the error it
    would have with its pose exact. Beside ``tre_mean_mm`` it splits a result's error into its
    pose's part and its deformation's part (of a rigid result it is the true pose's own error).

    transform, warped: the result's pose (preop -> world similarity) and its warped preop
    vertices (V, 3), world frame, mm, ``transform(x + Δ(x))``; target_displacement: (T, 3) Δ at
    ``case.gt.targets``, preop frame, mm (from the volume deformation ``v2r warp`` maps them
    with), or None. Returns ``tre_at_true_pose_mean_mm`` and, with targets,
    ``target_tre_at_true_pose_mean_mm``: means of ‖T_gt(x + Δ) − true‖, mm."""
    gt = case.gt
    own = transform.inverse().apply(np.asarray(warped, dtype=np.float64))  # x + Δ, preop frame
    out = {"tre_at_true_pose_mean_mm": float(np.linalg.norm(gt.transform.apply(own) - gt.deformed, axis=1).mean())}
    if target_displacement is not None and gt.targets is not None:
        p = gt.transform.apply(np.asarray(gt.targets, dtype=np.float64) + target_displacement)
        out["target_tre_at_true_pose_mean_mm"] = float(np.linalg.norm(p - gt.targets_deformed, axis=1).mean())
    return out


def evaluate(case, warped: np.ndarray, transform: Similarity | None = None, reference: dict | None = None,
             rays=None) -> dict:
    """All metrics of a registered preop mesh (warped: (V, 3) world frame, mm) on ``case``.

    Always: per-view Dice (ray-cast) and Chamfer against the merged observations.
    With ground truth: TRE (all / seen / unseen), RRE/RTE of ``transform``, and the
    Dice of the true deformed mesh (a fit that beats it overfits the masks).
    reference: :func:`reference_metrics` of the case, when already computed (it depends on
    the ground truth only; computing it once saves ray casts when several meshes are scored).
    rays: the mesh's :func:`raycast_mesh` in each view, when the caller cast them already
    (the outputs' overlays draw the same casts).
    """
    faces = np.asarray(case.preop.faces)
    # One ray cast per view serves the Dice and the visible domain.
    if rays is None:
        rays = [raycast_mesh(warped, faces, v.camera) for v in case.views]
    out: dict = {"dice_per_view": [dice(r.hit, v.mask, v.valid) for r, v in zip(rays, case.views)]}
    out["dice"] = mean_known(out["dice_per_view"])  # views with no known pixel are left out
    out |= data_fit(case, warped, rays)
    if case.gt is not None:
        ref = reference_metrics(case) if reference is None else reference
        out |= tre(warped, case.gt.deformed, ref["seen"])
        out["gt_dice_per_view"] = list(ref["gt_dice_per_view"])
        out["gt_dice"] = mean_known(out["gt_dice_per_view"])
        if transform is not None:
            v = np.asarray(case.preop.vertices)
            out |= rigid_errors(transform, case.gt.transform, (v.min(0) + v.max(0)) / 2)
    return out


def reference_metrics(case) -> dict:
    """What :func:`evaluate` needs of the ground truth: ``seen`` (V,) bool (the vertices
    some view sees, :func:`seen_vertices`) and ``gt_dice_per_view`` (the true deformed
    mesh's Dice). Requires ``case.gt``."""
    faces = np.asarray(case.preop.faces)
    gt_world = case.gt.deformed
    return {"seen": seen_vertices(gt_world, faces, case.views),
            "gt_dice_per_view": [mesh_dice(gt_world, faces, v) for v in case.views]}


def vertices_digest(vertices: np.ndarray) -> str:
    """A content key of a posed mesh's vertices ((V, 3) world, mm), as float64."""
    return hashlib.sha1(np.ascontiguousarray(vertices, dtype=np.float64).tobytes()).hexdigest()


class SeedMetrics(NamedTuple):
    """What result.json needs of a rigid seed's pose, scored ahead of the outputs.

    digest: :func:`vertices_digest` of the posed vertices scored (a reader checks it against
    its own rigid vertices before using the figures); rigid: :func:`evaluate` of them;
    reference: :func:`reference_metrics` of the case (None without ground truth).
    """

    digest: str
    rigid: dict
    reference: Optional[dict]


def seed_metrics(case, transform: Similarity) -> SeedMetrics:
    """:class:`SeedMetrics` of the rigid pose ``transform`` (preop → world) on ``case``.

    ``v2r register`` computes them in the seed's forked child once the seed is in, on the
    core that the parent's torch import leaves idle, so that the outputs need not (~0.5 s
    of ray casts and k-d tree queries). The figures are those :func:`evaluate` gives here.
    """
    vertices = transform.apply(case.preop.vertices)
    reference = reference_metrics(case) if case.gt is not None else None
    return SeedMetrics(vertices_digest(vertices), evaluate(case, vertices, transform, reference), reference)
