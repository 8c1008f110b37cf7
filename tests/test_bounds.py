"""The information bounds (v2r.evaluation.bounds): the pose-free fit and the elastic soft solver it uses."""

import numpy as np
import pytest

from v2r.nonrigid import elastic as el
from v2r.evaluation.bounds import information_bounds, pose_free_fit
from v2r.geometry.mesh import outward_vertex_normals
from v2r.evaluation.metrics import rre_deg
from v2r.geometry.transform import Similarity, rotation_from_axis_angle, umeyama


@pytest.fixture(scope="module")
def model(liver_mesh):
    s = el.ElasticSettings(max_surface_vertices=1000, coarse_vertices=800)
    return el.elastic_model(liver_mesh.vertices, liver_mesh.faces, s)


def _patch(liver_mesh, fraction=0.3):
    """The vertices on one side of the liver: a seen patch."""
    x = np.asarray(liver_mesh.vertices, dtype=np.float64)
    h = (x - x.mean(0)) @ np.array([0.6, 0.0, 0.8])
    return np.nonzero(h >= np.quantile(h, 1 - fraction))[0]


def test_the_soft_solver_solves_many_right_hand_sides_as_one_at_a_time(model, liver_mesh):
    ids = _patch(liver_mesh)[::7]
    soft = el.soft_solver(model, ids, None, 1e3, rigid_free=True)
    rng = np.random.default_rng(0)
    v = rng.normal(size=(3 * len(ids), 4))
    batch = soft.solve(v)
    assert batch.shape == (3 * model.n_nodes, 4)
    for k in range(4):
        np.testing.assert_allclose(batch[:, k], soft.solve(v[:, k]), atol=1e-9)
    np.testing.assert_array_equal(soft.solve(v[:, 0]).reshape(-1, 3),
                                  el.elastic_solve(model, ids, v[:, 0].reshape(-1, 3), weight=1e3, rigid_free=True))


@pytest.mark.parametrize("normal_only", [False, True])
def test_a_pose_free_fit_recovers_a_rigid_motion_from_a_wrong_start(model, liver_mesh, normal_only):
    x = np.asarray(liver_mesh.vertices, dtype=np.float64)
    ids = _patch(liver_mesh)
    truth = Similarity(1.0, rotation_from_axis_angle(np.radians([10.0, -20.0, 5.0])), np.array([5.0, -3.0, 150.0]))
    start = truth.compose(Similarity(1.0, rotation_from_axis_angle(np.radians([4.0, 0.0, -3.0])), np.array([2.0, 3.0, -2.0])))
    normals = outward_vertex_normals(x, np.asarray(liver_mesh.faces))[ids] if normal_only else None
    fit = pose_free_fit(model, x, ids, truth.apply(x[ids]), start, normals)
    assert rre_deg(start.rotation, truth.rotation) > 4.0
    assert rre_deg(fit.pose.rotation, truth.rotation) < 0.01
    np.testing.assert_allclose(fit.pose.translation, truth.translation, atol=0.05)
    assert np.abs(fit.u_nodes).max() < 0.05 and fit.objective < 1e-3 * pose_free_fit(
        model, x, ids, truth.apply(x[ids]), start, normals, iters=0).objective


@pytest.mark.slow
def test_the_pose_free_bounds_fit_better_than_the_true_pose_and_are_reported(small_case):
    x = np.asarray(small_case.preop.vertices, dtype=np.float64)
    faces = np.asarray(small_case.preop.faces)
    y = np.asarray(small_case.gt.deformed, dtype=np.float64)
    from v2r.evaluation.metrics import seen_vertices

    ids = np.nonzero(seen_vertices(y, faces, small_case.views))[0]
    m = el.elastic_model(x, faces)
    fit = pose_free_fit(m, x, ids, y[ids], umeyama(x[ids], y[ids], with_scale=False))
    at_truth = pose_free_fit(m, x, ids, y[ids], small_case.gt.transform, iters=0)
    # the objective's own minimum, which the truth need not be: what the seen part cannot tell
    assert fit.steps > 1 and fit.objective <= at_truth.objective + 1e-9
    b = information_bounds(small_case)
    for name in ("full", "normal"):
        assert np.isfinite(b[f"bound_posefree_{name}_tre_mean_mm"]) and b[f"bound_posefree_{name}_rre_deg"] >= 0
        assert b[f"bound_posefree_{name}_tre_unseen_mean_mm"] >= 0
