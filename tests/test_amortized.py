"""v2r.amortized: EdgeConv, attention, Sinkhorn, matches, the network, training, checkpoints, register."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from v2r.amortized.attention import GeometricStructureEmbedding
from v2r.amortized.checkpoint import default_checkpoint, load_network, read_checkpoint, save_checkpoint
from v2r.amortized.correspondences import mutual_matches
from v2r.amortized.edgeconv import DGCNN, EdgeConv, knn_indices, ppf_attributes
from v2r.amortized.inputs import InputSettings, prepare_inputs
from v2r.amortized.network import NetworkSettings, Vis2RegNet, as_tensors
from v2r.amortized.sinkhorn import log_optimal_transport, log_sinkhorn
from v2r.amortized.supervision import assignment_loss, gt_correspondences
from v2r.cli.app import app
from v2r.errors import InputError
from v2r.nonrigid.field import FieldSettings
from v2r.geometry.transform import rotation_from_axis_angle

from conftest import cli_one_line_error


def tiny_settings(**kw) -> NetworkSettings:
    """A network small enough for unit tests (same architecture, narrow)."""
    return NetworkSettings(k=8, match_widths=(8, 8), dim=16, heads=2, transformer_layers=1, geo_dim=8,
                           reg_widths=(8,), reg_dim=16, field=FieldSettings(hidden=16, layers=2, feature_dim=8,
                                                                            first_omega0=10.0), **kw)


def _cloud(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=g) * 20.0
    nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
    return p, nrm


# ---------------------------------------------------------------- EdgeConv

def test_edgeconv_shapes_and_knn():
    p, _ = _cloud(50)
    idx = knn_indices(p, 6)
    assert idx.shape == (50, 6) and idx.dtype == torch.long
    assert not (idx == torch.arange(50)[:, None]).any()  # self excluded
    d = torch.cdist(p, p)
    d.fill_diagonal_(float("inf"))
    assert torch.equal(idx[:, 0], d.argmin(1))  # nearest first
    x = torch.randn(50, 5)
    assert EdgeConv(5, 7)(x, idx).shape == (50, 7)
    assert EdgeConv(0, 7, attr_channels=4)(None, idx, torch.randn(50, 6, 4)).shape == (50, 7)
    net = DGCNN((4, 6, 8), 10, k=6, in_channels=5)
    assert net(x, idx).shape == (50, 10)
    with pytest.raises(ValueError):
        knn_indices(p[:5], 6)


@pytest.mark.parametrize("dynamic", [False, True])
def test_dgcnn_is_permutation_equivariant(dynamic):
    torch.manual_seed(0)
    p, nrm = _cloud(60, 1)
    x = torch.randn(60, 5)
    net = DGCNN((8, 8, 16), 12, k=6, in_channels=5, attr_channels=4, dynamic=dynamic)
    idx = knn_indices(p, 6)
    out = net(x, idx, ppf_attributes(p, nrm, idx, 10.0))
    perm = torch.randperm(60, generator=torch.Generator().manual_seed(3))
    idx_p = knn_indices(p[perm], 6)
    out_p = net(x[perm], idx_p, ppf_attributes(p[perm], nrm[perm], idx_p, 10.0))
    torch.testing.assert_close(out_p, out[perm], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(out_p, out, atol=1e-3)  # the test would see a non-equivariant layer


def test_point_pair_attributes_are_rigid_invariant():
    p, nrm = _cloud(40, 2)
    idx = knn_indices(p, 5)
    r = torch.as_tensor(rotation_from_axis_angle(np.array([0.3, -1.1, 0.7])), dtype=torch.float32)
    a = ppf_attributes(p, nrm, idx, 8.0)
    b = ppf_attributes(p @ r.T + torch.tensor([5.0, -30.0, 100.0]), nrm @ r.T, idx, 8.0)
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    assert a.shape == (40, 5, 4)
    emb = GeometricStructureEmbedding(8, 4.0, 15.0, 3)
    torch.testing.assert_close(emb(p), emb(p @ r.T + 3.0), atol=1e-4, rtol=1e-4)


# ---------------------------------------------------------------- Sinkhorn and matches

def test_log_sinkhorn_matches_the_textbook_update():
    g = torch.Generator().manual_seed(0)
    s = torch.randn(30, 20, generator=g, dtype=torch.float64) * 8
    mu = torch.full((30,), -np.log(30.0), dtype=torch.float64)
    nu = torch.full((20,), -np.log(20.0), dtype=torch.float64)
    u, v = torch.zeros(30, dtype=torch.float64), torch.zeros(20, dtype=torch.float64)
    for _ in range(25):
        u = mu - torch.logsumexp(s + v[None], 1)
        v = nu - torch.logsumexp(s + u[:, None], 0)
    torch.testing.assert_close(log_sinkhorn(s, mu, nu, 25), s + u[:, None] + v[None], atol=1e-10, rtol=0)


def test_sinkhorn_marginals_with_dustbin():
    g = torch.Generator().manual_seed(1)
    m, n = 40, 25
    z = log_optimal_transport(torch.randn(m, n, generator=g) * 5, torch.tensor(0.5), iters=300).exp()
    assert z.shape == (m + 1, n + 1)
    torch.testing.assert_close(z[:m].sum(1), torch.ones(m), atol=1e-4, rtol=0)  # each point of P: mass 1
    torch.testing.assert_close(z[:, :n].sum(0), torch.ones(n), atol=1e-4, rtol=0)  # each point of Q: mass 1
    assert abs(float(z[m].sum()) - n) < 1e-3 and abs(float(z[:, n].sum()) - m) < 1e-3  # the dustbins
    # few iterations: columns exact (the last half-step), rows not yet
    z3 = log_optimal_transport(torch.randn(m, n, generator=g) * 5, torch.tensor(0.5), iters=2).exp()
    torch.testing.assert_close(z3[:, :n].sum(0), torch.ones(n), atol=1e-4, rtol=0)


def test_sinkhorn_truncated_gradient_has_the_same_values():
    g = torch.Generator().manual_seed(2)
    s = torch.randn(12, 9, generator=g)
    a = s.clone().requires_grad_(True)
    za = log_optimal_transport(a, torch.tensor(1.0), 20, grad_iters=2)
    zb = log_optimal_transport(s, torch.tensor(1.0), 20)
    torch.testing.assert_close(za.detach(), zb)
    za[:-1, :-1].diagonal().sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_mutual_matches_ranked_by_confidence():
    # P 0 <-> Q 1 confidently, P 2 <-> Q 0 less so, P 1 goes to the dustbin.
    p = torch.full((4, 3), 0.01)
    p[0, 1], p[2, 0], p[1, 2] = 0.9, 0.6, 0.8
    p[3, :] = 0.3  # the dustbin row
    m = mutual_matches(p.log())
    assert m.model.tolist() == [0, 2] and m.obs.tolist() == [1, 0]
    np.testing.assert_allclose(m.confidence, [0.9, 0.6], rtol=1e-6)
    assert len(mutual_matches(p.log(), min_confidence=0.7)) == 1
    assert len(mutual_matches(p.log(), max_matches=1)) == 1


# ---------------------------------------------------------------- the network on a real case

@pytest.fixture(scope="module")
def small_inputs(small_case):
    return prepare_inputs(small_case, InputSettings(), 0)


def test_inputs_are_even_and_deterministic(small_case, small_inputs):
    x = small_inputs
    assert x.model_points.shape == x.model_normals.shape and x.obs_points.shape == x.obs_normals.shape
    assert x.model_features.shape == (len(x.model_points), 33)
    np.testing.assert_allclose(x.model_features.sum(1), 3.0, rtol=1e-4)
    assert 200 < len(x.model_points) <= InputSettings().max_model_points and len(x.obs_points) > 50
    assert x.model_to_node.max() < len(x.model_nodes) and x.obs_to_node.max() < len(x.obs_nodes)
    y = prepare_inputs(small_case, InputSettings(), 0)
    np.testing.assert_array_equal(x.obs_points, y.obs_points)
    np.testing.assert_array_equal(x.model_points, y.model_points)


def test_network_shapes_and_checkpoint_round_trip(small_inputs, tmp_path):
    from v2r.geometry.transform import Similarity

    net = Vis2RegNet(tiny_settings(), seed=3).eval()
    t = as_tensors(small_inputs, net.settings.k)
    with torch.no_grad():
        z = net.match(t)
        f = net.registration_features(t, Similarity())
    n_p, n_q = len(small_inputs.model_points), len(small_inputs.obs_points)
    assert z.shape == (n_p + 1, n_q + 1) and torch.isfinite(z).all()
    assert f.shape == (n_p, 8)
    path = save_checkpoint(tmp_path / "net.pt", net, stage=3, step=0)
    d = read_checkpoint(path)
    assert d["format"] == "v2r-checkpoint/1" and d["network"]["dim"] == 16
    back = load_network(path)
    with torch.no_grad():
        assert torch.equal(back.match(t), z)
        assert torch.equal(back.registration_features(t, Similarity()), f)
    other = Vis2RegNet(tiny_settings(), seed=4).eval()
    with torch.no_grad():
        assert not torch.equal(other.match(t), z)  # the seed sets the weights


def test_bad_checkpoints_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="missing"):
        load_network(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable"):
        load_network(junk)
    torch.save({"format": "other/1"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a v2r checkpoint"):
        load_network(tmp_path / "other.pt")
    net = Vis2RegNet(tiny_settings())
    d = {"format": "v2r-checkpoint/1", "network": {**net.settings.to_dict(), "dim": 24}, "model": net.state_dict()}
    torch.save(d, tmp_path / "mismatch.pt")
    with pytest.raises(InputError, match="do not fit"):
        load_network(tmp_path / "mismatch.pt")
    d["network"] = {**net.settings.to_dict(), "flux": 1}
    torch.save(d, tmp_path / "unknown.pt")
    with pytest.raises(InputError, match="incompatible"):
        load_network(tmp_path / "unknown.pt")


@pytest.mark.slow
def test_tiny_training_run_lowers_the_assignment_loss(small_case):
    torch.manual_seed(0)
    s = tiny_settings()
    x = prepare_inputs(small_case, s.inputs, 0)
    c = gt_correspondences(x, small_case.preop.vertices, small_case.gt, x.voxel_mm, 2 * x.voxel_mm)
    assert len(c.pairs) > 20 and c.model_unmatched.any()
    pairs, mu, ou = (torch.from_numpy(a) for a in (c.pairs, c.model_unmatched, c.obs_unmatched))
    net = Vis2RegNet(s, seed=0)
    params = list(net.matching_encoder.parameters()) + list(net.matcher.parameters())
    opt = torch.optim.Adam(params, lr=3e-3)
    t = as_tensors(x, s.k)
    losses = []
    for _ in range(25):
        loss = assignment_loss(net.match(t), pairs, mu, ou)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses


def test_self_supervised_objective_trains_only_the_field_side(small_case, small_inputs):
    from v2r.amortized.objective import field_loss, prepare_objective
    from v2r.tto import TTOSettings

    net = Vis2RegNet(tiny_settings(), seed=0)
    tto = TTOSettings(resolution=96, max_points=1500, obs_points=800)
    obj = prepare_objective(small_case, small_inputs, small_case.gt.transform, net.settings.k, tto, 0)
    total, terms, delta = field_loss(net, obj, tto)
    assert set(terms) == {"l3d", "vis", "sil", "deform", "smooth", "topo"} and torch.isfinite(total)
    assert float(delta.detach().abs().max()) == 0.0  # Δ ≡ 0 at initialisation (identity)
    total.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.field.parameters())
    assert all(p.grad is None for p in net.matching_encoder.parameters())

    # The rigid warm-up: with a non-zero Δ, rigid_only replaces it by its best-fitting rigid motion.
    from v2r.amortized.objective import rigid_displacement
    from v2r.nonrigid.field import remove_rigid_part, rigid_part

    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in net.field.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
    with torch.no_grad():
        full, _, d_full = field_loss(net, obj, tto)
        r, _, d_rigid = field_loss(net, obj, tto, rigid_only=True)
    size = float(d_full.abs().max())
    assert size > 0.1 and torch.isfinite(r) and float(r) != float(full)
    torch.testing.assert_close(d_rigid, rigid_displacement(d_full, obj.points))
    assert float(remove_rigid_part(d_rigid, obj.points, *rigid_part(d_rigid, obj.points)).abs().max()) < 1e-3 * size
    assert float((d_full - d_rigid).abs().max()) > 0.05 * size  # the full Δ was not rigid: something was removed


@pytest.mark.slow
def test_supervised_field_term_is_the_surface_error_and_trains_the_field(small_case, small_inputs):
    """truth_mm is the mean distance of the warped samples to their true positions, it is
    the only term when the six are off, and a few steps on it lower it."""
    from v2r.amortized.objective import field_loss, prepare_objective
    from v2r.geometry.sampling import surface_samples
    from v2r.tto import TTOSettings

    net = Vis2RegNet(tiny_settings(), seed=0)
    tto = TTOSettings(resolution=96, max_points=1500, obs_points=800)
    gt = small_case.gt
    pose = small_case.gt.transform
    obj = prepare_objective(small_case, small_inputs, pose, net.settings.k, tto, 0, gt=gt)
    x, bary = surface_samples(small_case.preop.vertices, small_case.preop.faces, tto.max_points, 0)
    expected = np.linalg.norm(pose.apply(x) - bary @ gt.deformed, axis=1).mean()
    assert expected > 0.5  # the case is deformed: the true pose alone leaves an error
    total, terms, _ = field_loss(net, obj, tto, self_weight=0.0, truth_weight=1.0)
    assert set(terms) == {"truth_mm"}
    assert float(total.detach()) == pytest.approx(expected, rel=1e-4)  # Δ ≡ 0 at initialisation
    _, with_six, _ = field_loss(net, obj, tto, truth_weight=0.0)
    assert set(with_six) == {"l3d", "vis", "sil", "deform", "smooth", "topo", "truth_mm"}

    opt = torch.optim.Adam(list(net.registration_encoder.parameters()) + list(net.field.parameters()), lr=1e-3)
    for _ in range(25):
        opt.zero_grad()
        loss, _, _ = field_loss(net, obj, tto, self_weight=0.0, truth_weight=1.0)
        loss.backward()
        opt.step()
    assert float(field_loss(net, obj, tto, self_weight=0.0, truth_weight=1.0)[0].detach()) < 0.8 * expected

    blind = prepare_objective(small_case, small_inputs, pose, net.settings.k, tto, 0)
    with pytest.raises(ValueError, match="ground truth"):
        field_loss(net, blind, tto, truth_weight=1.0)


def test_jittered_seed_pose_stays_within_its_bounds(small_case, small_inputs):
    """Stage 2's pose jitter: a turn about the posed centre of at most max_deg and a shift of
    at most max_mm; the normals turn with the pose, the views and the truth stay."""
    from v2r.amortized.objective import jittered, prepare_objective
    from v2r.geometry.transform import rotation_angle_deg
    from v2r.tto import TTOSettings

    tto = TTOSettings(resolution=96, max_points=1500, obs_points=800)
    obj = prepare_objective(small_case, small_inputs, small_case.gt.transform, 8, tto, 0, gt=small_case.gt)
    centre = obj.tensors.centre.double().numpy()[None]
    rng = np.random.default_rng(3)
    angles, shifts = [], []
    for _ in range(20):
        j = jittered(obj, rng, 4.0, 3.0)
        angles.append(float(rotation_angle_deg(j.pose.rotation, obj.pose.rotation)))
        shifts.append(float(np.linalg.norm(j.pose.apply(centre) - obj.pose.apply(centre))))
        turn = j.rotation @ obj.rotation.T
        torch.testing.assert_close(j.normals, obj.normals @ turn.T)
        assert j.targets is obj.targets and j.truth is obj.truth
    assert max(angles) <= 4.0 + 1e-6 and max(shifts) <= 3.0 + 1e-6
    assert min(angles) < max(angles) and max(angles) > 1.0 and max(shifts) > 1.0


# ---------------------------------------------------------------- register and compare

def test_fit_tto_starts_from_the_initial_displacement(small_case):
    """amortized+tto's hand-over: with no iterations, TTO returns exactly Δ₀ and its warp."""
    import dataclasses

    from v2r.pipeline import load_pipeline
    from v2r.tto import fit_tto

    s = dataclasses.replace(load_pipeline("tto").tto, warmup_iters=0, iters=0, resolution=96, max_points=1500,
                            obs_points=800)
    shift = np.array([1.0, -2.0, 0.5])
    r = fit_tto(small_case, small_case.gt.transform, s, 0, initial_displacement=lambda p: np.tile(shift, (len(p), 1)))
    r0 = fit_tto(small_case, small_case.gt.transform, s, 0)
    assert np.abs(r0.displacement).max() == 0.0
    np.testing.assert_allclose(r.displacement, np.tile(shift, (len(r.displacement), 1)), atol=1e-6)
    moved = np.linalg.norm(r.warped - r0.warped, axis=1)
    np.testing.assert_allclose(moved, r.transform.scale * np.linalg.norm(shift), rtol=1e-4)


def test_shipped_checkpoint_loads():
    path = default_checkpoint()
    assert path.is_file() and path.stat().st_size < 20 * 2**20
    d = read_checkpoint(path)
    assert d["stage"] == 3  # a finished run
    names = {lv["name"] for lv in d["split"]["test_livers"]}
    train = {lv["name"] for lv in d["split"]["train_livers"]}
    assert names and train and not names & train
    load_network(path)


@pytest.mark.slow
def test_register_amortized_writes_all_outputs_and_is_deterministic(small_case_dir, tmp_path):
    res = CliRunner().invoke(app, ["register", str(small_case_dir), "--mode", "amortized", "--out",
                                   str(tmp_path / "a"), "--quiet", "--threads", "1"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "a"
    names = {p.name for p in out.iterdir()}
    assert {"result.json", "warped.ply", "rigid.ply", "overlay_view0.png", "overlay_view2.png"} <= names
    r = json.loads((out / "result.json").read_text())
    assert r["mode"] == "amortized" and r["pipeline"] == "amortized" and r["gt"]["tre_mean_mm"] is not None
    am = r["extra"]["amortized"]
    assert am["network_matches"] > 0
    # On this small case the network's seed is doubtful and the FPFH seed is taken instead.
    assert am["fallback"] is True and r["extra"]["rigid_seed"]["method"] == "prosac"
    assert am["seed"]["source"] == "fallback" and am["seed"]["checked"] is True, am["seed"]
    assert {"agree", "disagreement", "rotation_between_deg"} <= set(am["seed"])
    assert {"fpfh_seed", "check"} <= set(am["timings_s"])
    assert r["settings"]["amortized"]["checkpoint"] == ""
    res = CliRunner().invoke(app, ["register", str(small_case_dir), "--pipeline", "amortized", "--out",
                                   str(tmp_path / "b"), "--quiet", "--threads", "1",
                                   "--checkpoint", str(default_checkpoint())])
    assert res.exit_code == 0, res.output
    a, b = ((tmp_path / d / "warped.ply").read_bytes() for d in "ab")
    assert a == b  # same case, checkpoint and seed: the same mesh


def test_register_amortized_bad_input_exit_2(small_case_dir, tmp_path):
    base = ["register", str(small_case_dir), "--out", str(tmp_path / "o")]
    assert "checkpoint missing" in cli_one_line_error(base + ["--mode", "amortized", "--checkpoint", str(tmp_path / "x.pt")])
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint" * 100)
    assert "corrupt.pt" in cli_one_line_error(base + ["--mode", "amortized+tto", "--checkpoint", str(corrupt)])
    assert "amortized modes" in cli_one_line_error(base + ["--checkpoint", str(tmp_path / "x.pt")])
    assert "'magic' is not one of rigid, tto" in cli_one_line_error(base + ["--mode", "magic"])
    assert "not --mode" in cli_one_line_error(base + ["--mode", "amortized", "--pipeline", "rigid"])
    assert not (tmp_path / "o").exists()


def test_training_config_loads_and_refuses_unknown_keys(tmp_path):
    from v2r.amortized.training import DEFAULT_CONFIG, load_train_config

    s = load_train_config(DEFAULT_CONFIG)
    roles = {lv.name: lv.role for lv in s.livers}
    assert roles["p2ilf-patient2"] == "test" and "train" in roles.values()
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nstage1_step = 3\n")
    with pytest.raises(InputError, match="stage1_steps"):
        load_train_config(bad)
    bad.write_text("[network.field]\nhiden = 3\n")
    with pytest.raises(InputError, match="hidden"):
        load_train_config(bad)
    ok = tmp_path / "ok.toml"
    ok.write_text("[network]\nmatch_widths = [8, 8]\n[network.field]\nhidden = 32\n")
    s = load_train_config(ok)
    assert s.network.match_widths == (8, 8) and s.network.field.hidden == 32
    assert s.network.field.feature_dim == NetworkSettings().field.feature_dim  # the field's own default kept


@pytest.mark.slow
def test_a_doubtful_network_seed_falls_back_to_the_fpfh_seed(small_case, monkeypatch):
    """Low confidence from the network's matches: the FPFH seed is computed and taken if
    it is confident; with fallback off, the network's seed stands."""
    from dataclasses import replace as dc_replace

    import v2r.amortized.register as reg
    from v2r.amortized.checkpoint import load_network
    from v2r.amortized.settings import AmortizedSettings
    from v2r.rigid import rigid_seed

    calls = []

    def fake(case, settings, seed=0, matches=None):
        calls.append("network" if matches is not None else "fpfh")
        rs = rigid_seed(case, settings, seed, matches=matches)
        return dc_replace(rs, low_confidence=matches is not None)

    monkeypatch.setattr(reg, "rigid_seed", fake)
    net = load_network(None)
    s = reg.network_seed(small_case, net, AmortizedSettings(), seed=0)
    assert calls == ["network", "fpfh"] and s.fallback and not s.low_confidence
    calls.clear()
    s = reg.network_seed(small_case, net, AmortizedSettings(fallback=False, check_seed=False), seed=0)
    assert calls == ["network"] and not s.fallback and s.low_confidence


def _flipped_seed(case, rigid):
    """A confident-looking seed 180 deg off the true pose (a silent flip)."""
    from dataclasses import replace as dc_replace

    from v2r.rigid.seed import seed_from
    from v2r.geometry.transform import turned_about

    flipped = turned_about(case.gt.transform, np.pi * np.array([0.0, 1.0, 0.0]), case.preop.vertices.mean(0))
    return dc_replace(seed_from(case, flipped, rigid, refine=False), low_confidence=False, reasons=())


@pytest.mark.slow
def test_a_flipped_network_seed_is_replaced_by_the_fpfh_seed(small_case, monkeypatch):
    """The network's matches give a confident 180 deg flip: the FPFH seed disagrees, the
    rigid warm-up prefers it, and the result says so (source fpfh, disagreement fpfh)."""
    import v2r.amortized.register as reg
    from v2r.amortized.checkpoint import load_network
    from v2r.amortized.settings import AmortizedSettings
    from v2r.pipeline import load_pipeline
    from v2r.rigid import RigidSettings, rigid_seed
    from v2r.geometry.transform import rotation_angle_deg

    from conftest import small_tto

    def fake(case, settings, seed=0, matches=None):
        return _flipped_seed(case, settings) if matches is not None else rigid_seed(case, settings, seed)

    monkeypatch.setattr(reg, "rigid_seed", fake)
    tto = small_tto(load_pipeline("amortized").tto)
    s = reg.network_seed(small_case, load_network(None), AmortizedSettings(), RigidSettings(), 0, tto)
    assert s.check["source"] == "fpfh" and s.check["disagreement"] == "fpfh", s.check
    assert s.check["agree"] is False and s.check["rotation_between_deg"] > 90
    assert s.check["warmup_losses"]["fpfh"] < s.check["warmup_losses"]["network"]
    assert rotation_angle_deg(s.transform.rotation, small_case.gt.transform.rotation) < 10.0
    assert not s.low_confidence and "fpfh_seed" in s.network_timings
    # Without the check the flip would pass silently: what the check exists to prevent.
    off = reg.network_seed(small_case, load_network(None), AmortizedSettings(check_seed=False), RigidSettings(), 0, tto)
    assert off.check["source"] == "network" and rotation_angle_deg(off.transform.rotation,
                                                                   small_case.gt.transform.rotation) > 90
    assert not off.low_confidence


@pytest.mark.slow
def test_an_unresolved_disagreement_is_flagged_low_confidence(small_case):
    """Two seeds far apart that the warm-up cannot tell apart (a margin that makes any
    ranking ambiguous): the better is kept, the result is low-confidence and says why."""
    from dataclasses import replace as dc_replace

    from v2r.amortized.register import check_against_fpfh
    from v2r.amortized.settings import AmortizedSettings
    from v2r.pipeline import load_pipeline
    from v2r.rigid import RigidSettings, rigid_seed

    from conftest import small_tto

    fpfh = rigid_seed(small_case, RigidSettings(), 0)
    flipped = _flipped_seed(small_case, RigidSettings())
    tto = small_tto(load_pipeline("amortized").tto, candidate_margin=1e6)
    chosen, rec = check_against_fpfh(small_case, flipped, fpfh, AmortizedSettings(), tto, 0)
    assert rec["disagreement"] == "unresolved" and rec["source"] == "fpfh", rec
    assert chosen.low_confidence and "fit the views about equally" in chosen.reasons[-1]
    # agreement: no warm-up at all, the network's seed stands
    near = dc_replace(fpfh, transform=fpfh.transform)
    chosen, rec = check_against_fpfh(small_case, near, fpfh, AmortizedSettings(), tto, 0)
    assert rec["agree"] and rec["source"] == "network" and "warmup_losses" not in rec and chosen is near
