"""Where a fit starts (issue 12): ``--init``, the fit from the true pose, and seeds that fail grossly.

Small synthetic cases from the shipped liver; each fit is shrunk as in test_tto.py.
"""

from dataclasses import replace

import json

import numpy as np
import pytest

from v2r.evaluation.metrics import evaluate, rigid_errors
from v2r.pipeline import choose_start, load_pipeline, register
from v2r.rigid.seed import seed_from
from v2r.geometry.transform import (Similarity, read_transform, rotation_angle_deg, rotation_from_axis_angle,
                                    turned_about)
from v2r.tto import fit_tto

from conftest import CASES, cli_one_line_error, small_tto


def perturbed(tf: Similarity, deg: float, mm: float, axis=(0.3, -0.8, 0.5)) -> Similarity:
    """``tf`` rotated by ``deg`` about its posed centroid's axis and shifted by ``mm``."""
    a = np.asarray(axis, float)
    r = rotation_from_axis_angle(np.radians(deg) * a / np.linalg.norm(a))
    return Similarity(tf.scale, r @ tf.rotation, tf.translation + mm * np.array([0.6, 0.0, 0.8]))


@pytest.mark.parametrize("deg,mm", [(0.0, 0.0), (3.0, 4.0), (-4.0, 6.0)])
def test_init_reproduces_a_given_pose_on_a_rigid_case(deg, mm):
    """Started near the true pose of the shipped rigid case, --init and the rigid pipeline end
    at it: the local refinement stays on and the global search is skipped."""
    from v2r.io.case import load_case

    case = load_case(CASES / "p2ilf-rigid")
    start = perturbed(case.gt.transform, deg, mm)
    reg = register(case, load_pipeline("rigid"), 0, init=start)
    err = rigid_errors(reg.transform, case.gt.transform, case.preop.vertices.mean(0))
    assert reg.rigid_seed.method == "init" and reg.rigid_seed.samples_drawn == 0
    assert err["rre_deg"] < 0.6 and err["rte_centre_mm"] < 2.0, err


def test_init_is_the_fits_start_as_given_and_the_rigid_pipelines_refined():
    """A fit starts from --init's pose as it is (it refines the pose itself: the seed's rigid
    ICP would first pull it towards the rigid fit of the deformed patch); the rigid pipeline,
    whose result is the seed, refines it by ICP."""
    from v2r.io.case import load_case
    from v2r.pipeline import seed_stage

    case = load_case(CASES / "p2ilf-deformed")
    start = perturbed(case.gt.transform, 3.0, 4.0)
    fit = seed_stage(case, load_pipeline("tto"), 0, init=start).seed.transform
    assert fit.scale == start.scale
    np.testing.assert_allclose(fit.rotation, start.rotation, atol=1e-12)
    np.testing.assert_allclose(fit.translation, start.translation, atol=1e-9)
    rigid = seed_stage(case, load_pipeline("rigid"), 0, init=start).seed.transform
    assert rotation_angle_deg(rigid.rotation, start.rotation) > 0.1


@pytest.mark.slow
def test_init_cli_reads_a_result_or_gt_transform_and_refuses_bad_files(tmp_path):
    from typer.testing import CliRunner

    from v2r.cli.app import app

    gt = CASES / "p2ilf-rigid" / "gt" / "transform.json"
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["register", str(CASES / "p2ilf-rigid"), "--pipeline", "rigid", "--init", str(gt),
                                   "--out", str(out), "--quiet", "--threads", "1"])
    assert res.exit_code == 0, res.output
    result = json.loads((out / "result.json").read_text())
    assert result["extra"]["rigid_seed"]["method"] == "init"
    # a result.json is a valid --init too, and gives the same pose again
    again = read_transform(out / "result.json")
    assert rotation_angle_deg(again.rotation, read_transform(gt).rotation) < 0.6
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, -1]], "translation": [0, 0, 0]}))
    line = cli_one_line_error(["register", str(CASES / "p2ilf-rigid"), "--pipeline", "rigid", "--init", str(bad),
                               "--out", str(tmp_path / "o2")])
    assert "bad.json" in line and "rotation" in line
    assert not (tmp_path / "o2").exists()


@pytest.fixture(scope="module")
def fem_case(liver_mesh, small_settings):
    from v2r.synth.cases import synthesize

    return synthesize(liver_mesh, 5, replace(small_settings, deform="fem", amplitude_mm=(12.0, 12.0)), source="p2ilf")


@pytest.mark.slow
def test_from_the_true_pose_a_small_fem_case_gets_no_more_than_a_little_worse(fem_case):
    """The shipped default, started exactly at the true rigid pose (``v2r bench --init truth``),
    ends no more than the issue's 0.5 mm of mean surface TRE worse than the true pose (measured:
    2.13 -> 2.23 mm with the default's 300-vertex elastic model, 2.32 with 500, 2.39 with 1500; the whole-TTO
    default before, `tto-joint`, ended 0.50 mm worse, at 2.63: its pose drifted and the case's
    depth bias of 1.6-2.8 % went into the deformation). The subsurface targets are mapped through the volume deformation and bounded
    loosely."""
    from v2r.nonrigid.deformation import VolumeDeformation
    from v2r.evaluation.metrics import target_tre

    s = load_pipeline("tto")
    truth = seed_from(fem_case, fem_case.gt.transform, s.rigid, refine=False)
    start = evaluate(fem_case, fem_case.gt.transform.apply(fem_case.preop.vertices), fem_case.gt.transform)
    reg = register(fem_case, s, 0, rigid=(truth, 0.0))
    end = evaluate(fem_case, reg.warped_vertices, reg.transform)
    assert end["tre_mean_mm"] <= start["tre_mean_mm"] + 0.5, (start["tre_mean_mm"], end["tre_mean_mm"])
    gt, faces = fem_case.gt, fem_case.preop.faces
    t0 = target_tre(gt.transform.apply(gt.targets), gt.targets_deformed)
    vd = VolumeDeformation.build(fem_case.preop.vertices, faces, reg.transform, reg.displacement_at)
    t1 = target_tre(vd.apply(gt.targets), gt.targets_deformed)
    assert t1["targets"] >= 50 and np.isfinite(t1["target_tre_mean_mm"]) and t1["target_tre_max_mm"] < 15.0, (t0, t1)


def _flipped(tf: Similarity, centre: np.ndarray) -> Similarity:
    """``tf`` turned 180° about the posed liver's centre (a grossly wrong seed)."""
    return turned_about(tf, np.pi * np.array([0.0, 1.0, 0.0]), centre)


def _flipped_seed_with_the_right_pose_second(case):
    """A small TTO and a seed flipped by 180°, whose second candidate is 3° and 3 mm off the truth."""
    s = load_pipeline("tto")
    centre = case.preop.vertices.mean(0)
    flipped = seed_from(case, _flipped(case.gt.transform, centre), s.rigid, refine=False)
    near = seed_from(case, perturbed(case.gt.transform, 3.0, 3.0), s.rigid, refine=False)
    return small_tto(s.tto, candidates=3), replace(flipped, candidates=(flipped.candidates[0], near.candidates[0]))


def test_a_flipped_seed_with_the_right_pose_among_its_candidates_is_recovered(small_case):
    tto, seed = _flipped_seed_with_the_right_pose_second(small_case)
    start, record, doubts, warmup, _, _ = choose_start(small_case, seed, tto, 0)
    assert record["candidates_tried"] == 2 and record["chosen"] == 1, record
    assert rotation_angle_deg(start.rotation, small_case.gt.transform.rotation) < 5.0
    assert not doubts
    # the chosen pose's warm-up is handed on: the very fit a default (warm-up only) TTO would run
    again = fit_tto(small_case, start, replace(tto, iters=0), 0)
    assert np.allclose(warmup.transform.matrix(), again.transform.matrix(), atol=1e-6)
    assert warmup.depth_corrections == again.depth_corrections


@pytest.mark.slow
def test_the_ranking_is_the_same_whether_its_warm_ups_run_side_by_side_or_in_turn(small_case):
    from v2r.runtime.threads import torch_threads

    tto, seed = _flipped_seed_with_the_right_pose_second(small_case)
    runs = []
    for n in (1, 2):  # two workers: each warm-up in its own thread, on one torch thread
        with torch_threads(n):
            start = choose_start(small_case, seed, tto, 0)
        runs.append((start.pose.matrix(), start.record["warmup_losses"], start.warmup.depth_corrections))
    assert np.array_equal(runs[0][0], runs[1][0]) and runs[0][1:] == runs[1][1:]


def test_a_flipped_seed_with_no_alternative_is_flagged(small_case):
    s = load_pipeline("rigid")
    centre = small_case.preop.vertices.mean(0)
    seed = seed_from(small_case, _flipped(small_case.gt.transform, centre), s.rigid, refine=True)
    reg = register(small_case, s, 0, rigid=(seed, 0.0))
    assert reg.low_confidence and reg.confidence["reasons"], reg.confidence
    assert any("low-confidence" in w for w in reg.warnings)


def test_a_distinct_pose_that_ties_on_residual_and_inliers_is_ambiguous_whatever_its_dice():
    """A pose 45° away that fits the points as well is a doubt even when the masks favour the
    winner a little (Dice barely moves under gross errors); a rival that fits clearly worse is not."""
    from v2r.rigid.seed import Candidate, RigidSettings, _rival

    s = RigidSettings()
    r = rotation_from_axis_angle(np.radians(45.0) * np.array([0.0, 0.0, 1.0]))
    win = Candidate(Similarity(1.0, np.eye(3), np.zeros(3)), 1.75, 0.82, 0.970, 1.0)
    tied = Candidate(Similarity(1.0, r, np.zeros(3)), 1.77, 0.815, 0.935, 1.0)
    worse = Candidate(Similarity(1.0, r, np.zeros(3)), 2.40, 0.70, 0.935, 1.0)
    assert _rival(win, [tied], s)[0] == pytest.approx(45.0, abs=1e-6) and _rival(win, [tied], s)[1] is tied
    assert _rival(win, [worse], s) is None


def _twenty_degrees_off(case):
    """The tto pipeline's rigid settings, a small TTO with the rescue on (turns of 20°), and a
    seed of ``case`` whose only candidate is 20° off the truth."""
    s = load_pipeline("tto")
    tto = small_tto(s.tto, candidates=3, rescue=True, rescue_turns_deg=(20.0,))
    centre = case.preop.vertices.mean(0)
    off = seed_from(case, turned_about(case.gt.transform, np.radians(20.0) * np.array([0.0, 1.0, 0.0]), centre),
                    s.rigid, refine=False)
    assert rotation_angle_deg(off.transform.rotation, case.gt.transform.rotation) > 19.0
    return s.rigid, tto, off


@pytest.mark.slow
@pytest.mark.parametrize("method", ["prosac", "network"])
def test_an_ambiguous_seed_20_degrees_off_is_searched_around_and_recovered(small_case, method):
    """An ambiguous seed of a global search (FPFH's, or the network's matches: amortized+tto
    starts through the same choose_start) whose only candidate is 20° off: the rescue's turned
    candidates include one turned back, the seed's ICP takes it near the truth and the warm-up
    ranking chooses it."""
    from v2r.tto.start import SEARCHED

    assert method in SEARCHED
    rigid, tto, off = _twenty_degrees_off(small_case)
    doubtful = replace(off, low_confidence=True, method=method, rival_deg=30.0)
    start, record, doubts, _, _, settled = choose_start(small_case, doubtful, tto, 0, rigid=rigid)
    assert record["turned_candidates"] >= 1, record
    assert rotation_angle_deg(start.rotation, small_case.gt.transform.rotation) < 5.0, record
    assert tto.settle_rival_deg == 30.0 and settled == () and "settled" not in record  # 30° off: a doubt still
    # a rival nearer than that, once the ranking with the turned starts has a clear winner, is
    # no longer the seed's doubt; the start is the same
    from v2r.rigid.seed import rival_reason

    near = replace(doubtful, rival_deg=12.0, reasons=("another doubt", rival_reason(12.0)))
    again = choose_start(small_case, near, tto, 0, rigid=rigid)
    assert not again.doubts and again.settled == (rival_reason(12.0),) and "12 deg" in again.record["settled"]
    np.testing.assert_array_equal(again.pose.matrix(), start.matrix())
    off_switch = choose_start(small_case, near, replace(tto, settle_rival_deg=0.0), 0, rigid=rigid)
    assert off_switch.settled == () and np.array_equal(off_switch.pose.matrix(), start.matrix())


@pytest.mark.parametrize("method,rival", [("prosac", None), ("init", 30.0)])
def test_a_seed_doubted_for_another_reason_or_a_given_pose_is_not_searched_around(small_case, method, rival):
    """The same 20°-off seed doubted for another reason (no rival pose), or a pose the user gave
    (--init), is left alone."""
    rigid, tto, off = _twenty_degrees_off(small_case)
    seed = replace(off, low_confidence=True, method=method, rival_deg=rival)
    start, record, _, _, given, settled = choose_start(small_case, seed, tto, 0, rigid=rigid)
    assert record["candidates_tried"] == 1 and start is seed.transform
    assert given == (method == "init")


def test_the_rescue_screen_keeps_the_turned_starts_a_short_warm_up_ranks_lowest(small_case):
    """With more turned starts than ``rescue_keep``, a short warm-up chooses which join the
    ranking: the true pose among turns of 40-90° is kept, the given order is kept, and with the
    screen off (or few starts) every start goes on."""
    from v2r.rigid.seed import Candidate
    from v2r.tto.start import screened

    centre = small_case.preop.vertices.mean(0)
    truth = small_case.gt.transform
    poses = [turned_about(truth, np.radians(deg) * np.asarray(axis, float), centre)
             for deg, axis in ((60.0, (1, 0, 0)), (0.0, (1, 0, 0)), (90.0, (0, 0, 1)), (45.0, (0, 1, 0)),
                               (75.0, (0, 1, 0)))]
    starts = [Candidate(p, 1.0, 0.5, 0.9, 0.0) for p in poses]
    tto = small_tto(load_pipeline("tto").tto, rescue_screen_iters=2, rescue_keep=2)
    kept = screened(small_case, starts, tto, 0)
    assert len(kept) == 2 and starts[1] in kept, [rotation_angle_deg(c.transform.rotation, truth.rotation) for c in kept]
    assert [starts.index(c) for c in kept] == sorted(starts.index(c) for c in kept)
    assert screened(small_case, starts, replace(tto, rescue_screen_iters=0), 0) == starts
    assert screened(small_case, starts[:2], tto, 0) == starts[:2]


def test_a_given_start_holds_elastic_icps_axial_translation_and_a_searched_seed_leaves_it_free(small_case,
                                                                                                 monkeypatch):
    """The default's elastic ICP holds the translation along the line of sight (σ
    ``given_axial_mm``) when the fit starts from a pose it was given (``--init``), and leaves it
    free from a seed the global search found; result.json's start record says which."""
    import v2r.pipeline as pipeline
    from v2r.nonrigid.elastic_icp import ElasticICPSettings

    seen = []
    monkeypatch.setattr(pipeline, "_refine_elastic", lambda case, s, fit, *a: seen.append(s) or fit)
    s = load_pipeline("tto")
    s = replace(s, tto=small_tto(s.tto))
    assert s.elastic_icp.given_axial_mm == 3.0 and s.elastic_icp.pose_prior_axial_mm == 0.0
    given = register(small_case, s, 0, init=small_case.gt.transform)
    searched = register(small_case, s, 0)
    assert [x.pose_prior_axial_mm for x in seen] == [3.0, 0.0]
    assert given.extra["tto"]["start"]["given"] and not searched.extra["tto"]["start"]["given"]
    # how far the warm-up moved each start: from the truth, little; the record is the pose change itself
    from v2r.geometry.transform import pose_change

    moved = pose_change(small_case.gt.transform, given.transform, small_case.preop.vertices.mean(0))
    assert (given.extra["tto"]["pose_moved_deg"], given.extra["tto"]["pose_moved_mm"]) == moved  # elastic ICP stubbed
    assert 0 < given.extra["tto"]["pose_moved_mm"] < 10 and searched.extra["tto"]["pose_moved_deg"] >= 0
    off = ElasticICPSettings(pose_prior_axial_mm=1.0)
    assert off.for_start(True) is off and off.for_start(False) is off


def test_elastic_icps_pose_prior_is_centred_on_the_warm_up_from_a_searched_seed_and_on_a_given_start(
        small_case, monkeypatch):
    """From a searched seed the default's elastic ICP centres its pose prior on the pose the
    warm-up reached (``pose_prior_from = "warmup"``) and holds its rotation more loosely
    (``searched_prior_deg``); from a given start, on that start, as tightly as before."""
    import v2r.pipeline as pipeline
    from v2r.nonrigid.elastic_icp import ElasticICPSettings

    seen = []
    monkeypatch.setattr(pipeline, "_refine_elastic",
                        lambda case, s, fit, depth, centre, seed: seen.append((fit.transform, centre, s)) or fit)
    s = load_pipeline("tto")
    assert s.elastic_icp.pose_prior_from == "warmup"
    s = replace(s, tto=small_tto(s.tto))
    register(small_case, s, 0, init=small_case.gt.transform)
    register(small_case, s, 0)
    (given_warm, given_centre, given_s), (searched_warm, searched_centre, searched_s) = seen
    # a searched seed's pose is held more loosely than a given start's
    assert (given_s.pose_prior_deg, given_s.pose_prior_roll_deg, given_s.pose_prior_mm) == (2.0, 4.0, 3.0)
    assert (searched_s.pose_prior_deg, searched_s.pose_prior_roll_deg, searched_s.pose_prior_mm) == (6.0, 12.0, 6.0)
    assert searched_centre is searched_warm
    assert given_centre is not given_warm
    assert np.allclose(given_centre.matrix(), small_case.gt.transform.matrix())
    a, b = small_case.gt.transform, searched_warm
    start = ElasticICPSettings(pose_prior_from="start")
    assert start.prior_centre(False, a, b) is a and start.prior_centre(True, a, b) is a
    with pytest.raises(ValueError, match="pose_prior_from"):
        ElasticICPSettings(pose_prior_from="seed")


def test_a_given_starts_rotation_is_held_by_the_warm_up_and_a_searched_seeds_is_not(small_case, monkeypatch):
    """From a start the fit was given (``--init``), the default's warm-up moves the translation
    and the views' depth but not the rotation (``[pose_warmup] given_rotation = "held"``): a
    rigid fit of a deformed patch turns the liver to follow it. ``"free"`` turns it as before,
    and a searched seed is turned either way."""
    import v2r.pipeline as pipeline
    from v2r.tto.settings import TTOSettings

    monkeypatch.setattr(pipeline, "_refine_elastic", lambda case, s, fit, *a: fit)  # the warm-up's pose itself
    s = load_pipeline("tto")
    assert s.tto.given_rotation == "held"
    s = replace(s, tto=small_tto(s.tto))
    start = perturbed(small_case.gt.transform, 4.0, 3.0)

    def moved(settings, init):
        tto = register(small_case, settings, 0, init=init).extra["tto"]
        return tto["pose_moved_deg"], tto["pose_moved_mm"]

    held_deg, held_mm = moved(s, start)
    assert held_deg < 1e-3 and held_mm > 0.05, (held_deg, held_mm)
    assert moved(replace(s, tto=replace(s.tto, given_rotation="free")), start)[0] > 0.05
    assert moved(s, None)[0] > 0.05
    t = TTOSettings(given_rotation="held")
    assert t.for_start(True).lr_rotation == 0.0 and t.for_start(False) is t
    assert TTOSettings().for_start(True) == TTOSettings()
    with pytest.raises(ValueError, match="given_rotation"):
        TTOSettings(given_rotation="fixed")


@pytest.mark.slow
def test_a_given_start_the_clouds_agree_with_is_held_firmly_and_one_they_turn_is_not(small_case):
    """From a given start, elastic ICP runs under the start's prior; when it turned the pose by
    no more than ``[elastic_icp] given_hold_deg``, the stage runs again from the same warm-up
    with the prior's λ at ``given_hold_weight``: the result is then the firm prior's, bit for
    bit, and otherwise the loose one's. A searched seed is never looked at twice."""
    from v2r.runtime.threads import torch_threads

    s = load_pipeline("tto")
    assert s.elastic_icp.given_hold_deg == 1.0 and s.elastic_icp.given_hold_weight == 1e-2
    s = replace(s, tto=small_tto(s.tto))
    e = s.elastic_icp
    start = perturbed(small_case.gt.transform, 0.5, 0.5)

    def run(elastic, init=start):
        with torch_threads(1):
            return register(small_case, replace(s, elastic_icp=elastic), 0, init=init)

    loose = run(replace(e, given_hold_deg=0.0))
    firm = run(replace(e, given_hold_deg=0.0, given_prior_weight=e.given_hold_weight))
    assert "given_hold" not in loose.extra["elastic_icp"]
    turned = loose.extra["elastic_icp"]["pose_moved_deg"]
    assert firm.extra["elastic_icp"]["pose_moved_deg"] < turned  # the firm prior does hold the pose
    always = run(replace(e, given_hold_deg=180.0))
    assert always.extra["elastic_icp"]["given_hold"] == {"turned_deg": turned, "at_most_deg": 180.0, "held": True}
    assert np.array_equal(always.warped_vertices, firm.warped_vertices)
    never = run(replace(e, given_hold_deg=0.5 * turned))
    assert never.extra["elastic_icp"]["given_hold"]["held"] is False
    assert np.array_equal(never.warped_vertices, loose.warped_vertices)
    searched = run(replace(e, given_hold_deg=180.0), init=None)
    assert "given_hold" not in searched.extra["elastic_icp"]
    assert e.held().pose_prior_weight == e.given_hold_weight and e.held().given_hold_deg == 0.0
