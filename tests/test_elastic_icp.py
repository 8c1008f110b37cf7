"""Elastic ICP (issue 12): the seen deformation carried into the unseen liver by the elastic
model, at a given pose. A small FEM case from the shipped liver, and the shipped rigid case."""

import dataclasses
from dataclasses import replace

import numpy as np
import pytest
import torch

from v2r.nonrigid.elastic_icp import ElasticICPSettings, elastic_icp
from v2r.evaluation.metrics import target_tre, visible_points

from conftest import CASES


@pytest.fixture(scope="module")
def fem_case(liver_mesh, small_settings):
    from v2r.synth.cases import synthesize

    return synthesize(liver_mesh, 5, replace(small_settings, deform="fem", amplitude_mm=(12.0, 12.0)), source="p2ilf")


def clean_views(case, depth_factor: float = 1.0):
    """``case`` with each view's cloud replaced by the true deformed surface it sees (ray-cast,
    no noise), its depth multiplied by ``depth_factor``."""
    views = tuple(dataclasses.replace(v, points=depth_factor * visible_points(case.gt.deformed, case.preop.faces, v,
                                                                              cap=3000))
                  for v in case.views)
    return dataclasses.replace(case, views=views)


def mean_tre(case, warped):
    return float(np.linalg.norm(warped - case.gt.deformed, axis=1).mean())


@pytest.mark.slow
def test_from_the_true_pose_and_exact_clouds_it_reaches_the_information_bound(fem_case):
    """With noise-free clouds at the true pose, the fit is what the normal-only information
    bound assumes (the seen surface's normal displacement carried by the elastic prior): it
    ends within 10 % of that bound, far below the rigid pose's TRE, inside the liver too."""
    from v2r.evaluation.bounds import information_bounds

    case, gt = clean_views(fem_case), fem_case.gt
    r = elastic_icp(case, gt.transform, ElasticICPSettings(iters=6))
    rigid = mean_tre(case, gt.transform.apply(case.preop.vertices))
    bound = information_bounds(case)["bound_normal_tre_mean_mm"]
    assert mean_tre(case, r.warped) <= min(1.1 * bound, 0.6 * rigid), (rigid, bound, mean_tre(case, r.warped))
    t_rigid = target_tre(gt.transform.apply(gt.targets), gt.targets_deformed)["target_tre_mean_mm"]
    t_fit = target_tre(gt.transform.apply(gt.targets + r.displacement_at(gt.targets)),
                       gt.targets_deformed)["target_tre_mean_mm"]
    assert t_fit <= 0.7 * t_rigid, (t_rigid, t_fit)
    assert r.iterations >= 2 and r.rms_mm[-1] < 0.3 * r.rms_mm[0]


@pytest.mark.slow
def test_the_fits_depth_corrections_are_applied_and_reported(fem_case):
    """Exact clouds pushed 3 % deeper: with the correction the fit before found (here the exact
    one) the result is the unbiased one's; with ``depth_from = "none"`` the bias is taken up as
    deformation and the result is worse."""
    gt = fem_case.gt
    biased, clean = clean_views(fem_case, 1.03), clean_views(fem_case)
    s = ElasticICPSettings(iters=6)
    fix = [{"scale": 1 / 1.03, "tilt_x": 0.0, "tilt_y": 0.0}] * len(biased.views)
    corrected = elastic_icp(biased, gt.transform, s, fix)
    reference = elastic_icp(clean, gt.transform, s)
    raw = elastic_icp(biased, gt.transform, replace(s, depth_from="none"), fix)
    assert corrected.depth_corrections == fix and raw.depth_corrections[0]["scale"] == 1.0
    assert abs(mean_tre(biased, corrected.warped) - mean_tre(clean, reference.warped)) < 0.05
    assert mean_tre(biased, raw.warped) > mean_tre(clean, reference.warped) + 0.2


def test_the_displacement_has_no_rigid_part_and_the_pose_is_kept(fem_case):
    """Rigid motion stays with the pose: the fitted Δ at the preop vertices has no best-fit
    translation or rotation (the ground truth's convention), and the pose is returned unchanged."""
    from v2r.nonrigid.field import rigid_part

    gt = fem_case.gt
    r = elastic_icp(fem_case, gt.transform, ElasticICPSettings(iters=3))
    t, omega, _ = rigid_part(torch.as_tensor(r.displacement),
                             torch.as_tensor(fem_case.preop.vertices, dtype=torch.float64))
    scale = float(np.abs(r.displacement).max())
    assert scale > 0.5
    assert float(t.norm()) < 1e-3 * scale and float(omega.norm()) * 100.0 < 1e-2 * scale, (t, omega)
    assert r.transform is gt.transform


def test_a_rigid_case_at_its_true_pose_is_barely_deformed():
    """On the shipped rigid case (no deformation in the ground truth, but the synthetic depth
    errors: a bias of up to 3 % and noise of 0.5-1.5 mm), the fit at the true pose takes up
    part of the depth error as deformation, and no more than 1 mm on average (measured: 0.66)."""
    from v2r.io.case import load_case

    case = load_case(CASES / "p2ilf-rigid")
    r = elastic_icp(case, case.gt.transform, ElasticICPSettings(iters=4))
    rigid = mean_tre(case, case.gt.transform.apply(case.preop.vertices))
    assert mean_tre(case, r.warped) <= rigid + 1.0, (rigid, mean_tre(case, r.warped))


def test_the_same_case_gives_the_same_fit(fem_case):
    gt = fem_case.gt
    a = elastic_icp(fem_case, gt.transform, ElasticICPSettings(iters=2))
    b = elastic_icp(fem_case, gt.transform, ElasticICPSettings(iters=2))
    assert np.array_equal(a.u, b.u) and a.depth_corrections == b.depth_corrections


def _turned(tf, centre, degrees: float):
    """``tf`` turned by ``degrees`` about the x axis through the posed liver's centre."""
    from v2r.geometry.transform import turned_about

    return turned_about(tf, np.radians(degrees) * np.array([1.0, 0.0, 0.0]), centre)


@pytest.mark.slow
def test_a_moving_pose_takes_out_a_rotated_start_that_a_held_pose_keeps(fem_case):
    """From the true pose turned 4° (exact clouds), ``pose = "prior"`` with the default prior
    (centred on that start, but weak: 1e-3 of the data's weight) turns the pose back and ends
    closer to the truth than the held pose, whose Δ cannot rotate the liver; Δ itself keeps no
    rigid part."""
    from v2r.nonrigid.field import rigid_part
    from v2r.geometry.transform import rotation_angle_deg

    case, gt = clean_views(fem_case), fem_case.gt
    start = _turned(gt.transform, case.preop.vertices.mean(0), 4.0)
    held = elastic_icp(case, start, ElasticICPSettings(iters=8))
    moved = elastic_icp(case, start, ElasticICPSettings(iters=8, pose="prior"), anchor=start)
    assert held.transform is start and held.moved_deg == 0.0
    assert rotation_angle_deg(moved.transform.rotation, gt.transform.rotation) < 2.0, moved.moved_deg
    assert mean_tre(case, moved.warped) < mean_tre(case, held.warped) - 0.5
    t, omega, _ = rigid_part(torch.as_tensor(moved.displacement),
                             torch.as_tensor(case.preop.vertices, dtype=torch.float64))
    scale = float(np.abs(moved.displacement).max())
    assert float(t.norm()) < 1e-3 * scale and float(omega.norm()) * 100.0 < 1e-2 * scale, (t, omega)


@pytest.mark.slow
def test_a_strong_pose_prior_keeps_the_pose_at_its_anchor(fem_case):
    """The same turned start with a prior of σ 1° and 1 mm at full data weight, centred on the
    start: the pose stays within a fraction of it, so the prior, not the data, decides."""
    case, gt = clean_views(fem_case), fem_case.gt
    start = _turned(gt.transform, case.preop.vertices.mean(0), 4.0)
    s = ElasticICPSettings(iters=8, pose="prior", pose_prior_weight=1.0, pose_prior_deg=1.0, pose_prior_mm=1.0,
                           pose_prior_axial_mm=1.0)
    r = elastic_icp(case, start, s, anchor=start)
    free = elastic_icp(case, start, ElasticICPSettings(iters=8, pose="prior"), anchor=start)
    assert r.moved_deg < 0.25 * free.moved_deg and r.moved_mm < 0.5, (r.moved_deg, r.moved_mm, free.moved_deg)


def test_the_pose_prior_splits_about_the_views_line_of_sight():
    """pose_prior_matrix: a turn about the views' mean line of sight costs (angle / σ_roll)², a
    tilt across it (angle / σ)², a shift across it (mm / σ_mm)², and a shift along it nothing
    (σ = 0: free) — each measured in the world, the matrix being in the preop frame."""
    from v2r.io.case import load_case
    from v2r.nonrigid.elastic_icp import pose_prior_matrix

    case = load_case(CASES / "p2ilf-rigid")
    pose = case.gt.transform
    centre = case.preop.vertices.mean(0)
    s = ElasticICPSettings(pose="prior", pose_prior_deg=2.0, pose_prior_roll_deg=5.0, pose_prior_mm=3.0,
                           pose_prior_axial_mm=0.0)
    p = pose_prior_matrix(case, pose, centre, s)
    c = pose.apply(centre[None])[0]
    eyes = [v.camera.world_from_camera[:3, 3] for v in case.views]
    los = sum((c - e) / np.linalg.norm(c - e) for e in eyes)
    los /= np.linalg.norm(los)
    across = np.cross(los, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    r, sr = pose.rotation, pose.scale * pose.rotation

    def cost(tau_world, omega_world):  # a world motion expressed in the preop frame
        q = np.concatenate([np.linalg.solve(sr, tau_world), r.T @ omega_world])
        return float(q @ p @ q)

    a = np.radians(1.0)
    assert cost(np.zeros(3), a * los) == pytest.approx((1.0 / 5.0) ** 2, rel=1e-6)
    assert cost(np.zeros(3), a * across) == pytest.approx((1.0 / 2.0) ** 2, rel=1e-6)
    assert cost(1.5 * across, np.zeros(3)) == pytest.approx((1.5 / 3.0) ** 2, rel=1e-6)
    assert cost(10.0 * los, np.zeros(3)) == pytest.approx(0.0, abs=1e-9)


def test_the_pose_prior_of_views_from_opposite_sides_is_finite():
    """Two views looking at the liver from opposite sides have no mean line of sight; the
    prior then splits about the first view's and stays finite (no 0 / 0)."""
    from types import SimpleNamespace

    from v2r.nonrigid.elastic_icp import pose_prior_matrix
    from v2r.geometry.transform import Similarity

    def view(eye):
        pose = np.eye(4)
        pose[:3, 3] = eye
        return SimpleNamespace(camera=SimpleNamespace(world_from_camera=pose))

    case = SimpleNamespace(views=[view([0.0, 0.0, -100.0]), view([0.0, 0.0, 100.0])])
    s = ElasticICPSettings(pose="prior", pose_prior_deg=2.0, pose_prior_roll_deg=4.0, pose_prior_mm=3.0)
    p = pose_prior_matrix(case, Similarity(1.0, np.eye(3), np.zeros(3)), np.zeros(3), s)
    assert np.isfinite(p).all()
    # about z (the first view's line of sight) the turn's σ, across it the tilt's
    assert p[5, 5] == pytest.approx(1.0 / np.radians(4.0) ** 2) and p[3, 3] == pytest.approx(1.0 / np.radians(2.0) ** 2)


@pytest.mark.slow
def test_pose_information_says_a_deformation_can_imitate_a_turn_of_the_seen_patch(fem_case):
    """At the end of the fit, the clouds pin the rotation to a few degrees per mm² of mean
    squared residual with the liver held; once it may deform, far less (marginalising the
    deformation can only remove information), and the tolerances grow with less information."""
    from v2r.nonrigid.elastic_icp import PoseInformation, pose_information

    s = ElasticICPSettings(iters=6)
    case = clean_views(fem_case)
    r = elastic_icp(case, fem_case.gt.transform, s)
    info = pose_information(case, r, s)
    assert info.matched > 1000
    held, free = info.rotation_tolerance_deg(False), info.rotation_tolerance_deg(True)
    assert np.all(np.isfinite(held)) and np.all(held < 30.0), held
    assert np.all(free > 3.0 * held), (held, free)
    # the held information dominates the re-deformed one (up to the elastic ridge)
    assert np.linalg.eigvalsh(info.rigid - info.deformable).min() > -1e-6 * np.abs(info.rigid).max()
    weaker = PoseInformation(0.25 * info.rigid, 0.25 * info.deformable, info.matched)
    assert np.allclose(weaker.rotation_tolerance_deg(False), 2.0 * held)


@pytest.mark.slow
def test_a_denser_cloud_of_the_same_surface_weighs_the_same(fem_case):
    """Every observed point given twice (a cloud twice as dense, no new information): with
    ``data_points`` at the original size each spring halves, so the fit is the original's;
    without the cap (``data_points`` as large as the cloud) the data term doubles and the fit
    follows the clouds more closely, a different result. The pose moves too (``pose = "prior"``),
    whose prior is scaled by the same total weight."""
    case = clean_views(fem_case)
    n = max(len(v.points) for v in case.views)
    doubled = dataclasses.replace(case, views=tuple(dataclasses.replace(v, points=np.concatenate([v.points, v.points]))
                                                    for v in case.views))
    s = ElasticICPSettings(iters=4, pose="prior", obs_points=4 * n, data_points=n)
    once = elastic_icp(case, fem_case.gt.transform, s)
    twice = elastic_icp(doubled, fem_case.gt.transform, s)
    assert np.allclose(twice.warped, once.warped, atol=1e-6)
    uncapped = elastic_icp(doubled, fem_case.gt.transform, replace(s, data_points=4 * n))
    assert np.abs(uncapped.warped - once.warped).max() > 1e-3


def test_the_depth_design_moves_a_point_as_its_depth_model_says():
    """A camera-frame point (x, y, z) under θ = (scale, tilt_x, tilt_y, shift) lands where
    z' = scale z + tilt_x x + tilt_y y + shift puts it on its own ray (issue 34's depth model)."""
    from v2r.nonrigid.elastic_icp import depth_design

    rng = np.random.default_rng(0)
    q = np.column_stack([rng.uniform(-30, 30, (50, 2)), rng.uniform(60, 140, 50)])  # camera frame, mm
    turn = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    ray, slope = q @ turn.T, q[:, :2] / q[:, 2:3]  # the world ray of each point, camera at the origin
    theta = np.array([1.02, -0.015, 0.01, 2.5])
    moved = (depth_design(ray, slope) @ theta)[:, None] * ray @ turn  # back in the camera frame
    z = 1.02 * q[:, 2] - 0.015 * q[:, 0] + 0.01 * q[:, 1] + 2.5
    np.testing.assert_allclose(moved[:, 2], z, rtol=1e-12)
    np.testing.assert_allclose(moved[:, :2] / moved[:, 2:3], slope, rtol=1e-12)  # on its ray


@pytest.mark.parametrize("key, value", [("depth_model", "free"), ("silhouette_sides", "inside"),
                                        ("support_motion", "glued")])
def test_an_unknown_choice_is_refused(key, value):
    with pytest.raises(ValueError, match=f"{key} '{value}' is not one of"):
        ElasticICPSettings(**{key: value})


@pytest.mark.slow
def test_a_solved_depth_takes_up_a_tilted_and_scaled_view_that_the_held_one_bends_to(fem_case):
    """Exact clouds at the true pose with each view's depth tilted 3 % across the image and
    scaled 2 %: held at no correction, the nodes bend the seen surface to follow the bias; with
    the depth solved (its prior loose enough to let the data speak) the liver ends nearer the
    truth and the recovered factors undo part of the bias (not all: a scale of a seen patch
    trades against a push of it along the line of sight, which the elastic model allows)."""
    gt = fem_case.gt
    clean = clean_views(fem_case)
    views = []
    for v in clean.views:
        q = np.asarray(v.points)
        views.append(dataclasses.replace(v, points=q * (1.02 + 0.03 * q[:, :1] / q[:, 2:3])))
    biased = dataclasses.replace(clean, views=tuple(views))
    s = ElasticICPSettings(iters=6)
    held = elastic_icp(biased, gt.transform, s)
    solved = elastic_icp(biased, gt.transform, replace(s, depth_model="solve", depth_prior_weight=0.01,
                                                        depth_tilt_sigma=0.05))
    assert mean_tre(biased, solved.warped) < mean_tre(biased, held.warped) - 0.2, (
        mean_tre(biased, held.warped), mean_tre(biased, solved.warped))
    for d in solved.depth_corrections:
        # z (1.02 + 0.03 x/z) · f = z: f ≈ 0.980 − 0.029 x/z; both move that way
        assert d["scale"] < 0.998 and d["tilt_x"] < -0.01 and abs(d["tilt_y"]) < 0.01, d
        assert d["shift_mm"] == 0.0  # σ = 0: held
    assert held.depth_corrections[0] == {"scale": 1.0, "tilt_x": 0.0, "tilt_y": 0.0}


def test_each_views_robust_scale_follows_its_own_spread_within_its_bounds():
    """``robust_scale = "view"``: a tight view gets a tight kernel (its spread times the factor),
    a loose one is capped at ``robust_mm``, and a view of identical residuals stays at the floor;
    the spread is about the view's median, so a biased but tight view is still tight."""
    from v2r.nonrigid.elastic_icp import view_scales

    rng = np.random.default_rng(0)
    e = np.concatenate([rng.normal(0.0, 0.5, 2000), rng.normal(0.0, 5.0, 2000), np.full(10, 0.2),
                        rng.normal(4.0, 0.5, 2000)])
    view = np.repeat([0, 1, 2, 3], [2000, 2000, 10, 2000])
    s = ElasticICPSettings(robust_scale="view", robust_view_factor=2.5, robust_floor_mm=1.0, robust_mm=3.0)
    got = view_scales(e, view, s)
    assert got.shape == (4,)
    assert abs(got[0] - 1.25) < 0.1 and got[1] == 3.0 and got[2] == 1.0 and abs(got[3] - 1.25) < 0.1, got


@pytest.mark.slow
def test_a_depth_held_by_a_stiff_prior_gives_the_held_depths_fit_with_a_moving_pose(fem_case):
    """The joint step of nodes, pose and depth (``_depth_step``) reduces to the pose-only step
    when the depth prior holds it: the same warped liver and pose within a few hundredths of a mm,
    from a turned start so that the pose has to move."""
    from v2r.geometry.transform import Similarity, rotation_from_axis_angle

    gt = fem_case.gt
    turned = gt.transform.compose(Similarity(1.0, rotation_from_axis_angle(np.radians([2.0, 0.0, 1.0])), np.zeros(3)))
    s = ElasticICPSettings(iters=4, pose="prior")
    held = elastic_icp(fem_case, turned, s)
    solved = elastic_icp(fem_case, turned, replace(s, depth_model="solve", depth_prior_weight=1e9))
    assert np.abs(solved.warped - held.warped).max() < 0.05
    assert abs(solved.moved_deg - held.moved_deg) < 0.01 and held.moved_deg > 0.1
    assert max(abs(d["scale"] - 1.0) + abs(d["tilt_x"]) for d in solved.depth_corrections) < 1e-6


def test_the_silhouettes_pull_back_a_rim_that_spills_over_the_mask(fem_case):
    """From the true pose, the undeformed rim spills over the deformed liver's masks in places;
    with the silhouettes in the stage (``silhouette_sides = "outside"``) less of the final rim
    lies outside the masks than without them, and the seen surface is still fitted."""
    from v2r.render.contour import contour_term, mask_field
    from v2r.nonrigid.elastic_icp import _problem

    gt = fem_case.gt
    s = ElasticICPSettings(iters=4)
    sil = replace(s, silhouette_weight=1.0, silhouette_sides="outside")
    pb = _problem(fem_case, sil, None, 0)

    def spill(r):
        y = r.transform.apply(pb.xs + np.asarray(pb.link @ r.u))
        n = pb.ns @ r.transform.rotation.T
        e = np.concatenate([contour_term(y, n, v.camera, mask_field(v.mask, ~v.ignore if v.ignore is not None
                                                                   else None), pb.spacing_mm).residual
                            for v in fem_case.views])
        return float(np.clip(e, 0, None).mean())

    without, with_ = elastic_icp(fem_case, gt.transform, s), elastic_icp(fem_case, gt.transform, sil)
    assert spill(with_) < 0.8 * spill(without), (spill(without), spill(with_))
    assert with_.rms_mm[-1] < 1.2 * without.rms_mm[-1]


def test_the_unseen_prior_holds_the_nodes_far_from_the_data(fem_case):
    """``unseen_prior_weight``: ρ is 0 at the nodes near the observed points and 1 far from
    them; a strong prior shrinks the far nodes' displacement and leaves the near ones' close."""
    from v2r.nonrigid.elastic_icp import preop_items, unseen_weights

    gt = fem_case.gt
    s = ElasticICPSettings(iters=4)
    model = preop_items(fem_case.preop.vertices, fem_case.preop.faces, s)[0]
    rho = unseen_weights(fem_case, model, gt.transform, None, s)
    assert rho.min() == 0.0 and rho.max() == 1.0
    free, held = elastic_icp(fem_case, gt.transform, s), elastic_icp(fem_case, gt.transform,
                                                                     replace(s, unseen_prior_weight=10.0))
    far = np.linalg.norm(held.u[rho == 1.0], axis=1).mean() / np.linalg.norm(free.u[rho == 1.0], axis=1).mean()
    near = np.linalg.norm(held.u[rho == 0.0] - free.u[rho == 0.0], axis=1).mean()
    assert far < 0.5 and near < np.linalg.norm(free.u[rho == 0.0], axis=1).mean(), (far, near)


def test_a_posterior_support_holds_the_most_posterior_nodes_and_needs_the_cases_frame(fem_case):
    """``support_fraction`` with the case's posterior (synth records the FEM's), held at u = 0
    (``support_motion = "held"``): the nodes beyond the plane leaving that fraction of the
    vertices behind it do not move; the rest deform. Without a posterior the setting changes nothing, bit for bit."""
    from v2r.nonrigid.elastic_icp import preop_items, support_nodes

    assert fem_case.posterior is not None and abs(np.linalg.norm(fem_case.posterior) - 1.0) < 1e-12
    gt = fem_case.gt
    s = ElasticICPSettings(iters=3, support_fraction=0.1, support_motion="held")
    model = preop_items(fem_case.preop.vertices, fem_case.preop.faces, s)[0]
    held = support_nodes(model, fem_case.preop.vertices, fem_case.posterior, 0.1)
    h = model.nodes @ fem_case.posterior
    assert 3 <= len(held) < 0.5 * model.n_nodes and h[held].min() > np.median(h)
    r = elastic_icp(fem_case, gt.transform, s)
    assert r.support_nodes == len(held) and r.to_json()["support_nodes"] == len(held)
    assert np.abs(r.u[held]).max() < 1e-9 and np.abs(r.u).max() > 0.5  # held to round-off by the Schur solve
    # the same fit on the case without its frame: the rigid-part gauge, as with the setting off
    no_frame = dataclasses.replace(fem_case, posterior=None)
    a, b = elastic_icp(no_frame, gt.transform, s), elastic_icp(no_frame, gt.transform, replace(s, support_fraction=0.0))
    assert a.support_nodes == 0 and np.array_equal(a.u, b.u)


def test_a_rigid_support_moves_as_one_body_and_keeps_the_zero_rigid_part(fem_case):
    """``support_motion = "rigid"`` (the default): the held nodes' displacement is one rigid
    motion, not zero, and the displacement's rigid part over the vertices stays zero (the
    gauge of a fit without a support), so the pose is the whole liver's. Checked on the
    displacement the fit returns, not on the rows it solves with."""
    from v2r.nonrigid import elastic
    from v2r.nonrigid.elastic_icp import preop_items, support_nodes

    gt = fem_case.gt
    s = ElasticICPSettings(iters=3, support_fraction=0.1)
    assert s.support_motion == "rigid"
    model = preop_items(fem_case.preop.vertices, fem_case.preop.faces, s)[0]
    held = support_nodes(model, fem_case.preop.vertices, fem_case.posterior, 0.1)
    r = elastic_icp(fem_case, gt.transform, s)
    assert r.support_nodes == len(held) >= 3
    u = r.u.reshape(-1)
    assert np.abs(elastic.rigid_rows(model) @ u).max() < 1e-8 * np.abs(u).max()
    nodes = model.nodes[held]
    basis = elastic.rigid_motions(nodes, nodes.mean(0))
    motion, *_ = np.linalg.lstsq(basis, r.u[held].reshape(-1), rcond=None)
    strain = np.abs(basis @ motion - r.u[held].reshape(-1)).max()
    assert strain < 1e-8 * np.abs(u).max() and np.abs(r.u[held]).max() > 1e-3, (strain, np.abs(r.u[held]).max())
    # the rest deforms, and differently from a support held at u = 0
    other = elastic_icp(fem_case, gt.transform, replace(s, support_motion="held"))
    assert np.abs(r.u).max() > 0.5 and not np.allclose(r.warped, other.warped, atol=1e-3)


def test_coarse_steps_at_the_models_own_stiffness_are_plain_steps(fem_case):
    """The stiffness schedule adds its steps before ``iters``: at ``coarse_stiffness = 1`` they are
    ordinary Gauss-Newton steps, so 2 coarse + 2 steps give the 4-step fit."""
    gt = fem_case.gt
    s = ElasticICPSettings(iters=4, pose="prior", tolerance_mm=0.0)
    plain = elastic_icp(fem_case, gt.transform, s)
    sched = elastic_icp(fem_case, gt.transform, replace(s, iters=2, coarse_steps=2, coarse_stiffness=1.0))
    assert sched.iterations == plain.iterations == 4
    assert np.allclose(sched.u, plain.u, atol=1e-9) and np.allclose(sched.rms_mm, plain.rms_mm)


@pytest.mark.slow
def test_stiff_first_steps_move_the_pose_before_the_nodes_bend(fem_case):
    """From the true pose shifted 8 mm and turned 6° (exact clouds, the weak prior centred on
    that start), two steps leave the pose far off; six bend the model to take up much of the
    misfit (|u| well above the case's 12 mm); four steps at a 100 times stiffer model first, then
    two, end as close to the truth as six with half the bending."""
    from v2r.geometry.transform import Similarity

    case, gt = clean_views(fem_case), fem_case.gt
    t = gt.transform
    centre = case.preop.vertices.mean(0)[None]
    shifted = Similarity(t.scale, t.rotation, t.translation + np.array([8.0, 0.0, 0.0]))
    start = _turned(shifted, t.apply(centre)[0], 6.0)
    s = ElasticICPSettings(iters=2, pose="prior", tolerance_mm=0.0)
    two = elastic_icp(case, start, s, anchor=start)
    six = elastic_icp(case, start, replace(s, iters=6), anchor=start)
    sched = elastic_icp(case, start, replace(s, coarse_steps=4, coarse_stiffness=100.0), anchor=start)
    off = lambda r: float(np.linalg.norm(r.transform.apply(centre) - t.apply(centre)))  # noqa: E731
    assert sched.iterations == six.iterations == 6
    assert off(sched) < 0.5 * off(two), (off(sched), off(two))
    assert mean_tre(case, sched.warped) <= mean_tre(case, six.warped) + 0.1, (mean_tre(case, sched.warped),
                                                                              mean_tre(case, six.warped))
    assert np.abs(sched.u).max() < 0.6 * np.abs(six.u).max(), (np.abs(sched.u).max(), np.abs(six.u).max())


def test_a_searched_start_gets_the_coarse_steps_and_a_given_one_does_not():
    """``searched_coarse_steps`` replaces ``coarse_steps`` for a searched start only: a given
    start is a measurement whose pose has no far to go."""
    s = ElasticICPSettings(iters=6, searched_coarse_steps=10)
    assert s.for_start(False).coarse_steps == 10 and s.for_start(True).coarse_steps == 0
    both = ElasticICPSettings(iters=6, coarse_steps=3)
    assert both.for_start(True).coarse_steps == both.for_start(False).coarse_steps == 3


def test_a_given_start_can_be_held_more_firmly_than_a_searched_one():
    s = ElasticICPSettings(pose_prior_weight=1e-3, given_prior_weight=1e-2, given_axial_mm=3.0)
    assert s.for_start(True).pose_prior_weight == 1e-2 and s.for_start(True).pose_prior_axial_mm == 3.0
    assert s.for_start(False).pose_prior_weight == 1e-3 and s.for_start(False).pose_prior_axial_mm == 0.0
