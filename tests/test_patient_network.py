"""v2r.amortized.patient*: the patient network trained on simulations of one liver (issue 33).

A tiny training (two simulated cases, a few steps, a tiny network) on the shipped liver runs,
resumes where an interrupted run stopped with the same network, gives the same network from
the same seed (one torch thread), is stored in the patient cache and picked up by the
amortized mode; without it the mode warns that its network was not trained for this liver,
and result.json names the network either way.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from v2r.io import cache
from v2r.amortized.patient import PatientNetSettings, elastic_modes
from v2r.geometry.sampling import farthest_samples
from v2r.amortized.patient_store import patient_network, train_into_cache, training_warnings
from v2r.amortized.patient_settings import PatientTrainSettings
from v2r.amortized.patient_training import train_patient
from v2r.cli.app import app

TINY = PatientTrainSettings(net=PatientNetSettings(samples=32, modes=4, point_hidden=8, point_out=4, hidden=16),
                            cases=2, val_cases=1, steps=4, batch=4, val_every=2, checkpoint_every=1,
                            loss_vertices=64, obs_points=500, views=1)


def _weights(net) -> dict:
    return net.weights


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def tiny_run(liver_mesh, tmp_path_factory):
    """One tiny training in a run folder: (network, record, folder)."""
    folder = tmp_path_factory.mktemp("patient") / "run"
    net, rec = train_patient(liver_mesh.vertices, liver_mesh.faces, TINY, folder)
    return net, rec, folder


def test_modes_and_samples_are_the_elastic_models(liver_mesh):
    from v2r.nonrigid.elastic_icp import ElasticICPSettings, preop_items

    model = preop_items(np.asarray(liver_mesh.vertices), np.asarray(liver_mesh.faces), ElasticICPSettings())[0]
    modes = elastic_modes(model, 5)
    assert modes.shape == (5, model.n_nodes, 3)
    at = np.stack([np.asarray(model.interp @ m) for m in modes])
    np.testing.assert_allclose(np.linalg.norm(at, axis=2).max(1), 1.0, rtol=1e-9)
    # no mode moves the liver rigidly: each is (mass-)orthogonal to the translations
    w = np.repeat(model.node_volumes, 1)[:, None]
    assert np.abs((modes * w).sum(1)).max() < 1e-6 * np.abs(modes * w).sum(1).max() + 1e-9
    idx = farthest_samples(np.asarray(liver_mesh.vertices), 50)
    assert len(np.unique(idx)) == 50


@pytest.mark.slow
def test_tiny_training_runs_and_writes_its_curve(tiny_run):
    net, rec, folder = tiny_run
    assert rec.steps_done == TINY.steps and not rec.stopped_by_clock
    assert [int(r[0]) for r in rec.curve] == [0, 2, 4]
    assert all(np.isfinite(r[2]) and r[2] > 0 for r in rec.curve)
    lines = (folder / "curve.csv").read_text().splitlines()
    assert lines[0].startswith("step,") and len(lines) == 1 + len(rec.curve)
    assert (folder / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(list((folder / "cases").glob("*.npz"))) == TINY.cases + TINY.val_cases


@pytest.mark.slow
def test_same_seed_same_network_and_resume_is_exact(tiny_run, liver_mesh, tmp_path):
    net, _, folder = tiny_run
    # the same seed in a fresh folder (its simulated cases copied, to save their time): the same weights
    again = tmp_path / "again"
    shutil.copytree(folder / "cases", again / "cases")
    other, _ = train_patient(liver_mesh.vertices, liver_mesh.faces, TINY, again)
    assert _same(_weights(net), _weights(other))
    # a run interrupted after step 3 resumes from its checkpoint and ends with the same network
    cut = tmp_path / "cut"
    shutil.copytree(folder / "cases", cut / "cases")

    def stop(stage, step, total, info):
        if stage == "train" and step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_patient(liver_mesh.vertices, liver_mesh.faces, TINY, cut, progress=stop)
    resumed, rec = train_patient(liver_mesh.vertices, liver_mesh.faces, TINY, cut)
    assert rec.resumed_from == 3
    assert _same(_weights(net), _weights(resumed))
    # another seed: another network
    seeded, _ = train_patient(liver_mesh.vertices, liver_mesh.faces, dataclasses.replace(TINY, seed=1), None)
    assert not _same(_weights(net), _weights(seeded))


def test_a_network_no_step_improved_is_said_to_correct_nothing():
    """A training whose best validation is its untrained step 0 (a budget too short for this
    liver: `--minutes 6` measured so on the press livers) is a warning, as a run the clock
    stopped is; a network that learnt is not."""
    meta = {"stopped_by_clock": False, "steps_done": 1500, "best_step": 0, "best_val_mm": 7.04, "seed_val_mm": 7.04}
    (w,) = training_warnings(meta, 1500)
    assert "no step of the 1500 improved" in w and "7.04 mm" in w and "--minutes" in w
    assert training_warnings(dict(meta, best_step=3750, best_val_mm=5.98, seed_val_mm=8.83), 7500) == []
    both = training_warnings(dict(meta, stopped_by_clock=True, steps_done=40), 1500)
    assert len(both) == 2 and "step 40 of 1500" in both[0]
    assert training_warnings(dict(meta, steps_done=0), 0) == []  # nothing trained: nothing to say of its steps


def test_inference_in_numpy_is_the_modules_forward():
    """The registration runs the trained weights in numpy (no torch import): the same outputs
    as the torch module's, to float32 rounding."""
    from v2r.amortized.patient import FEATURES, forward
    from v2r.amortized.patient_net import PatientNet

    s = PatientNetSettings(samples=16, modes=3, point_hidden=8, point_out=4, hidden=16)
    torch.manual_seed(0)
    net = PatientNet(s).eval()
    for p in net.parameters():
        torch.nn.init.normal_(p)
    f = np.random.default_rng(0).normal(size=(s.samples, FEATURES)).astype(np.float32)
    with torch.no_grad():
        want = net(torch.from_numpy(f)[None])[0].numpy()
    got = forward({k: v.numpy() for k, v in net.state_dict().items()}, f)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3 * np.abs(want).max())


def test_a_candidate_the_network_corrected_beyond_its_training_comes_last():
    """The data pick among the candidates the network turned within its training range; the
    others only when none is (each group by its fit)."""
    from v2r.amortized.patient_register import candidate_order

    assert candidate_order([3.1, 2.4], [10.2, 17.4], 12.0) == [0, 1]
    assert candidate_order([3.1, 2.4, 2.9], [10.2, 17.4, 3.0], 12.0) == [2, 0, 1]
    assert candidate_order([3.1, 2.4], [20.0, 17.4], 12.0) == [1, 0]


@pytest.mark.slow
def test_a_gross_seed_is_flagged_not_returned_silently(tiny_run, small_case):
    """A seed 30 deg off the truth: the patient fit says so (low-confidence doubts)."""
    from v2r.amortized.patient_register import patient_fit
    from v2r.rigid.seed import seed_from
    from v2r.geometry.transform import turned_about

    net, _, _ = tiny_run
    truth = small_case.gt.transform
    centre = np.asarray(small_case.preop.vertices).mean(0)
    good = patient_fit(small_case, net, seed_from(small_case, truth, refine=False))
    bad = patient_fit(small_case, net, seed_from(small_case, turned_about(truth, np.radians([0, 30, 0]), centre),
                                                 refine=False))
    assert bad.doubts and bad.record["fit_mm"] > good.record["fit_mm"]
    assert bad.transform.scale == 1.0


@pytest.mark.slow
def test_cache_holds_it_and_amortized_uses_it(liver_mesh, small_case, tmp_path):
    from v2r.pipeline import load_pipeline, register

    store = cache.Cache(tmp_path / "cache")
    pipe = load_pipeline("amortized")
    cache.clear_memory()
    with cache.use(store):
        assert patient_network(small_case.preop.vertices, small_case.preop.faces) is None
        shipped = register(small_case, pipe, 0)
        trained = train_into_cache(liver_mesh.vertices, liver_mesh.faces, TINY)
        assert trained.status == "miss" and (trained.folder / "curve.csv").is_file()
        assert trained.folder.parent == store.root
        cache.clear_memory()
        assert train_into_cache(liver_mesh.vertices, liver_mesh.faces, TINY).status == "hit"
        cache.clear_memory()
        found = patient_network(small_case.preop.vertices, small_case.preop.faces)
        assert found is not None and found.key == trained.network.key
        patient = register(small_case, pipe, 0)
    assert shipped.extra["amortized"]["network"]["which"] == "shipped"
    assert any("not trained for this liver" in w for w in shipped.warnings)
    net = patient.extra["amortized"]["network"]
    assert net["which"] == "patient" and net["key"] == trained.network.key
    assert not any("not trained for this liver" in w for w in patient.warnings)
    assert patient.transform.scale == 1.0  # metric, as the default's
    assert "patient_network" in patient.timings
    cache.clear_memory()


@pytest.mark.slow
def test_prepare_train_network_then_register_names_it(tmp_path):
    """The CLI: ``v2r prepare --train-network`` reports its curve; ``register --mode amortized``
    names the patient network in result.json; without one it warns on stderr and in result.json."""
    from conftest import CASES

    case = CASES / "p2ilf-deformed"
    runner = CliRunner()
    root = tmp_path / "cache"
    out = tmp_path / "shipped"
    res = runner.invoke(app, ["register", str(case), "--mode", "amortized", "--cache", str(root), "--out", str(out),
                              "--threads", "1", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "not trained for this liver" in res.stderr
    r = json.loads((out / "result.json").read_text())
    assert r["extra"]["amortized"]["network"]["which"] == "shipped"
    assert any("not trained for this liver" in w for w in r["warnings"])
    cache.clear_memory()
    res = runner.invoke(app, ["prepare", str(case / "preop.ply"), "--pipeline", "amortized", "--cache", str(root),
                              "--train-network", "--minutes", "0.1", "--steps", "3", "--workers", "1", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "patient network (miss)" in res.stdout and "validation curve:" in res.stdout
    curve = Path(res.stdout.split("validation curve: ")[1].split(" ")[0])
    assert curve.name == "curve.png" and curve.is_file() and curve.parent.parent == root
    cache.clear_memory()
    out = tmp_path / "patient"
    res = runner.invoke(app, ["register", str(case), "--mode", "amortized", "--cache", str(root), "--out", str(out),
                              "--threads", "1", "--quiet"])
    assert res.exit_code == 0, res.output
    assert "not trained for this liver" not in res.stderr
    r = json.loads((out / "result.json").read_text())
    assert r["extra"]["amortized"]["network"]["which"] == "patient"
    assert r["transform"]["scale"] == 1.0
    cache.clear_memory()
    # the patient path runs in numpy: neither patient mode imports torch (1.5-2 s of a command)
    for pipeline in ("amortized", "amortized-tto"):
        out = tmp_path / f"no-torch-{pipeline}"
        probe = ("import atexit, sys\n"
                 "atexit.register(lambda: print('torch imported:', 'torch' in sys.modules))\n"
                 f"sys.argv = ['v2r', 'register', {str(case)!r}, '--pipeline', {pipeline!r}, '--cache', {str(root)!r},"
                 f" '--out', {str(out)!r}, '--threads', '1', '--quiet']\n"
                 "from v2r.cli.console import main\nmain()\n")
        done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        assert "torch imported: False" in done.stdout, (pipeline, done.stdout)
        r = json.loads((out / "result.json").read_text())
        assert r["extra"]["amortized"]["network"]["which"] == "patient"
        assert r["extra"]["rigid_seed"]["method"] != "network"
    # with a patient network the FPFH seed can be replaced: the previous result as the start
    prev = tmp_path / "patient" / "result.json"
    res = runner.invoke(app, ["register", str(case), "--mode", "amortized", "--cache", str(root), "--init", str(prev),
                              "--out", str(tmp_path / "from-prev"), "--threads", "1", "--quiet"])
    assert res.exit_code == 0, res.output
    r = json.loads((tmp_path / "from-prev" / "result.json").read_text())
    assert r["extra"]["rigid_seed"]["method"] == "init" and r["extra"]["amortized"]["network"]["which"] == "patient"
    # and `v2r bench --cache` runs it too, from the true pose
    cache.clear_memory()
    res = runner.invoke(app, ["bench", str(case), "--pipeline", "amortized", "--init", "truth", "--cache", str(root),
                              "--threads", "1", "--quiet", "--out", str(tmp_path / "bench")])
    assert res.exit_code == 0, res.output
    r = json.loads((tmp_path / "bench" / "cases" / case.name / "amortized" / "result.json").read_text())
    assert r["extra"]["rigid_seed"]["method"] == "truth" and r["extra"]["amortized"]["network"]["which"] == "patient"
    # the shipped network's matches are the search itself: --init is refused in one line, before any output
    cache.clear_memory()
    res = runner.invoke(app, ["register", str(case), "--mode", "amortized", "--no-cache", "--init", str(prev),
                              "--out", str(tmp_path / "refused"), "--threads", "1", "--quiet"])
    assert res.exit_code == 2 and "--init replaces the rigid search" in res.stderr, res.output
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "refused" / "result.json").exists()
    cache.clear_memory()


@pytest.mark.slow
def test_compare_shows_both_networks(small_case_dir, small_case, tmp_path, monkeypatch):
    """With a patient network in the (default, or ``--cache``'s) patient cache for the case's
    preop, ``v2r compare`` runs the amortized mode with it and with the shipped network, as two rows."""
    root = tmp_path / "default-cache"
    monkeypatch.setenv("V2R_CACHE", str(root))
    case = tmp_path / "cases" / "one"
    shutil.copytree(small_case_dir, case)
    cache.clear_memory()
    with cache.use(cache.Cache(root)):
        train_into_cache(small_case.preop.vertices, small_case.preop.faces, TINY)
    cache.clear_memory()
    res = CliRunner().invoke(app, ["compare", str(case.parent), "--methods", "amortized", "--no-isolate",
                                   "--out", str(tmp_path / "cmp")])
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "cmp" / "results.json").read_text())["rows"]
    assert sorted(r["method"] for r in rows) == ["amortized", "amortized (patient network)"]
    assert all("error" not in r for r in rows)
    table = (tmp_path / "cmp" / "table.md").read_text()
    assert "| amortized (patient network) |" in table
    # --cache names the patient cache in place of the default, both ways round
    monkeypatch.setenv("V2R_CACHE", str(tmp_path / "empty-default"))
    for where, expect in ((root, ["amortized", "amortized (patient network)"]), (tmp_path / "empty", ["amortized"])):
        cache.clear_memory()
        out = tmp_path / f"cmp-{where.name}"
        res = CliRunner().invoke(app, ["compare", str(case.parent), "--methods", "amortized", "--no-isolate",
                                       "--cache", str(where), "--out", str(out)])
        assert res.exit_code == 0, res.output
        rows = json.loads((out / "results.json").read_text())["rows"]
        assert sorted(r["method"] for r in rows) == expect, where
        assert all("error" not in r for r in rows)
    cache.clear_memory()


@pytest.mark.parametrize("workers", [1, 2])
def test_a_draw_the_simulation_cannot_realise_is_redrawn_and_never_a_traceback(liver_mesh, monkeypatch, workers):
    """A simulated case whose draw fails is drawn again from a seed of its own (the others
    keep theirs); one that fails every time is one InputError line, in a pool too."""
    from v2r.amortized import patient_training as pt
    from v2r.errors import InputError

    real = pt.simulate_case

    def flaky(vertices, faces, seed, *rest):
        if list(seed)[-1] == 1 and len(seed) == 3:  # case 1's first draw
            raise ValueError("no surface left to load")
        return real(vertices, faces, seed, *rest)

    monkeypatch.setattr(pt, "simulate_case", flaky)
    s = dataclasses.replace(TINY, cases=2)
    cases = pt.simulated_cases(liver_mesh.vertices, liver_mesh.faces, s, "train", 2, None, workers)
    again = real(liver_mesh.vertices, liver_mesh.faces, [s.seed, 1, 1, 1], "fem", s.views, s.obs_points,
                 (s.sim_width, s.sim_height))
    assert np.array_equal(cases[1]["target"], again["target"])  # the redraw, from its own seed
    assert np.array_equal(cases[0]["target"], real(liver_mesh.vertices, liver_mesh.faces, [s.seed, 1, 0], "smooth",
                                                   s.views, s.obs_points, (s.sim_width, s.sim_height))["target"])

    def broken(*a, **k):
        raise ValueError("no surface left to load")

    monkeypatch.setattr(pt, "simulate_case", broken)
    with pytest.raises(InputError, match="could not be simulated for training") as e:
        pt.simulated_cases(liver_mesh.vertices, liver_mesh.faces, s, "train", 2, None, workers)
    assert "\n" not in str(e.value)


def test_a_large_preop_is_simulated_on_a_linked_copy(liver_mesh, monkeypatch):
    """Above ``SIMULATION_MAX_VERTICES`` the simulations run on a decimated copy, and each case's
    target is carried back to every preop vertex in the preop frame (a rigid case lands on the
    true pose of the preop's own vertices); the network's cache key says so, a smaller preop's
    key is as before."""
    from v2r.amortized import patient_settings, patient_store
    from v2r.amortized import patient_training as pt
    from v2r.geometry.decimation import coarse_copy

    v, f = np.asarray(liver_mesh.vertices), np.asarray(liver_mesh.faces)
    key_before = cache.content_key(*patient_store._parts(v, f, TINY))
    monkeypatch.setattr(patient_settings, "SIMULATION_MAX_VERTICES", 1500)
    assert cache.content_key(*patient_store._parts(v, f, TINY)) != key_before
    copy = coarse_copy(v, f, 1500)
    assert 1000 < len(copy.vertices) < 2000 and copy.gap_mm < 2.0
    np.testing.assert_allclose(copy.link @ copy.vertices, v, atol=copy.gap_mm + 1e-9)

    import trimesh
    from scipy.spatial import cKDTree
    from v2r.synth.cases import SynthSettings, synthesize

    rigid = pt.simulate_case(copy.vertices, copy.faces, [0, 1, 0], "none", 1, 500, (160, 90), (v, copy.link))
    case = synthesize(trimesh.Trimesh(copy.vertices, copy.faces, process=False),
                      int(np.random.SeedSequence([0, 1, 0]).generate_state(1)[0]),
                      SynthSettings(views=1, deform="none", write_image=False, targets=0, width=160, height=90))
    assert rigid["target"].shape == v.shape
    np.testing.assert_allclose(rigid["target"], case.gt.transform.apply(v), atol=1e-3)

    cases = pt.simulated_cases(v, f, dataclasses.replace(TINY, cases=2), "train", 2, None)
    for c in cases:
        assert c["target"].shape == v.shape and np.isfinite(c["target"]).all()
        # the clouds are of the copy's deformed surface, which the lifted preop follows
        assert np.median(cKDTree(c["target"]).query(c["obs"])[0]) < 3.0
