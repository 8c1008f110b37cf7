from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from v2r.cli.app import app
from v2r.geometry.mesh import outward_vertex_normals
from v2r.evaluation.metrics import dice, silhouette
from v2r.synth.cases import SynthSettings, synthesize
from v2r.synth.fem import FemSettings, fem_deformation, volume_mesh
from v2r.geometry.transform import umeyama

from conftest import LIVER, data_file


@pytest.fixture(scope="module")
def fem_case(liver_mesh, small_settings):
    return synthesize(liver_mesh, 7, replace(small_settings, deform="fem"))


def _draw(mesh, seed, amplitude=15.0, **kw):
    return fem_deformation(mesh.vertices, mesh.faces, np.random.default_rng(seed), amplitude, FemSettings(**kw))


@pytest.mark.slow
def test_same_seed_same_deformation(liver_mesh, small_settings, fem_case):
    a, b, c = _draw(liver_mesh, 1), _draw(liver_mesh, 1), _draw(liver_mesh, 2)
    np.testing.assert_array_equal(a.displacement, b.displacement)
    assert a.meta == b.meta
    assert not np.allclose(a.displacement, c.displacement)
    again = synthesize(liver_mesh, 7, replace(small_settings, deform="fem"))
    np.testing.assert_array_equal(again.gt.deformed, fem_case.gt.deformed)


def test_fem_ground_truth_renders_onto_the_mask(fem_case):
    faces = fem_case.preop.faces
    for v in fem_case.views:
        sil = silhouette(fem_case.gt.deformed, faces, v.camera)
        assert dice(sil, v.mask, v.valid) >= 0.99


@pytest.mark.slow
def test_fem_amplitude_is_drawn_in_its_range_and_reported(liver_mesh, small_settings, fem_case):
    meta = fem_case.extra["synth"]
    assert meta["deform"] == "fem" and SynthSettings(deform="fem").amplitude_range == (5.0, 30.0)
    rigid = fem_case.gt.transform.apply(liver_mesh.vertices)
    amp = np.linalg.norm(fem_case.gt.deformed - rigid, axis=1).max()
    assert amp == pytest.approx(meta["amplitude_mm"], rel=1e-9)
    assert 5.0 <= amp <= 30.0
    f = meta["fem"]
    assert 0.40 <= f["poisson"] <= 0.49 and 2.0 <= f["young_kpa"] <= 8.0 and f["patches"]
    amps = [synthesize(liver_mesh, s, replace(small_settings, deform="fem", amplitude_mm=(8.0, 9.0)))
            .extra["synth"]["amplitude_mm"] for s in (1, 2)]
    assert all(8.0 <= a <= 9.0 for a in amps)


@pytest.mark.slow
def test_fem_displacement_is_smooth_and_without_rigid_part(liver_mesh):
    x = liver_mesh.vertices
    e = liver_mesh.edges_unique
    length = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    for seed in (0, 1, 2):
        d = _draw(liver_mesh, seed, amplitude=20.0)
        assert np.linalg.norm(d.displacement, axis=1).max() == pytest.approx(20.0)
        step = np.linalg.norm(d.displacement[e[:, 0]] - d.displacement[e[:, 1]], axis=1)
        # neighbours move alike: a few % of the amplitude, and strains (step / edge) below 1
        assert np.percentile(step, 95) < 0.15 * 20.0
        assert (step / length).max() < 1.0
        fit = umeyama(x, x + d.displacement, with_scale=False)
        assert np.degrees(np.arccos(np.clip((np.trace(fit.rotation) - 1) / 2, -1, 1))) < 0.05
        assert np.linalg.norm(fit.translation) < 0.05


@pytest.mark.slow
def test_the_fixed_region_stays_and_the_patches_move(liver_mesh):
    for seed in (0, 3):
        d = _draw(liver_mesh, seed)
        assert d.fixed.sum() > 100 and (d.patch > 0).sum() > 20
        assert not (d.fixed & (d.patch > 0)).any()
        moved = np.linalg.norm(d.raw[d.patch > 0], axis=1).max()
        assert np.linalg.norm(d.raw[d.fixed], axis=1).max() < 1e-9 * moved
        assert moved > 5.0


@pytest.mark.parametrize("pull", [0.0, 1.0])
def test_instruments_press_in_or_lift_out(liver_mesh, pull):
    normals = outward_vertex_normals(liver_mesh.vertices, liver_mesh.faces)
    d = _draw(liver_mesh, 4, patches=(1, 1), pressure_probability=0.0, pull_probability=pull)
    on = d.patch == 1
    along = (d.raw[on] * normals[on]).sum(1).mean()
    assert d.meta["patches"][0]["kind"] == ("pull" if pull else "push")
    assert (along > 0) if pull else (along < 0)


def test_pressure_alone_pushes_the_anterior_surface_in(liver_mesh):
    normals = outward_vertex_normals(liver_mesh.vertices, liver_mesh.faces)
    d = _draw(liver_mesh, 5, patches=(0, 0), pressure_probability=1.0)
    assert d.meta["patches"] == [] and d.meta["pressure_kpa"] > 0
    # the most displaced vertices move into the liver
    top = np.argsort(np.linalg.norm(d.raw, axis=1))[-200:]
    assert (d.raw[top] * normals[top]).sum(1).mean() < 0


def test_the_volume_mesh_keeps_every_vertex_even_when_self_intersecting():
    """Delaunay + inside tests: no TetGen, so the SOFA liver's self-intersections are fine."""
    from v2r.io.case import load_mesh

    mesh = load_mesh(data_file("sofa-liver/liver-smooth.obj"), 200.0 / 6.39)
    nodes, tets, vertex_node = volume_mesh(mesh.vertices, mesh.faces)
    np.testing.assert_array_equal(nodes[: len(mesh.vertices)], mesh.vertices)
    assert (vertex_node >= 0).mean() > 0.99 and len(nodes) > len(mesh.vertices)
    vol = np.abs(np.linalg.det(nodes[tets[:, 1:]] - nodes[tets[:, :1]])).sum() / 6.0
    assert vol == pytest.approx(abs(mesh.volume), rel=0.05)


@pytest.mark.slow
def test_cli_synth_fem(tmp_path):
    out = tmp_path / "f"
    r = CliRunner().invoke(app, ["synth", str(out), "--mesh", str(LIVER), "--seed", "3", "--width", "240",
                                 "--height", "135", "--deform", "fem"])
    assert r.exit_code == 0, r.output
    assert "deformation fem" in r.output
    r = CliRunner().invoke(app, ["check", str(out)])
    assert r.exit_code == 0 and r.output.strip().endswith("ok"), r.output
