import numpy as np
import pytest

from v2r.evaluation.metrics import at_true_pose, chamfer, dice, evaluate, rre_deg, rte_mm, surface_distances, tre
from v2r.geometry.transform import Similarity, rotation_from_axis_angle


def test_dice_known_values():
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[:, :4] = True  # 40 px
    b[:, 2:8] = True  # 60 px, overlap 20
    assert dice(a, b) == pytest.approx(2 * 20 / 100)
    valid = np.zeros((10, 10), bool)
    valid[:, 2:4] = True
    assert dice(a, b, valid) == 1.0
    assert dice(np.zeros((3, 3), bool), np.zeros((3, 3), bool)) == 1.0


def test_chamfer_known_values():
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), [0.0]), -1).reshape(-1, 3) * 10
    c = chamfer(g + [0, 0, 2.0], g)
    assert c["a_to_b_mm"] == pytest.approx(2.0)
    assert c["a_to_b_mm2"] == pytest.approx(4.0)
    assert c["sym_mm"] == pytest.approx(2.0)
    assert c["sym_sq_sum_mm2"] == pytest.approx(8.0)
    # one-way: a subset is at distance 0 from the full set, not the reverse
    c = chamfer(g[:5], g)
    assert c["a_to_b_mm"] == 0.0 and c["sym_mm"] > 0


def test_surface_distance_to_a_plane():
    v = np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    p = np.array([[0, 0, 3.0], [10, -20, -7.0]])
    np.testing.assert_allclose(surface_distances(p, v, f), [3.0, 7.0], atol=1e-4)


def test_rre_rte():
    r = rotation_from_axis_angle(np.array([0, 0, 1.0]) * np.radians(10))
    assert rre_deg(r, np.eye(3)) == pytest.approx(10.0)
    assert rre_deg(np.eye(3), np.eye(3)) == 0.0
    assert rte_mm([3, 4, 0], [0, 0, 0]) == 5.0


def test_rte_at_the_centre_differs_from_the_origin():
    from v2r.evaluation.metrics import rigid_errors

    gt = Similarity(1.0, np.eye(3), [0, 0, 0.0])
    est = Similarity(1.0, rotation_from_axis_angle([0, 0, np.radians(1.0)]), [0, 0, 0.0])
    e = rigid_errors(est, gt, centre=np.array([1000.0, 0, 0]))
    assert e["rte_mm"] == 0.0
    assert e["rte_centre_mm"] == pytest.approx(2 * 1000 * np.sin(np.radians(0.5)))


def test_tre_split():
    d = np.zeros((4, 3))
    w = d + [[3, 4, 0], [3, 4, 0], [0, 0, 1], [0, 0, 1]]
    out = tre(w, d, np.array([True, True, False, False]))
    assert out["tre_mean_mm"] == pytest.approx(3.0)
    assert out["tre_seen_mean_mm"] == 5.0 and out["tre_unseen_mean_mm"] == 1.0
    assert out["seen_vertex_fraction"] == 0.5


def test_evaluate_at_ground_truth_and_off_it(small_case):
    gt = small_case.gt
    at = evaluate(small_case, gt.deformed, gt.transform)
    assert at["tre_mean_mm"] == 0.0 and at["rre_deg"] == 0.0
    assert at["dice"] >= 0.99 and at["gt_dice"] == at["dice"]
    assert 0.0 < at["seen_vertex_fraction"] < 0.6
    shifted = Similarity(1.0, np.eye(3), [5.0, 0, 0]).compose(gt.transform)
    off = evaluate(small_case, gt.deformed + [5.0, 0, 0], shifted)
    assert off["tre_mean_mm"] == pytest.approx(5.0)
    assert off["rte_mm"] == pytest.approx(5.0) and off["rte_centre_mm"] == pytest.approx(5.0)
    assert off["dice"] < at["dice"]
    assert off["chamfer_obs_to_surface_mm"] > at["chamfer_obs_to_surface_mm"]


def test_the_deformation_at_the_true_pose_drops_the_poses_error_and_keeps_the_deformations(small_case):
    gt = small_case.gt
    x = np.asarray(small_case.preop.vertices, dtype=np.float64)
    true_delta = gt.transform.inverse().apply(gt.deformed) - x
    true_target_delta = gt.transform.inverse().apply(gt.targets_deformed) - gt.targets
    off = Similarity(1.0, rotation_from_axis_angle(np.array([0.0, 0.0, 0.05])), [5.0, 0, 0]).compose(gt.transform)
    # the true deformation at a wrong pose: all of its error is the pose's
    exact = at_true_pose(small_case, off, off.apply(x + true_delta), true_target_delta)
    assert evaluate(small_case, off.apply(x + true_delta), off)["tre_mean_mm"] > 4.0
    assert exact["tre_at_true_pose_mean_mm"] < 1e-6 and exact["target_tre_at_true_pose_mean_mm"] < 1e-6
    # no deformation at a wrong pose: what is left is the true pose's own error
    rigid = at_true_pose(small_case, off, off.apply(x), np.zeros_like(gt.targets))
    true_pose = evaluate(small_case, gt.transform.apply(x), gt.transform)["tre_mean_mm"]
    assert rigid["tre_at_true_pose_mean_mm"] == pytest.approx(true_pose) and true_pose > 0.5
    target_pose = np.linalg.norm(gt.transform.apply(gt.targets) - gt.targets_deformed, axis=1).mean()
    assert rigid["target_tre_at_true_pose_mean_mm"] == pytest.approx(target_pose)
    assert "target_tre_at_true_pose_mean_mm" not in at_true_pose(small_case, off, off.apply(x))
