"""v2r.geometry.volume and v2r.runtime.contained: volume meshes that build on every surface, native aborts contained.

The corpus is real-segmentation-like output (tests/data/awkward-livers, made by
benchmarks/awkward_livers.py: marching cubes of a CT-like label volume with thin lobes,
near-touching parts and vessel tunnels, lightly smoothed and decimated to ~4000 vertices),
on which TetGen refuses every decimation of the elastic model, and the hand-made defects of
issue 31 made from the shipped liver.
"""

from __future__ import annotations

import ctypes
import os
import time

import numpy as np
import pytest
import trimesh

from benchmarks.awkward_livers import defects, genus
from conftest import CASES, data_file
from v2r.nonrigid import elastic
from v2r.geometry import volume
from v2r.runtime.contained import NativeFailure, run_contained
from v2r.io.plausibility import check_mesh

CORPUS = ("segmented-02.ply", "segmented-03.ply", "segmented-06.ply")


def _mesh(name):
    m = trimesh.load(data_file(f"awkward-livers/{name}"), process=False)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _double_free():
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    p = ctypes.c_void_p(libc.malloc(64))
    libc.free(p)
    libc.free(p)  # glibc aborts the process: "free(): double free detected"
    return "survived"


# ---------------------------------------------------------------- containment

def test_a_native_abort_in_the_child_is_one_failure_here():
    assert run_contained(np.add, 2, 3) == 5
    with pytest.raises(NativeFailure, match=r"^TetGen: aborted \(SIGABRT\)$"):
        run_contained(_double_free, what="TetGen")
    with pytest.raises(NativeFailure, match="aborted"):
        run_contained(os.abort)
    assert run_contained(np.multiply, 2, 3) == 6  # this process and its heap are fine


def test_a_hung_or_raising_child_is_one_failure_here(tmp_path, monkeypatch):
    t = time.perf_counter()
    with pytest.raises(NativeFailure, match="no answer within 1 s"):
        run_contained(time.sleep, 30, timeout_s=1.0)
    assert time.perf_counter() - t < 10
    with pytest.raises(NativeFailure, match=r"^x: ValueError: invalid literal"):
        run_contained(int, "nope", what="x")
    monkeypatch.chdir(tmp_path)
    run_contained(lambda: open("_skipped.node", "w").close())  # TetGen's scratch files go elsewhere
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- the corpus

@pytest.mark.parametrize("name", [CORPUS[0], *(pytest.param(n, marks=pytest.mark.slow) for n in CORPUS[1:])])
def test_segmented_livers_get_both_volume_meshes(name):
    v, f = _mesh(name)
    comps, chi, g = genus(v, f)
    assert chi <= 0 or comps > 1  # handles (or an open export): what real segmentations are
    coarse = volume.coarse_mesh(v, f, 300)
    # TetGen refuses every decimation of these surfaces: the corpus reproduces issue 31's failure
    assert coarse.method == "lattice" and coarse.why.count("self-intersections") == 4, coarse.why  # 300, 600, 150, 1200
    assert 0.8 * 330 < len(coarse.nodes) < 1.2 * 330
    k, vols = elastic.assemble_stiffness(coarse.nodes, coarse.tets)
    link, _ = elastic.surface_link(v, coarse.nodes, coarse.tets)
    assert vols.min() > 0 and np.allclose(np.asarray(link.sum(1)).ravel(), 1.0)
    # every preop vertex lies inside the lattice: linked by interpolation, never clipped
    assert (link.data >= -1e-9).all()
    # rigid motions cost no energy; the body is one piece (no free-floating part)
    u = np.cross([0.0, 0.0, 0.01], coarse.nodes).ravel()
    assert abs(u @ (k @ u)) < 1e-8 * abs(k).max()
    assert volume._largest_body(coarse.tets, np.ones(len(coarse.tets)))[1] == ()
    exact = volume.exact_mesh(v, f)
    assert np.array_equal(exact.nodes[: len(v)], v) and len(exact.tets) > len(v)


def test_a_full_resolution_surface_is_filled_from_a_coarse_mesh(liver_mesh, monkeypatch):
    """Above EXACT_MAX_VERTICES the outputs' mesh keeps every preop vertex as its first nodes
    and fills the volume from the coarse mesh (TetGen -Y on the surface itself makes ~6 tets a
    face); Δ inside is still P1 (a linear field is reproduced) and the vertices keep their own."""
    from v2r.nonrigid import deformation
    from v2r.geometry.transform import Similarity

    v, f = np.asarray(liver_mesh.vertices), np.asarray(liver_mesh.faces)
    exact = volume.exact_mesh(v, f)
    assert exact.method == "tetgen"
    monkeypatch.setattr(volume, "EXACT_MAX_VERTICES", 2000)
    monkeypatch.setattr(volume, "INSIDE_VERTICES", 800)
    filled = volume.exact_mesh(v, f)
    assert filled.method == "coarse-inside"
    assert np.array_equal(filled.nodes[: len(v)], v) and filled.tets.min() >= len(v)
    assert len(filled.tets) < 0.5 * len(exact.tets)
    assert len(deformation._volume_key(v, f, 1.5, 1.0)[2]) == 5  # its own cache entry

    def linear(p):
        return p @ np.array([[0.02, 0.0, 0.01], [0.0, -0.03, 0.0], [0.01, 0.0, 0.02]]) + [1.0, 2.0, 3.0]

    monkeypatch.setattr(deformation, "volume_mesh", lambda *a: (filled.nodes, filled.tets))
    d = deformation.VolumeDeformation.build(v, f, Similarity(1.0, np.eye(3), np.zeros(3)), linear)
    inner = filled.nodes[len(v):][::7]
    inside = deformation._Surface(v, f).query(inner)[3]
    got, outside = d.displacement_at(inner[inside])
    np.testing.assert_allclose(got, linear(inner[inside]), atol=1e-6)
    np.testing.assert_allclose(d.at_nodes(slice(0, len(v))).displacement, linear(v), atol=1e-12)


def test_the_lattice_fills_the_liver(liver_mesh):
    v, f = np.asarray(liver_mesh.vertices), np.asarray(liver_mesh.faces)
    nodes, tets, notes = volume.lattice_mesh(v, f, spacing=8.0)
    vol = np.abs(np.linalg.det(nodes[tets[:, 1:]] - nodes[tets[:, :1]])).sum() / 6
    # inside plus the shell of cells the surface passes through: a little more than the liver
    assert notes == () and 1.0 < vol / abs(liver_mesh.volume) < 1.4
    assert np.allclose(vol, (len(tets) / 6) * 8.0**3)  # six tets fill each cube exactly


# ---------------------------------------------------------------- hand-made defects

@pytest.fixture(scope="module")
def defect_meshes():
    m = trimesh.load(CASES / "p2ilf-rigid" / "preop.ply", process=False)
    return defects(np.asarray(m.vertices), np.asarray(m.faces))


@pytest.mark.slow
def test_every_defect_gets_both_volume_meshes(defect_meshes, monkeypatch):
    monkeypatch.setattr(volume, "TETGEN_TIMEOUT_S", 3.0)  # the fold hangs TetGen
    for name, (v, f) in defect_meshes.items():
        coarse = volume.coarse_mesh(v, f, 300)
        assert len(coarse.tets) > 100 and coarse.method in ("tetgen-decimated", "lattice"), name
        exact = volume.exact_mesh(v, f)
        assert np.array_equal(exact.nodes[: len(v)], v) and exact.tets.max() < len(exact.nodes), name
        if name == "fold":
            assert coarse.method == "lattice" and "no answer within" in coarse.why
        if name in ("floating-island", "two-large-components"):
            assert any("separate bodies" in n for n in coarse.notes), (name, coarse.notes)


def test_doubtful_geometry_is_a_warning(defect_meshes, liver_mesh):
    v, f = defect_meshes["floating-island"]
    (w,) = check_mesh("preop.ply", v, f)
    assert "1 floating piece(s)" in w and "up to 16 mm outside" in w
    v, f = defect_meshes["two-large-components"]
    (w,) = check_mesh("preop.ply", v, f)
    assert w.startswith("preop.ply: 2 large separate surface pieces")
    v, f = defect_meshes["triangle-soup"]  # one piece once its corners are merged
    assert check_mesh("preop.ply", v, f) == []
    assert check_mesh("preop.ply", np.asarray(liver_mesh.vertices), np.asarray(liver_mesh.faces)) == []
    for name in CORPUS:
        assert check_mesh(name, *_mesh(name)) == []


# ---------------------------------------------------------------- every shipped pipeline

@pytest.mark.slow
def test_every_shipped_pipeline_registers_a_segmented_liver(tmp_path):
    """The liver of highest genus in the corpus, as a small synthetic case, through ``v2r
    register`` with each user pipeline: exit 0 and complete outputs, where today's default
    ended in TetGen's traceback."""
    import json

    from typer.testing import CliRunner

    from v2r.io.case import save_case
    from v2r.cli.app import app
    from v2r.synth.cases import SynthSettings, synthesize

    v, f = _mesh("segmented-06.ply")
    assert genus(v, f)[2] >= 6
    case = tmp_path / "case"
    save_case(synthesize(trimesh.Trimesh(v, f, process=False), 3, SynthSettings(width=320, height=180, occluders=(1, 1), max_points=3000)), case)
    for pipeline in ("tto", "rigid", "amortized", "amortized-tto"):
        out = tmp_path / pipeline
        res = CliRunner().invoke(app, ["register", str(case), "--pipeline", pipeline, "--out", str(out),
                                       "--threads", "1", "--quiet"])
        assert res.exit_code == 0 and "Traceback" not in res.output, (pipeline, res.output)
        r = json.loads((out / "result.json").read_text())
        assert (out / "warped.ply").is_file() and (out / "deformation.npz").is_file(), pipeline
        if pipeline == "tto":
            assert r["extra"]["elastic_icp"]["volume_model"]["method"] == "lattice"


def test_far_unreferenced_vertices_do_not_widen_what_synth_draws(defect_meshes):
    """`v2r synth` on a preop with vertices 5 m away drew its subsurface targets in their box
    and found none inside ("found only 0 points"): the box is the surface's."""
    from v2r.synth.cases import interior_targets

    v, f = defect_meshes["far-unreferenced"]
    t = interior_targets(v, f, np.random.default_rng(0))
    used = v[np.unique(f)]
    assert t.shape == (64, 3) and (t >= used.min(0)).all() and (t <= used.max(0)).all()


def test_far_unreferenced_vertices_do_not_size_the_networks_voxels(small_case):
    """The amortized modes ended in "knn_graph needs more than k = 16 points, got 7" on a
    preop with vertices 5 m away: its voxels were sized by their box. They are the surface's."""
    from dataclasses import replace

    from v2r.amortized.inputs import prepare_inputs

    v, f = np.asarray(small_case.preop.vertices), np.asarray(small_case.preop.faces)
    far = trimesh.Trimesh(np.concatenate([v, v[:100] + [5000.0, 0.0, 0.0]]), f, process=False)
    clean, doubtful = prepare_inputs(small_case), prepare_inputs(replace(small_case, preop=far))
    assert doubtful.voxel_mm == clean.voxel_mm and len(doubtful.model_points) == len(clean.model_points)
    np.testing.assert_array_equal(doubtful.centre, clean.centre)
