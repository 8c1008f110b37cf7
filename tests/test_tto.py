"""v2r.tto: the per-case fit (issues 5 and 8) on small synthetic cases.

Small settings throughout (few points, a coarse working resolution, few iterations) so
each fit takes a second or two; the shipped pipelines are exercised by their settings
and by the benchmark, not re-run here at full size.
"""

from dataclasses import replace

import numpy as np
import pytest
import torch

from v2r.evaluation.metrics import evaluate
from v2r.pipeline import load_pipeline, settings_to_dict
from v2r.synth.cases import synthesize
from v2r.render.masks import robust_valid
from v2r.tto import TTOSettings, fit_tto

from conftest import SIREN_PHASE, small_tto, tiny_pipeline


def small(settings, **kw):
    """The fit's own tests: the shrunk settings with the SIREN phase on (SIREN_PHASE), then kw."""
    return small_tto(settings, **(SIREN_PHASE | kw))


@pytest.fixture(scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tto():
    return load_pipeline("tto").tto


@pytest.fixture(scope="module")
def fit(small_case, tto, one_thread):
    """The TTO with its SIREN phase (the default's settings otherwise) fitted from the true
    rigid pose of the small deformed case."""
    return fit_tto(small_case, small_case.gt.transform, small(tto), seed=0)


@pytest.mark.slow
def test_fit_lowers_the_data_terms_and_keeps_the_field_bounded(fit):
    first, last = fit.curve[0], min(fit.curve, key=lambda c: c["total"])
    assert last["total"] < 0.8 * first["total"]
    assert last["l3d"] < first["l3d"] and last["sil"] < first["sil"]
    d = np.linalg.norm(fit.displacement, axis=1)
    assert np.isfinite(d).all() and d.max() < 30.0
    assert not fit.diverged and fit.stopped == "finished"
    assert fit.warped.shape == fit.displacement.shape and len(fit.curve) == fit.iterations == 50


@pytest.mark.slow
def test_fixed_seed_reproduces_the_fit_bit_for_bit(small_case, tto, fit, one_thread):
    """Same case, settings and seed: the same fit, whatever state torch's global generator is
    in (the fit draws only from its own seeded generators); another seed: another fit."""
    torch.manual_seed(12345)
    torch.rand(7)
    again = fit_tto(small_case, small_case.gt.transform, small(tto), seed=0)
    np.testing.assert_array_equal(again.warped, fit.warped)
    assert [c["total"] for c in again.curve] == [c["total"] for c in fit.curve]
    other = fit_tto(small_case, small_case.gt.transform, small(tto), seed=1)
    assert np.abs(other.warped - fit.warped).max() > 1e-3


def test_divergence_stops_at_the_best_iterate_and_says_so(small_case, tto, one_thread):
    r = fit_tto(small_case, small_case.gt.transform, small(tto, max_displacement_mm=0.05), seed=0)
    assert r.diverged and "diverged" in r.stopped and "best iterate" in r.stopped
    assert r.iterations < 50
    assert np.isfinite(r.warped).all()


def test_unknown_choices_are_refused():
    with pytest.raises(ValueError, match="data_term"):
        TTOSettings(data_term="huber")
    with pytest.raises(ValueError, match="deformation"):
        TTOSettings(deformation="bspline")


def _differences(a, b, prefix=""):
    out = {}
    for k in a.keys() | b.keys():
        if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            out |= _differences(a[k], b[k], f"{prefix}{k}.")
        elif a.get(k) != b.get(k):
            out[f"{prefix}{k}"] = b.get(k)
    return out


def test_ablation_pipelines_change_exactly_their_switch():
    paper = settings_to_dict(load_pipeline("vis2reg-paper"))
    expect = {"no-vis": {"pose_warmup.weights.vis": 0.0}, "no-gate": {"pose_warmup.gate": False},
              "sym-3d": {"pose_warmup.symmetric_l3d": True}, "weak-init": {"rigid.method": "weak"}}
    for name, switch in expect.items():
        diff = _differences(paper, settings_to_dict(load_pipeline(name)))
        diff = {k: v for k, v in diff.items() if k not in ("name", "description")}
        assert diff == switch, name
    p = load_pipeline("vis2reg-paper").tto
    assert (p.weights.l3d, p.weights.vis, p.weights.sil, p.weights.deform, p.weights.smooth, p.weights.topo) == \
        (0.5, 1.2, 1.0, 0.1, 0.1, 0.3)
    assert p.field.omega0 == 30.0 and p.elastic_weight == 0 and p.data_term == "point" and p.depth_scale == "none"


@pytest.mark.slow
def test_switches_act_on_the_fit(small_case, one_thread):
    paper = small(load_pipeline("vis2reg-paper").tto, iters=5, warmup_iters=2)
    on = fit_tto(small_case, small_case.gt.transform, paper, seed=0)
    off = fit_tto(small_case, small_case.gt.transform, replace(paper, weights=replace(paper.weights, vis=0.0)), seed=0)
    assert all(c["vis"] > 0 for c in on.curve) and all(c["vis"] == 0 for c in off.curve)
    sym = fit_tto(small_case, small_case.gt.transform, replace(paper, symmetric_l3d=True), seed=0)
    # The symmetric L3D adds the model -> observation direction over the whole model: larger.
    assert sym.curve[0]["l3d"] > 2 * on.curve[0]["l3d"]
    gate = fit_tto(small_case, small_case.gt.transform, replace(paper, gate=False), seed=0)
    assert gate.curve[0]["vis"] != on.curve[0]["vis"]


def test_robust_valid_distrusts_notches_but_not_open_background():
    mask = np.zeros((90, 160), bool)
    mask[20:70, 30:130] = True
    mask[20:70, 78:84] = False  # an instrument cuts the liver in two
    valid = robust_valid(mask, 0.1)
    assert valid[mask].all()
    assert not valid[40:50, 79:83].any()  # the cut may hide liver
    assert valid[:10].all() and valid[:, :20].all()  # confidently background


def test_ignore_mask_is_left_out_of_the_silhouette_term(small_case, tto, one_thread):
    """Ignored pixels do not count: behind an all-ignoring ignore.png, view 0's mask can be
    anything without changing the fit, its splat Dice is unknown (not 1.0), and with every
    view blind Lsil is zero throughout; without the ignore mask the same change does matter."""
    v0 = small_case.views[0]
    s = small(tto, iters=3, warmup_iters=1)

    def with_view0(**kw):
        return replace(small_case, views=(replace(v0, **kw),) + small_case.views[1:])

    everything = np.ones_like(v0.mask)
    blind = fit_tto(with_view0(ignore=everything), small_case.gt.transform, s, seed=0)
    blind_inverted = fit_tto(with_view0(ignore=everything, mask=~v0.mask), small_case.gt.transform, s, seed=0)
    np.testing.assert_array_equal(blind.warped, blind_inverted.warped)
    assert np.isnan(blind.splat_dice[0]) and all(0 < d <= 1 for d in blind.splat_dice[1:])
    seeing = fit_tto(small_case, small_case.gt.transform, s, seed=0)
    inverted = fit_tto(with_view0(mask=~v0.mask, ignore=None), small_case.gt.transform, s, seed=0)
    assert np.abs(seeing.warped - inverted.warped).max() > 1e-3
    all_blind = replace(small_case, views=tuple(replace(v, ignore=np.ones_like(v.mask)) for v in small_case.views))
    r = fit_tto(all_blind, small_case.gt.transform, s, seed=0)
    assert all(c["sil"] == 0.0 for c in r.curve) and len(r.curve) == 4
    assert all(c["sil"] > 0.0 for c in seeing.curve)


@pytest.mark.slow
def test_depth_calibration_recovers_an_injected_scale(liver_mesh, small_settings, tto, one_thread):
    clean = synthesize(liver_mesh, 3, replace(small_settings, deform="none", noise=False, occluders=(0, 0)))
    views = list(clean.views)
    views[1] = replace(views[1], points=views[1].points * 1.05)  # view 1's depth 5 % too far
    case = replace(clean, views=tuple(views))
    r = fit_tto(case, case.gt.transform, small(tto, depth_scale="absolute", elastic_weight=0.0, iters=0,
                                               warmup_iters=80), seed=0)
    scales = np.array([c["scale"] for c in r.depth_corrections])
    # The views look from nearby poses, so a common depth scale is a common shift of the
    # liver along the line of sight: the data fixes the views' ratios, and the level sits
    # at their mean (each view metric in expectation). The factor applied to view 1's
    # cloud undoes the injected 5 %.
    np.testing.assert_allclose(scales[1] / scales[[0, 2]], 1 / 1.05, atol=0.004)
    assert abs(scales.mean() - 1) < 0.015, scales


@pytest.mark.slow
def test_tto_lowers_unseen_tre_on_a_fem_case(liver_mesh, small_settings, tto, one_thread):
    """From a seed off by a typical rigid-seed error (4°, 5 mm; the benchmark's seeds are
    off by 5° and 7 mm on average) on a biomechanically deformed case."""
    from scipy.spatial.transform import Rotation

    from v2r.geometry.transform import Similarity

    case = synthesize(liver_mesh, 7, replace(small_settings, deform="fem", amplitude_mm=(15.0, 15.0)))
    gt = case.gt.transform
    c = gt.apply(case.preop.vertices).mean(0)
    rot = Rotation.from_rotvec(np.radians(4.0) * np.array([0.6, -0.8, 0.0])).as_matrix()
    off = Similarity(1.0, rot, c - rot @ c + np.array([3.0, -4.0, 0.0]))
    seed = off.compose(gt)
    start = evaluate(case, seed.apply(case.preop.vertices))
    r = fit_tto(case, seed, small(tto, iters=60), seed=0)
    after = evaluate(case, r.warped)
    assert after["tre_unseen_mean_mm"] < start["tre_unseen_mean_mm"] - 0.5, (start, after)
    assert after["tre_mean_mm"] < start["tre_mean_mm"] - 0.5


@pytest.mark.slow
def test_register_cli_writes_the_tto_outputs_and_reports_divergence(small_case_dir, tmp_path):
    import json

    from typer.testing import CliRunner

    from v2r.cli.app import app

    # the SIREN phase, whose divergence this is about (25 iterations in all)
    toml = tiny_pipeline(tmp_path, warmup_iters=5, iters=20, elastic_vertices=600, max_displacement_mm=0.05)
    out = tmp_path / "o"
    res = CliRunner().invoke(app, ["register", str(small_case_dir), "--pipeline", str(toml), "--out", str(out),
                                   "--threads", "1"])
    assert res.exit_code == 0, res.output
    assert {"result.json", "warped.ply", "rigid.ply", "loss.png", "overlay_view0.png"} <= {p.name for p in out.iterdir()}
    r = json.loads((out / "result.json").read_text())
    t = r["extra"]["tto"]
    assert t["diverged"] and "diverged" in t["stopped"] and len(t["loss_curve"]) == t["iterations"] < 25
    assert any("diverged" in w for w in r["warnings"]) and "warning: TTO diverged" in res.output
    assert len(t["depth_corrections"]) == 3 and r["rigid_metrics"]["tre_mean_mm"] > 0


def test_the_warmups_adam_takes_torch_adams_steps():
    """RigidAdam (which spares the warm-up torch.optim's 2 s import of torch._dynamo) takes
    the same steps as torch.optim.Adam with the same groups: a few tensors, two rates, one
    of them never given a gradient."""
    from v2r.tto.fit import RigidAdam

    torch.manual_seed(0)
    target = torch.randn(3)
    made = []
    for cls in (torch.optim.Adam, RigidAdam):
        a, b, idle = torch.zeros(3, requires_grad=True), torch.zeros((), requires_grad=True), torch.zeros(2, requires_grad=True)
        opt = cls([{"params": [a], "lr": 2e-2}, {"params": [b, idle], "lr": 0.3}])
        for _ in range(25):
            loss = ((a - target) ** 2).sum() + (b - 1.5) ** 4 + torch.sin(a).sum() * b
            opt.zero_grad()
            loss.backward()
            opt.step()
        made.append(torch.cat([a.detach(), b.detach()[None], idle.detach()]))
    assert torch.allclose(made[0], made[1], atol=1e-6), made
    assert not torch.allclose(made[1][:4], torch.zeros(4))
