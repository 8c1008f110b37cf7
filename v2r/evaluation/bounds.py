"""Information bounds of a synthetic case (issues 8 and 12): how well the elastic prior alone
carries the *true* displacement of the seen vertices into the unseen liver.

The true displacement of every seen vertex (seen = :func:`v2r.evaluation.metrics.seen_vertices` of the
true deformed mesh), in the preop frame, is extrapolated with :func:`v2r.nonrigid.elastic.extrapolate`
(full 3-D) and :func:`v2r.nonrigid.elastic.extrapolate_normal` (its normal component only, all a
surface-distance term can observe), at the true rigid pose, with the extrapolated field's
rigid part held at zero (``rigid_free``: the convention of the ground truth, whose rigid
part is the pose). The mean TRE left is a floor for any method that sees what the case's
views see, trusts this prior *and knows the true pose*.

The pose-free bounds (``bound_posefree_*``) drop that last knowledge: the pose is fitted
too (:func:`pose_free_fit`), to the same true positions of the seen vertices, by the same
objective (elastic energy plus the constraints' springs, rigid part at zero). What is left
is a floor for a method that starts from no pose: the part of the pose that the seen
surface cannot tell from a deformation of the unseen liver. Lengths in mm.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

BOUNDS = ("full", "normal")


class PoseFreeFit(NamedTuple):
    """pose: preop -> world rigid :class:`~v2r.geometry.transform.Similarity` (scale 1). u_nodes:
    (n, 3) mm, rigid-free node displacement. objective: its elastic energy plus the
    constraints' spring energy (µJ). steps: Gauss-Newton steps taken."""

    pose: object
    u_nodes: np.ndarray
    objective: float
    steps: int


def _skew_rows(z: np.ndarray) -> np.ndarray:
    """(m, 3, 3): [z]× per row, so that [z]× ω = z × ω."""
    o = np.zeros(len(z))
    return np.stack([np.stack([o, -z[:, 2], z[:, 1]], 1),
                     np.stack([z[:, 2], o, -z[:, 0]], 1),
                     np.stack([-z[:, 1], z[:, 0], o], 1)], 1)


def pose_free_fit(model, vertices: np.ndarray, vertex_ids, world: np.ndarray, start, normals=None,
                  weight: float = 1e3, iters: int = 30, tolerance_deg: float = 1e-4) -> PoseFreeFit:
    """The rigid pose T and rigid-free elastic displacement u that best meet world points.

    Minimises, over T and u, ``½ uᵀKu + ½ Σ w k0 |C_i u − v_i(T)|²`` with v_i(T) = T⁻¹(y_i) − x_i
    (or its component along ``normals``): :func:`v2r.nonrigid.elastic.elastic_solve`'s soft problem
    with the pose free. u is eliminated in closed form (one factorisation), the pose by
    Gauss-Newton from ``start``. Linear elasticity alone would leave the pose free (a
    rotation costs it nothing); the rigid-free constraint is what makes a rotation of the
    seen patch cost a counter-rotation of the rest.

    model: :class:`~v2r.nonrigid.elastic.ElasticModel` of the preop. vertices: (V, 3) preop mm.
    vertex_ids: (m,) int. world: (m, 3) mm, where those vertices are (camera frame).
    start: a rigid :class:`~v2r.geometry.transform.Similarity` (its scale is ignored: the preop is
    metric). normals: (m, 3) unit preop normals for normal-only constraints, or None.
    """
    from ..nonrigid import elastic
    from ..geometry.transform import Similarity, rotation_from_axis_angle

    ids = np.asarray(vertex_ids, dtype=np.int64).reshape(-1)
    x = np.asarray(vertices, dtype=np.float64)[ids]
    y = np.asarray(world, dtype=np.float64)
    nrm = None if normals is None else np.asarray(normals, dtype=np.float64)
    soft = elastic.soft_solver(model, ids, nrm, weight, rigid_free=True)

    def values(z):  # the constrained quantities of T⁻¹(y) − x: (3m,) or (m,)
        d = z - x
        return d.reshape(-1) if nrm is None else (d * nrm).sum(1)

    def force(v):  # the solved u_flat and the springs' force left at the constraints: ∂J/∂v
        u = soft.solve(v)
        w = soft.stiffness if v.ndim == 1 else soft.stiffness[:, None]
        return u, w * (v - soft.rows @ u)

    rotation, translation = np.asarray(start.rotation, float), np.asarray(start.translation, float)
    steps = 0
    for steps in range(1, iters + 1):
        z = (y - translation) @ rotation  # Rᵀ (y − t), the points in the preop frame
        v = values(z)
        _, r = force(v)
        # T ← T ∘ (ω, τ): R ← R exp([ω]), t ← t + R τ, so that z ← z − ω × z − τ to first order
        jac = np.concatenate([_skew_rows(z), np.broadcast_to(-np.eye(3), (len(z), 3, 3))], 2)  # (m, 3, 6)
        a = jac.reshape(-1, 6) if nrm is None else np.einsum("mi,mij->mj", nrm, jac)
        _, ha = force(a)
        h = a.T @ ha
        p = -np.linalg.solve(h + 1e-12 * np.trace(h) * np.eye(6), a.T @ r)
        translation = translation + rotation @ p[3:]
        rotation = rotation @ rotation_from_axis_angle(p[:3])
        if np.degrees(np.linalg.norm(p[:3])) < tolerance_deg:
            break
    z = (y - translation) @ rotation
    v = values(z)
    u, r = force(v)
    objective = 0.5 * float(v @ r)  # J is quadratic in v: ½ vᵀ H v, H v = ∂J/∂v
    return PoseFreeFit(Similarity(1.0, rotation, translation), u.reshape(-1, 3), objective, steps)


def information_bounds(case, weight: float = 1e3) -> dict[str, float]:
    """{"bound_full_tre_mean_mm", "bound_normal_tre_mean_mm", their pose-free twins
    "bound_posefree_full_tre_mean_mm", "bound_posefree_normal_tre_mean_mm", each with an
    ``_unseen`` twin, and the pose-free poses' "bound_posefree_*_rre_deg"} for a case with
    ground truth. The pose-free fits start from the seen vertices' own rigid fit (Umeyama,
    no scale), which needs no pose either."""
    from ..nonrigid import elastic
    from ..geometry.mesh import outward_vertex_normals
    from .metrics import rre_deg, seen_vertices
    from ..geometry.transform import umeyama

    if case.gt is None:
        raise ValueError("information bounds need a case with ground truth (gt/)")
    x = np.asarray(case.preop.vertices, dtype=np.float64)
    faces = np.asarray(case.preop.faces)
    tf = case.gt.transform
    y = np.asarray(case.gt.deformed, dtype=np.float64)
    seen = seen_vertices(y, faces, case.views)
    truth = tf.inverse().apply(y) - x
    ids = np.nonzero(seen)[0]
    model = elastic.elastic_model(x, faces)
    normals = outward_vertex_normals(x, faces)

    def errors(prefix, err):
        return {f"{prefix}_tre_mean_mm": float(err.mean()),
                f"{prefix}_tre_unseen_mean_mm": float(err[~seen].mean()) if (~seen).any() else float("nan")}

    disp = {
        "full": elastic.extrapolate(model, ids, truth[ids], weight=weight, rigid_free=True),
        "normal": elastic.extrapolate_normal(model, ids, normals[ids], (normals[ids] * truth[ids]).sum(1),
                                             weight=weight, rigid_free=True),
    }
    out = {}
    for name, d in disp.items():
        # warped = T(x + d) against the truth T(x + truth): distances scale by s
        out.update(errors(f"bound_{name}", tf.scale * np.linalg.norm(d - truth, axis=1)))
    if len(ids) >= 3:
        start = umeyama(x[ids], y[ids], with_scale=False)
        for name, n in (("full", None), ("normal", normals[ids])):
            fit = pose_free_fit(model, x, ids, y[ids], start, n, weight)
            warped = fit.pose.apply(x + model.surface_displacement(fit.u_nodes))
            out.update(errors(f"bound_posefree_{name}", np.linalg.norm(warped - y, axis=1)))
            out[f"bound_posefree_{name}_rre_deg"] = rre_deg(fit.pose.rotation, tf.rotation)
    return out
