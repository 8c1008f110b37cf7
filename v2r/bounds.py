"""Information bounds of a synthetic case (issue 8): how well the elastic prior alone carries
the *true* displacement of the seen vertices into the unseen liver.

The true displacement of every seen vertex (seen = :func:`v2r.metrics.seen_vertices` of the
true deformed mesh), in the preop frame, is extrapolated with :func:`v2r.elastic.extrapolate`
(full 3-D) and :func:`v2r.elastic.extrapolate_normal` (its normal component only, all a
surface-distance term can observe), at the true rigid pose, with the extrapolated field's
rigid part held at zero (``rigid_free``: the convention of the ground truth, whose rigid
part is the pose). The mean TRE left is a floor for any method that sees what the case's
views see and trusts this prior. Lengths in mm.
"""

from __future__ import annotations

import numpy as np

BOUNDS = ("full", "normal")


def information_bounds(case, weight: float = 1e3) -> dict[str, float]:
    """{"bound_full_tre_mean_mm", "bound_normal_tre_mean_mm", and their ``_unseen`` twins}
    for a case with ground truth."""
    from . import elastic
    from .mesh import outward_vertex_normals
    from .metrics import seen_vertices

    if case.gt is None:
        raise ValueError("information bounds need a case with ground truth (gt/)")
    x = np.asarray(case.preop.vertices, dtype=np.float64)
    faces = np.asarray(case.preop.faces)
    tf = case.gt.transform
    seen = seen_vertices(case.gt.deformed, faces, case.views)
    truth = tf.inverse().apply(case.gt.deformed) - x
    ids = np.nonzero(seen)[0]
    model = elastic.elastic_model(x, faces)
    normals = outward_vertex_normals(x, faces)
    disp = {
        "full": elastic.extrapolate(model, ids, truth[ids], weight=weight, rigid_free=True),
        "normal": elastic.extrapolate_normal(model, ids, normals[ids], (normals[ids] * truth[ids]).sum(1),
                                             weight=weight, rigid_free=True),
    }
    out = {}
    for name, d in disp.items():
        # warped = T(x + d) against the truth T(x + truth): distances scale by s
        err = tf.scale * np.linalg.norm(d - truth, axis=1)
        out[f"bound_{name}_tre_mean_mm"] = float(err.mean())
        out[f"bound_{name}_tre_unseen_mean_mm"] = float(err[~seen].mean()) if (~seen).any() else float("nan")
    return out
