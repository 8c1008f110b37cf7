"""v2r.nonrigid.deformation: the volume deformation that v2r warp, the exports and target evaluation share."""

from dataclasses import replace

import numpy as np
import pytest

from v2r.nonrigid.deformation import OUTSIDE_WARN_MM, VolumeDeformation, volume_mesh
from v2r.errors import InputError
from v2r.geometry.transform import Similarity, rotation_from_axis_angle

TF = Similarity(1.05, rotation_from_axis_angle(np.array([0.3, -0.2, 0.5])), np.array([10.0, -20.0, 150.0]))


def _interior_points(vd, n, seed=0):
    """Random points inside random tets (barycentric combinations of their corners)."""
    rng = np.random.default_rng(seed)
    tet = vd.tets[rng.integers(len(vd.tets), size=n)]
    w = rng.dirichlet(np.ones(4), n)
    return (vd.nodes[tet] * w[:, :, None]).sum(1)


@pytest.fixture(scope="module")
def affine(liver_mesh):
    a = np.array([[0.02, -0.01, 0.03], [0.0, 0.015, -0.02], [0.01, 0.0, -0.01]])

    def field(p):
        return np.asarray(p) @ a.T + np.array([1.0, -2.0, 0.5])
    return VolumeDeformation.build(liver_mesh.vertices, liver_mesh.faces, TF, field), field


def test_volume_mesh_keeps_every_surface_vertex_and_triangle(liver_mesh):
    v, f = np.asarray(liver_mesh.vertices), np.asarray(liver_mesh.faces)
    nodes, tets = volume_mesh(v, f)
    np.testing.assert_array_equal(nodes[: len(v)], v)
    assert len(nodes) > len(v) + 1000  # interior nodes, not just the surface
    # The boundary triangles of the tets are exactly the preop triangles (TetGen -Y).
    faces = np.sort(tets[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]].reshape(-1, 3), 1)
    uniq, count = np.unique(faces, axis=0, return_counts=True)
    assert {tuple(t) for t in uniq[count == 1]} == {tuple(t) for t in np.sort(f, 1)}


def test_p1_reproduces_an_affine_field_inside_and_on_the_surface(affine, liver_mesh):
    vd, field = affine
    pts = _interior_points(vd, 3000)
    w = vd.warp(pts)
    np.testing.assert_allclose(w.displacement, field(pts), atol=1e-9)
    np.testing.assert_allclose(w.points, TF.apply(pts + field(pts)), atol=1e-8)
    assert w.warning() is None and (w.outside_mm == 0).all()
    v = np.asarray(liver_mesh.vertices)
    np.testing.assert_allclose(vd.apply(v), TF.apply(v + field(v)), atol=1e-5)


def test_outside_points_follow_the_nearest_surface_point_and_warn(affine, liver_mesh):
    vd, field = affine
    v = np.asarray(liver_mesh.vertices)
    from v2r.geometry.mesh import outward_vertex_normals

    n = outward_vertex_normals(v, np.asarray(liver_mesh.faces))
    idx = np.arange(0, len(v), 400)
    out = v[idx] + 5.0 * n[idx]
    w = vd.warp(out)
    assert w.outside_mm.min() > 1.0 and w.outside_mm.max() <= 5.0 + 1e-3
    msg = w.warning()
    assert msg.startswith(f"{len(idx)} of {len(idx)} points lie outside the preop volume") and "mm" in msg
    # Δ is that of the surface beneath: continuous across the surface, and far from exploding.
    near = vd.displacement_at(v[idx] + 1e-3 * n[idx])[0]
    np.testing.assert_allclose(near, field(v[idx]), atol=1e-3)
    assert np.abs(w.displacement - field(v[idx])).max() < 0.5
    # A point a hair outside does not count in the warning.
    assert vd.warp(v[idx] + 0.5 * OUTSIDE_WARN_MM * n[idx]).warning() is None


def test_save_load_round_trip_and_bad_files(affine, tmp_path):
    vd, _ = affine
    vd.save(tmp_path / "d.npz")
    back = VolumeDeformation.load(tmp_path / "d.npz")
    pts = _interior_points(vd, 200, seed=1)
    np.testing.assert_array_equal(back.apply(pts), vd.apply(pts))
    with pytest.raises(InputError, match="missing"):
        VolumeDeformation.load(tmp_path / "none.npz")
    (tmp_path / "bad.npz").write_text("not a zip")
    with pytest.raises(InputError, match="not a v2r deformation file"):
        VolumeDeformation.load(tmp_path / "bad.npz")


def test_rigid_registration_has_zero_displacement(liver_mesh):
    vd = VolumeDeformation.build(liver_mesh.vertices, liver_mesh.faces, TF)
    pts = _interior_points(vd, 100)
    np.testing.assert_allclose(vd.apply(pts), TF.apply(pts), atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["siren", "nodes"])
def test_tto_field_is_carried_inside(small_case, kind):
    """The trained deformation evaluated directly (TTOResult.displacement_at) against the volume
    mesh: exact at the vertices and nodes, within the P1 error between them."""
    from v2r.pipeline import load_pipeline
    from v2r.tto import fit_tto

    s = replace(load_pipeline("tto").tto, max_points=1500, obs_points=800, resolution=96, warmup_iters=5, iters=20,
                patience=1000, elastic_vertices=600, deformation=kind)
    r = fit_tto(small_case, small_case.gt.transform, s, seed=0)
    np.testing.assert_allclose(r.displacement_at(small_case.preop.vertices), r.displacement, atol=1e-5)
    vd = VolumeDeformation.build(small_case.preop.vertices, small_case.preop.faces, r.transform, r.displacement_at)
    assert np.abs(vd.apply(small_case.preop.vertices) - r.warped).max() < 0.01
    inner = vd.nodes[len(small_case.preop.vertices):]
    np.testing.assert_allclose(vd.apply(inner), r.transform.apply(inner + r.displacement_at(inner)), atol=1e-6)
    pts = _interior_points(vd, 500, seed=2)
    err = np.linalg.norm(vd.displacement_at(pts)[0] - r.displacement_at(pts), axis=1)
    size = np.linalg.norm(r.displacement_at(pts), axis=1).max()
    assert err.mean() < 0.25 * size and np.isfinite(err).all()


@pytest.mark.slow
def test_cpd_field_reproduces_its_vertices(small_case):
    from v2r.evaluation.peers import CPDSettings, fit_cpd_field

    r = fit_cpd_field(small_case, small_case.gt.transform, CPDSettings(max_points=300, max_iterations=10))
    v = np.asarray(small_case.preop.vertices)
    np.testing.assert_allclose(small_case.gt.transform.apply(v + r.displacement_at(v)), r.warped, atol=1e-8)


def test_target_tre_through_the_volume_deformation(affine):
    from v2r.evaluation.metrics import target_tre

    vd, field = affine
    targets = _interior_points(vd, 50, seed=3)
    true = TF.apply(targets + field(targets))
    t = target_tre(vd.apply(targets), true)
    assert t["targets"] == 50 and t["target_tre_max_mm"] < 1e-6
    shifted = target_tre(vd.apply(targets), true + [3.0, 4.0, 0.0])
    assert shifted["target_tre_mean_mm"] == pytest.approx(5.0) and shifted["target_tre_p95_mm"] == pytest.approx(5.0)
    with pytest.raises(ValueError):
        target_tre(true[:3], true)


def test_lattice_fallback_keeps_the_surface_exact(liver_mesh, monkeypatch, affine):
    """A surface TetGen refuses gets a lattice of tets after the vertices: the vertices still
    map exactly (through the triangles) and the lattice's nodes inside carry their own values."""
    import v2r.geometry.volume as vol
    from v2r.io import cache

    _, field = affine

    def refuse(*a):
        raise RuntimeError("The input surface mesh contain self-intersections.")

    monkeypatch.setattr(vol, "_tetgen_exact", refuse)
    cache.clear_memory()
    with cache.use(None):  # neither memory nor disk may hand back TetGen's mesh
        vd = VolumeDeformation.build(liver_mesh.vertices, liver_mesh.faces, TF, field)
    cache.clear_memory()
    v = np.asarray(liver_mesh.vertices)
    np.testing.assert_allclose(vd.apply(v), TF.apply(v + field(v)), atol=1e-5)
    inner = vd.nodes[len(v):]
    delta, outside = vd.displacement_at(inner)
    inside = outside == 0
    assert inside.sum() > 100 and vd.tets.min() >= len(v)  # the lattice's tets leave the vertices to the triangles
    np.testing.assert_allclose(delta[inside], field(inner[inside]), atol=1e-9)
