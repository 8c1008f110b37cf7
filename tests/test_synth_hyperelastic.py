"""v2r.synth.hyperelastic: the finite-strain neo-Hookean press (``v2r synth --deform neohookean``)."""

from dataclasses import replace

import numpy as np
import pytest

from v2r.evaluation.metrics import dice, silhouette
from v2r.synth.cases import SynthSettings, synthesize
from v2r.synth.fem import _volume
from v2r.synth.hyperelastic import NeoHookeanSettings, _Tets, neo_hookean_deformation


def _press(mesh, seed, depth, **kw):
    return neo_hookean_deformation(mesh.vertices, mesh.faces, np.random.default_rng(seed), depth,
                                   NeoHookeanSettings(**kw))


def test_energy_gradient_matches_finite_differences_and_rest_is_stress_free():
    rng = np.random.default_rng(0)
    nodes = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [10, 10, 10]], float)
    tets = _Tets(nodes, np.array([[0, 1, 2, 3], [1, 2, 4, 3]]))  # the second one negatively wound
    assert (tets.volume > 0).all()
    e0, g0, inv0 = tets.energy_and_gradient(nodes, 2.0, 30.0)
    assert abs(e0) < 1e-9 and np.abs(g0).max() < 1e-9 and inv0 == 0
    x = nodes + rng.normal(scale=1.5, size=nodes.shape)
    _, g, _ = tets.energy_and_gradient(x, 2.0, 30.0)
    h = 1e-6
    fd = np.zeros_like(x)
    for i in range(len(x)):
        for c in range(3):
            d = np.zeros_like(x)
            d[i, c] = h
            fd[i, c] = (tets.energy_and_gradient(x + d, 2.0, 30.0)[0]
                        - tets.energy_and_gradient(x - d, 2.0, 30.0)[0]) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6)


def test_energy_is_finite_through_inversion():
    nodes = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]], float)
    tets = _Tets(nodes, np.array([[0, 1, 2, 3]]))
    flat = nodes.copy()
    flat[3, 2] = -5.0  # pushed through its base: J < 0
    e, g, inverted = tets.energy_and_gradient(flat, 2.0, 30.0)
    assert np.isfinite(e) and e > 0 and np.isfinite(g).all() and inverted == 1


@pytest.mark.slow
def test_small_press_is_linear_elasticity_and_a_deep_one_is_not(liver_mesh):
    # The solver's first step is the linear solution; at 1 mm the nonlinear answer is within
    # a few µm of it, at 40 mm it is not (the large-strain response, not a rescaled one).
    for depth, lo, hi in ((1.0, 0.0, 0.01), (40.0, 0.3, np.inf)):
        nonlinear = _press(liver_mesh, 3, depth)
        linear = _press(liver_mesh, 3, depth, load_steps=1, iterations=0)
        gap = np.linalg.norm(nonlinear.raw - linear.raw, axis=1).max()
        assert lo <= gap <= hi * depth, (depth, gap)
        assert all(s["residual"] <= NeoHookeanSettings().tolerance for s in nonlinear.meta["load_steps"])


@pytest.mark.slow
def test_the_instruments_reach_their_depth_and_the_posterior_stays(liver_mesh):
    d = _press(liver_mesh, 5, 25.0)
    vol = _volume(liver_mesh.vertices, liver_mesh.faces, NeoHookeanSettings().supports.spacing)
    held = d.fixed & (vol.vertex_node >= 0)
    assert held.sum() > 100 and np.abs(d.raw[held]).max() == 0.0
    for k, p in enumerate(d.meta["patches"]):
        on = d.patch == k + 1
        # the deepest point of each patch moves by its share of the depth (the tip's centre)
        assert np.linalg.norm(d.raw[on], axis=1).max() == pytest.approx(p["depth_mm"], rel=1e-6)
        assert 0.5 * 25.0 <= p["depth_mm"] <= 25.0
    # the rigid part is removed from what the case uses, and the push is not rescaled
    assert d.meta["max_displacement_mm"] == pytest.approx(np.linalg.norm(d.displacement, axis=1).max())
    assert 10.0 < d.meta["max_displacement_mm"] < 30.0


@pytest.mark.slow
def test_a_neohookean_case_is_reproducible_and_renders_onto_its_masks(liver_mesh, small_settings):
    s = replace(small_settings, deform="neohookean", amplitude_mm=(30.0, 30.0))
    a, b = synthesize(liver_mesh, 11, s), synthesize(liver_mesh, 11, s)
    np.testing.assert_array_equal(a.gt.deformed, b.gt.deformed)
    np.testing.assert_array_equal(a.gt.targets_deformed, b.gt.targets_deformed)
    meta = a.extra["synth"]
    assert meta["deform"] == "neohookean" and meta["fem"]["material"] == "neo-Hookean"
    assert SynthSettings(deform="neohookean").amplitude_range == (10.0, 40.0)
    for v in a.views:
        assert dice(silhouette(a.gt.deformed, a.preop.faces, v.camera), v.mask, v.valid) >= 0.99
    # the targets moved with the volume: not rigidly with the surface
    rigid = a.gt.transform.apply(a.gt.targets)
    assert np.linalg.norm(a.gt.targets_deformed - rigid, axis=1).max() > 1.0
