import numpy as np

from v2r.geometry.transform import Similarity, rotation_from_axis_angle, umeyama


def test_umeyama_recovers_similarity_and_compose_inverse():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 3)) * 40
    tf = Similarity(1.1, rotation_from_axis_angle([0.3, -0.2, 0.9]), [10.0, -5.0, 120.0])
    est = umeyama(x, tf.apply(x))
    assert abs(est.scale - 1.1) < 1e-9
    np.testing.assert_allclose(est.rotation, tf.rotation, atol=1e-9)
    np.testing.assert_allclose(est.translation, tf.translation, atol=1e-7)
    np.testing.assert_allclose(tf.inverse().apply(tf.apply(x)), x, atol=1e-9)
    np.testing.assert_allclose(tf.compose(tf.inverse()).matrix(), np.eye(4), atol=1e-9)
    back = Similarity.from_matrix(tf.matrix())
    assert abs(back.scale - 1.1) < 1e-12
    assert Similarity.from_json(tf.to_json()).to_json() == tf.to_json()


def test_umeyama_rigid_has_unit_scale():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(20, 3))
    assert umeyama(x, 2 * x, with_scale=False).scale == 1.0


def test_turned_about_keeps_the_posed_centre_and_turns_by_the_angle():
    from v2r.geometry.transform import rotation_angle_deg
    from v2r.geometry.transform import turned_about

    tf = Similarity(1.1, rotation_from_axis_angle(np.array([0.2, -0.5, 0.3])), np.array([5.0, -3.0, 120.0]))
    centre = np.array([10.0, 20.0, -5.0])
    out = turned_about(tf, np.radians(25.0) * np.array([0.0, 0.0, 1.0]), centre)
    np.testing.assert_allclose(out.apply(centre[None]), tf.apply(centre[None]), atol=1e-9)
    assert out.scale == tf.scale
    assert abs(rotation_angle_deg(out.rotation, tf.rotation) - 25.0) < 1e-9


def test_pose_change_is_the_turn_and_the_point_shift_between_two_poses():
    from v2r.geometry.transform import pose_change, turned_about

    tf = Similarity(1.0, rotation_from_axis_angle(np.array([0.1, 0.4, -0.2])), np.array([5.0, -3.0, 120.0]))
    centre = np.array([10.0, 20.0, -5.0])
    turned = turned_about(tf, np.radians(3.0) * np.array([0.6, 0.0, 0.8]), centre)
    moved = Similarity(1.0, turned.rotation, turned.translation + np.array([0.0, 3.0, 4.0]))
    deg, mm = pose_change(tf, moved, centre)
    assert abs(deg - 3.0) < 1e-9 and abs(mm - 5.0) < 1e-9
    assert pose_change(tf, tf, centre) == (0.0, 0.0)
