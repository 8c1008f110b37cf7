import numpy as np

from v2r.transform import Similarity, rotation_from_axis_angle, umeyama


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
