import numpy as np
import pytest
from typer.testing import CliRunner

from v2r.cli.app import app
from v2r.evaluation.metrics import dice, silhouette, surface_distances
from v2r.synth.cases import smooth_deformation, synthesize
from v2r.geometry.transform import umeyama

from conftest import LIVER


def test_same_seed_same_case(liver_mesh, small_settings):
    a = synthesize(liver_mesh, 3, small_settings)
    b = synthesize(liver_mesh, 3, small_settings)
    c = synthesize(liver_mesh, 4, small_settings)
    for va, vb in zip(a.views, b.views):
        np.testing.assert_array_equal(va.points, vb.points)
        np.testing.assert_array_equal(va.mask, vb.mask)
    np.testing.assert_array_equal(a.gt.deformed, b.gt.deformed)
    assert not np.array_equal(a.gt.deformed, c.gt.deformed)


def test_true_deformed_mesh_renders_onto_the_mask(small_case):
    """gt/deformed.ply under each view's camera reproduces the mask outside tool pixels."""
    faces = small_case.preop.faces
    for v in small_case.views:
        sil = silhouette(small_case.gt.deformed, faces, v.camera)
        assert v.ignore is not None and not (v.mask & v.ignore).any()
        assert dice(sil, v.mask, ~v.ignore) >= 0.99
        # the tools really hide liver pixels
        assert (sil & v.ignore).sum() > 0


def test_noise_free_points_lie_on_the_deformed_surface(liver_mesh, small_settings):
    from dataclasses import replace

    case = synthesize(liver_mesh, 5, replace(small_settings, noise=False, scale=1.1))
    assert case.gt.transform.scale == pytest.approx(1.1)
    for v in case.views:
        d = surface_distances(v.points_world, case.gt.deformed, case.preop.faces)
        assert d.mean() < 0.01
    # the deformed mesh is the scaled, posed preop plus a deformation of the requested size
    rigid = case.gt.transform.apply(liver_mesh.vertices)
    amp = np.linalg.norm(case.gt.deformed - rigid, axis=1).max() / 1.1
    assert 5.0 - 1e-6 <= amp <= 20.0 + 1e-6


def test_depth_bias_is_what_case_json_reports(liver_mesh, small_settings):
    from dataclasses import replace

    s = replace(small_settings, noise_sigma_mm=(0.0, 0.0), depth_tilt=0.0, outlier_fraction=(0.0, 0.0), occluders=(0, 0))
    case = synthesize(liver_mesh, 8, s)
    clean = synthesize(liver_mesh, 8, replace(s, noise=False))
    for v, vc, n in zip(case.views, clean.views, case.extra["synth"]["depth_noise"]):
        ratio = np.median(v.points[:, 2]) / np.median(vc.points[:, 2])
        assert ratio == pytest.approx(n["scale"], abs=0.5 * n["low_amplitude"] + 2e-3)
        assert n["scale"] != 1.0


def test_smooth_deformation_is_non_rigid_and_bounded(liver_mesh):
    x = liver_mesh.vertices
    d = smooth_deformation(x, np.random.default_rng(0), 12.0)
    assert np.linalg.norm(d, axis=1).max() == pytest.approx(12.0)
    fit = umeyama(x, x + d, with_scale=False)
    # the rigid part was removed: the best rigid fit is (nearly) the identity
    assert np.degrees(np.arccos(np.clip((np.trace(fit.rotation) - 1) / 2, -1, 1))) < 0.05
    assert np.linalg.norm(fit.translation) < 0.05


def test_visible_fraction_follows_the_request(liver_mesh, small_settings):
    from dataclasses import replace

    for target in (0.15, 0.35):
        case = synthesize(liver_mesh, 2, replace(small_settings, visible_fraction=(target, target)))
        assert abs(case.extra["synth"]["visible_fraction"] - target) < 0.06


def test_cli_synth_then_check(tmp_path):
    out = tmp_path / "c"
    r = CliRunner().invoke(app, ["synth", str(out), "--mesh", str(LIVER), "--seed", "1", "--width", "240",
                                 "--height", "135", "--deform", "none", "--occluders", "2", "--depth"])
    assert r.exit_code == 0, r.output
    assert (out / "gt" / "deformed.ply").exists() and (out / "view0" / "depth.npy").exists()
    r = CliRunner().invoke(app, ["check", str(out)])
    assert r.exit_code == 0, r.output
    assert "visible fraction" in r.output and r.output.strip().endswith("ok")
    r = CliRunner().invoke(app, ["synth", str(out), "--mesh", str(LIVER)])
    assert r.exit_code == 2 and "already exists" in r.stderr
    r = CliRunner().invoke(app, ["synth", str(tmp_path / "x"), "--mesh", str(LIVER), "--deform", "wobbly"])
    assert r.exit_code == 2 and "--deform: 'wobbly' is not one of none, smooth, fem, neohookean" in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("deform", ["smooth", "fem", "neohookean"])
def test_vertices_on_no_face_do_not_size_the_drawn_deformation(liver_mesh, small_settings, deform):
    """100 vertices 5 m away on no face had sized the deformation by their box: the smooth
    pushes' widths, the instruments' radii (the neo-Hookean press found no room for one and
    the FEM fell back to a pressure) and the rigid part removed. The surface's own
    deformation is drawn as without them."""
    from dataclasses import replace

    import trimesh

    v, f = np.asarray(liver_mesh.vertices), np.asarray(liver_mesh.faces)
    far = trimesh.Trimesh(np.concatenate([v, v[:100] + [5000.0, 0.0, 0.0]]), f, process=False)
    s = replace(small_settings, deform=deform, targets=0)

    def deformation(case):
        return case.gt.transform.inverse().apply(case.gt.deformed)[: len(v)] - v

    clean, doubtful = synthesize(liver_mesh, 5, s), synthesize(far, 5, s)
    np.testing.assert_allclose(deformation(doubtful), deformation(clean), atol=1e-6)
    assert doubtful.extra["synth"]["amplitude_mm"] == pytest.approx(clean.extra["synth"]["amplitude_mm"])
    if deform != "smooth":
        assert doubtful.extra["synth"]["fem"]["patches"] == clean.extra["synth"]["fem"]["patches"]
