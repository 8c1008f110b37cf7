import re

import numpy as np
import pytest
import torch

from v2r.nonrigid import elastic as el
from v2r.nonrigid.field import rigid_part
from v2r.geometry.mesh import outward_vertex_normals

from conftest import data_file


@pytest.fixture(scope="module")
def model(liver_mesh):
    return el.elastic_model(liver_mesh.vertices, liver_mesh.faces)


@pytest.fixture(scope="module")
def coarse(liver_mesh):
    """The same liver decimated first: vertices linked barycentrically, not as nodes."""
    s = el.ElasticSettings(max_surface_vertices=1000, coarse_vertices=800)
    return el.elastic_model(liver_mesh.vertices, liver_mesh.faces, s)


def _rigid(nodes, t=(3.0, -2.0, 1.5), w=(0.01, -0.02, 0.015)):
    return np.asarray(t) + np.cross(np.asarray(w), nodes)


def _deformation(nodes, rng):
    """A smooth non-affine field (quadratic bending plus a Gaussian bump), mm."""
    c = nodes.mean(0)
    r = (nodes - c) / 100.0
    bump = np.exp(-((nodes - nodes[rng.integers(len(nodes))]) ** 2).sum(1) / (2 * 40.0**2))
    return 3.0 * r[:, [1]] ** 2 * rng.normal(size=3) + 5.0 * bump[:, None] * rng.normal(size=3)


def test_the_model_is_coarse_and_keeps_the_surface(model, liver_mesh):
    assert 4002 <= model.n_nodes <= 8000
    assert model.stiffness.shape == (3 * model.n_nodes,) * 2
    assert (model.surface_nodes >= 0).all()
    np.testing.assert_array_equal(model.nodes[model.surface_nodes], liver_mesh.vertices)
    # the lumped volumes add up to the enclosed volume
    assert model.node_volumes.sum() == pytest.approx(liver_mesh.volume, rel=1e-6)


def test_rigid_motions_cost_nothing(model):
    x = model.nodes
    ref = float(model.energy(torch.from_numpy(_deformation(x, np.random.default_rng(0)))))
    assert ref > 0
    for u in (np.tile([4.0, -1.0, 2.0], (len(x), 1)), np.cross([0.0, 0.02, 0.0], x), _rigid(x)):
        assert abs(float(model.energy(torch.from_numpy(u)))) < 1e-9 * ref


def test_energy_is_positive_and_quadratic(model):
    rng = np.random.default_rng(1)
    us = np.stack([_deformation(model.nodes, rng) for _ in range(3)] + [rng.normal(size=(model.n_nodes, 3))])
    e = model.energy(torch.from_numpy(us))
    assert e.shape == (4,) and (e > 0).all()
    for u, eu in zip(us, e):
        assert float(model.energy(torch.from_numpy(u))) == pytest.approx(float(eu), rel=1e-12)
        for a in (0.5, -2.0, 3.0):
            assert float(model.energy(torch.from_numpy(a * u))) == pytest.approx(a**2 * float(eu), rel=1e-10)
    # a rigid motion added changes nothing
    u = us[0] + _rigid(model.nodes)
    assert float(model.energy(torch.from_numpy(u))) == pytest.approx(float(e[0]), rel=1e-8)


def test_energy_gradient_is_K_u(model):
    rng = np.random.default_rng(2)
    u = torch.from_numpy(_deformation(model.nodes, rng)).requires_grad_(True)
    e = model.energy(u)
    (g,) = torch.autograd.grad(e, u)
    ku = (model.stiffness @ u.detach().numpy().reshape(-1)).reshape(-1, 3)
    np.testing.assert_allclose(g.numpy(), ku, rtol=1e-10, atol=1e-12 * np.abs(ku).max())
    # central finite difference along a random direction (exact for a quadratic)
    d = torch.from_numpy(rng.normal(size=u.shape))
    h = 1e-3
    fd = (model.energy(u.detach() + h * d) - model.energy(u.detach() - h * d)) / (2 * h)
    assert float(fd) == pytest.approx(float((g * d).sum()), rel=1e-7)
    # float32 works too, with the same value to single precision
    e32 = model.energy(u.detach().float())
    assert e32.dtype == torch.float32 and float(e32) == pytest.approx(float(e.detach()), rel=1e-4)


def test_uniform_stretch_is_reproduced_inside_with_its_energy(model, liver_mesh):
    """Affine boundary data: the linear-elastic solution is the affine field, exactly in P1."""
    strain = 0.02
    x = liver_mesh.vertices
    disp = np.zeros_like(x)
    disp[:, 0] = strain * (x[:, 0] - x[:, 0].mean())
    u = el.extrapolate_nodes(model, np.arange(len(x)), disp, hard=True)
    expect = np.zeros_like(model.nodes)
    expect[:, 0] = strain * (model.nodes[:, 0] - x[:, 0].mean())
    np.testing.assert_allclose(u, expect, atol=1e-8)
    # uniaxial strain: energy density ½ (λ + 2μ) ε², times the volume
    e_mod, nu = model.settings.young_kpa, model.settings.poisson
    lam_2mu = e_mod * (1 - nu) / ((1 + nu) * (1 - 2 * nu))
    assert float(model.energy(torch.from_numpy(u))) == pytest.approx(0.5 * lam_2mu * strain**2 * liver_mesh.volume,
                                                                      rel=1e-6)


def _field_and_seen(model, liver_mesh, seed):
    """A field the model makes itself (two instrument-like pushes and a held patch) and a
    camera-facing 35 % of the vertices that sees the first push only."""
    x = liver_mesh.vertices
    rng = np.random.default_rng(seed)
    a = rng.normal(size=3)
    a /= np.linalg.norm(a)
    h = (x - x.mean(0)) @ a
    seen = h > np.quantile(h, 0.65)
    push_in = np.nonzero(seen)[0][rng.integers(seen.sum())]
    push_out = np.nonzero(h < np.quantile(h, 0.3))[0][rng.integers((h < np.quantile(h, 0.3)).sum())]
    fixed = np.linalg.norm(x - x[np.argmin(h)], axis=1) < 35
    p1 = np.linalg.norm(x - x[push_in], axis=1) < 20
    p2 = np.linalg.norm(x - x[push_out], axis=1) < 20
    ids = np.nonzero(p1 | p2 | fixed)[0]
    vals = np.zeros((len(ids), 3))
    vals[p1[ids]] = -8.0 * a
    vals[p2[ids]] = rng.normal(size=3) * 4
    vals[fixed[ids]] = 0.0
    u = el.extrapolate(model, ids, vals, hard=True)
    return u, seen, ids


@pytest.mark.slow
def test_extrapolate_recovers_a_field_from_its_sources(model, liver_mesh):
    """Seen vertices that include every constrained one determine the model's own field."""
    u, _, sources = _field_and_seen(model, liver_mesh, 3)
    x = liver_mesh.vertices
    rng = np.random.default_rng(3)
    # u is the least-energy field meeting its values at ``sources``: any superset recovers it
    extra = rng.choice(len(x), 500, replace=False)
    ids = np.union1d(sources, extra)
    hard = el.extrapolate(model, ids, u[ids], hard=True)
    soft = el.extrapolate(model, ids, u[ids], weight=1e4)
    amp = np.linalg.norm(u, axis=1).max()
    assert np.abs(hard - u).max() < 1e-6 * amp
    assert np.linalg.norm(soft - u, axis=1).max() < 0.02 * amp


@pytest.mark.slow
def test_extrapolate_beats_the_rigid_and_zero_guesses_on_unseen_vertices(model, liver_mesh):
    """On three fields (seeds 3-5), every extrapolation beats the better of the zero and the
    rigid guess on the unseen vertices, and on average by more than 20 % (measured: unseen
    error / best guess 0.55-0.84 full or soft, 0.55-0.90 normal-only)."""
    from v2r.geometry.transform import umeyama

    x = liver_mesh.vertices
    normals = outward_vertex_normals(x, liver_mesh.faces)
    ratios = []
    for seed in (3, 4, 5):
        u, seen, _ = _field_and_seen(model, liver_mesh, seed)
        s = np.nonzero(seen)[0]
        zero = np.linalg.norm(u[~seen], axis=1).mean()
        fit = umeyama(x[s], x[s] + u[s], with_scale=False)
        rigid = np.linalg.norm(fit.apply(x) - x - u, axis=1)[~seen].mean()
        full = el.extrapolate(model, s, u[s], hard=True)
        soft = el.extrapolate(model, s, u[s])
        nrm = el.extrapolate_normal(model, s, normals[s], (normals[s] * u[s]).sum(1))
        r = {k: np.linalg.norm(f - u, axis=1)[~seen].mean() / min(zero, rigid) for k, f in
             (("full", full), ("soft", soft), ("normal", nrm))}
        assert max(r.values()) < 0.9, (seed, r)
        ratios.append(r)
        # seen vertices: full data are met, normal-only data along the normal
        assert np.abs(full[s] - u[s]).max() < 1e-6
        assert np.abs(((nrm[s] - u[s]) * normals[s]).sum(1)).mean() < 0.05 * np.abs(u[s]).max()
    assert np.mean([r["full"] for r in ratios]) < 0.8 and np.mean([r["soft"] for r in ratios]) < 0.8, ratios


@pytest.mark.slow
def test_rigid_free_extrapolation_carries_no_rigid_part_and_does_better(model, liver_mesh):
    """A field without rigid part (the synth convention): anchoring the rigid modes stops the
    unseen liver from swinging with the seen patch's local rotation. Seeds 3-5; not on every
    field: on seed 6's the rigid-free fits are only 4 % (soft) better and 11 % (normal-only)
    worse than the free one."""
    x = liver_mesh.vertices
    xt = torch.from_numpy(x)
    normals = outward_vertex_normals(x, liver_mesh.faces)
    for seed in (3, 4, 5):
        u, seen, _ = _field_and_seen(model, liver_mesh, seed)
        u = el.remove_rigid_modes(u, x)
        s = np.nonzero(seen)[0]
        zero = np.linalg.norm(u[~seen], axis=1).mean()
        free = el.extrapolate(model, s, u[s])
        outs = {"soft": el.extrapolate(model, s, u[s], rigid_free=True),
                "hard": el.extrapolate(model, s, u[s], hard=True, rigid_free=True),
                "normal": el.extrapolate_normal(model, s, normals[s], (normals[s] * u[s]).sum(1), rigid_free=True)}
        err_free = np.linalg.norm(free - u, axis=1)[~seen].mean()
        for name, out in outs.items():
            t, w, _ = rigid_part(torch.from_numpy(out), xt)
            assert np.abs(t.numpy()).max() < 1e-9 and np.abs(w.numpy()).max() < 1e-11, name
            err = np.linalg.norm(out - u, axis=1)[~seen].mean()
            assert err < 0.8 * zero and err < 0.8 * err_free, (name, err, zero, err_free)
        assert np.abs(outs["hard"][s] - u[s]).max() < 1e-6


@pytest.mark.slow
def test_hard_normal_constraints_hold_exactly(model, liver_mesh):
    x = liver_mesh.vertices
    normals = outward_vertex_normals(x, liver_mesh.faces)
    ids = np.nonzero(x[:, 2] > np.quantile(x[:, 2], 0.8))[0]
    val = np.linspace(-3, 3, len(ids))
    for anchored in (False, True):
        out = el.extrapolate_normal(model, ids, normals[ids], val, hard=True, rigid_free=anchored)
        np.testing.assert_allclose((out[ids] * normals[ids]).sum(1), val, atol=1e-7)


def test_unconstrained_rigid_modes_do_not_make_the_solve_singular(model, liver_mesh):
    """One constrained vertex leaves rotations free: the solve picks the smallest rigid motion."""
    u = el.extrapolate_nodes(model, [0], [[1.0, 0.0, 0.0]])
    assert np.isfinite(u).all()
    out = model.surface_displacement(u)
    np.testing.assert_allclose(out[0], [1.0, 0.0, 0.0], atol=1e-3)
    # a rigid motion (nothing to deform it), of least norm: below the pure translation's
    np.testing.assert_allclose(el.remove_rigid_modes(u, model.nodes), 0.0, atol=1e-3)
    assert np.sqrt((u**2).sum(1).mean()) < 1.0


def test_remove_rigid_modes_removes_exactly_a_translation_and_small_rotation(model):
    x = model.nodes
    rng = np.random.default_rng(6)
    d = el.remove_rigid_modes(_deformation(x, rng), x)
    r = _rigid(x)
    np.testing.assert_allclose(el.remove_rigid_modes(r, x), 0.0, atol=1e-10)
    np.testing.assert_allclose(el.remove_rigid_modes(d + r, x), d, atol=1e-10)
    np.testing.assert_allclose(el.remove_rigid_modes(d, x), d, atol=1e-10)  # idempotent
    t, w, _ = rigid_part(torch.from_numpy(d + r), torch.from_numpy(x))
    np.testing.assert_allclose(w.numpy(), [0.01, -0.02, 0.015], atol=1e-9)
    # weighted, batched, torch and differentiable
    wts = model.node_volumes
    dw = el.remove_rigid_modes(d, x, wts)
    np.testing.assert_allclose(el.remove_rigid_modes(dw + r, x, wts), dw, atol=1e-10)
    ut = torch.from_numpy(np.stack([d + r, 2 * r])).requires_grad_(True)
    out = el.remove_rigid_modes(ut, x, wts)
    np.testing.assert_allclose(out[0].detach().numpy(), dw, atol=1e-10)
    np.testing.assert_allclose(out[1].detach().numpy(), 0.0, atol=1e-10)
    out.square().sum().backward()
    assert ut.grad is not None and torch.isfinite(ut.grad).all()
    # not a rigid motion: a non-affine field is left non-zero
    assert np.abs(d).max() > 1.0


def test_cache_returns_the_same_model(liver_mesh, model, tmp_path, monkeypatch):
    from v2r.io import cache

    assert el.elastic_model(liver_mesh.vertices, liver_mesh.faces) is model
    s = el.ElasticSettings(young_kpa=2.0)
    with cache.use(cache.Cache(tmp_path)):
        a = el.elastic_model(liver_mesh.vertices, liver_mesh.faces, s)
    assert a is not model and len(list(tmp_path.glob("elastic-*.npz"))) == 1
    # the stiffness scales with E
    assert abs(a.stiffness - 0.5 * model.stiffness).max() < 1e-12 * abs(model.stiffness).max()
    el.clear_cache()

    def no_tetgen(*args, **kwargs):
        raise AssertionError("rebuilt instead of read from the cache")

    monkeypatch.setattr(el, "tetrahedralize", no_tetgen)
    with cache.use(cache.Cache(tmp_path)), cache.recording() as record:
        b = el.elastic_model(liver_mesh.vertices, liver_mesh.faces, s)
    assert record == {"elastic": "hit"} and b.settings == s and b.key == a.key
    np.testing.assert_array_equal(b.nodes, a.nodes)
    assert (b.stiffness != a.stiffness).nnz == 0 and (b.interp != a.interp).nnz == 0
    # another mesh is another key
    moved = liver_mesh.vertices + [0.0, 0.0, 1e-3]
    assert el.mesh_key(moved, liver_mesh.faces, s) != a.key


@pytest.mark.slow
def test_inconsistent_winding_is_repaired_on_a_copy(liver_mesh, model):
    faces = np.array(liver_mesh.faces)
    faces[::3] = faces[::3, ::-1]
    before = faces.copy()
    m = el.elastic_model(liver_mesh.vertices, faces)
    np.testing.assert_array_equal(faces, before)
    assert m.node_volumes.sum() == pytest.approx(model.node_volumes.sum(), rel=1e-9)


def test_a_decimated_model_links_vertices_barycentrically(coarse, liver_mesh):
    x = liver_mesh.vertices
    assert coarse.n_nodes < 2000 and (coarse.surface_nodes < 0).mean() > 0.9
    np.testing.assert_allclose(np.asarray(coarse.interp.sum(1)).ravel(), 1.0)
    # affine node fields reach the vertices (nearly) exactly: only the few far vertices are clipped
    r = coarse.surface_displacement(_rigid(coarse.nodes))
    err = np.linalg.norm(r - _rigid(x), axis=1)
    assert np.median(err) < 1e-9 and err.max() < 0.1
    with pytest.raises(ValueError, match="hard constraints"):
        el.extrapolate(coarse, [0, 1, 2], np.zeros((3, 3)), hard=True)
    # soft constraints on a patch: met closely, and the field is smooth across the body
    ids = np.nonzero(x[:, 0] > np.quantile(x[:, 0], 0.7))[0]
    disp = np.tile([0.0, 0.0, 5.0], (len(ids), 1))
    out = el.extrapolate(coarse, ids, disp)
    assert np.abs(out[ids] - disp).mean() < 0.25
    u = np.stack([coarse.nodes, _rigid(coarse.nodes)])
    torch_out = coarse.surface_displacement(torch.from_numpy(u))
    assert torch_out.shape == (2, len(x), 3)
    np.testing.assert_allclose(torch_out.numpy(), coarse.surface_displacement(u))
    np.testing.assert_allclose(torch_out[1].numpy(), coarse.surface_displacement(u[1]))


def test_a_self_intersecting_surface_falls_back_to_decimation(tmp_path, monkeypatch):
    """The SOFA liver has self-intersections TetGen refuses; the decimated surface is accepted."""
    from v2r.io.case import load_mesh

    mesh = load_mesh(data_file("sofa-liver/liver-smooth.obj"), 200.0 / 6.39)
    monkeypatch.chdir(tmp_path)
    m = el.elastic_model(mesh.vertices, mesh.faces)
    assert list(tmp_path.iterdir()) == []  # TetGen's scratch files went elsewhere
    assert (m.surface_nodes < 0).mean() > 0.5 and m.n_nodes > 500
    assert m.node_volumes.sum() == pytest.approx(abs(mesh.volume), rel=0.05)
    u = np.cross([0.0, 0.0, 0.01], m.nodes)
    assert abs(float(m.energy(torch.from_numpy(u)))) < 1e-9


def test_tetgen_refusing_every_size_gives_a_lattice(liver_mesh, monkeypatch):
    """TetGen is asked for the target, then finer and coarser decimations; where it refuses
    them all (as it does real segmented livers after decimation) a lattice model serves."""
    import tetgen

    class Refusing:  # TetGen refusing every surface, as it does a self-intersecting one
        def __init__(self, v, f):
            pass

        def tetrahedralize(self, **kw):
            raise RuntimeError("self-intersection")

    monkeypatch.setattr(tetgen, "TetGen", Refusing)  # the forked child inherits it
    assert len(liver_mesh.vertices) > 2000
    mesh = el.tetrahedralize(liver_mesh.vertices, liver_mesh.faces,
                             el.ElasticSettings(max_surface_vertices=500, coarse_vertices=500))
    assert mesh.method == "lattice" and mesh.why.count("self-intersection") == 5
    assert [int(n) for n in re.findall(r"decimated to (\d+) vertices", mesh.why)] == [500, 1000, 250, 2000, 125]
    assert 0.8 * 550 < len(mesh.nodes) < 1.2 * 550 and len(mesh.tets) > len(mesh.nodes)
    monkeypatch.undo()
    mesh = el.tetrahedralize(liver_mesh.vertices, liver_mesh.faces,
                             el.ElasticSettings(max_surface_vertices=500, coarse_vertices=500))
    assert mesh.method == "tetgen-decimated" and mesh.why == "" and len(mesh.tets) > 0
