"""v2r.rigid: features, mutual matches, PROSAC, trimmed ICP, rigid_seed()."""

from dataclasses import replace

import numpy as np
import pytest

from v2r.evaluation.metrics import rigid_errors
from v2r.rigid import RigidSettings, rigid_seed
from v2r.rigid.features import mls_project, voxel_downsample
from v2r.rigid.icp import ModelSurface, residuals, trimmed_icp_point_to_plane, trimmed_icp_point_to_point, trimmed_rms
from v2r.rigid.matches import mutual_matches
from v2r.rigid.seed import placement_check
from v2r.rigid.prosac import precheck, prosac, prosac_pool_sizes, prosac_samples, umeyama_batch
from v2r.synth.cases import synthesize
from v2r.geometry.transform import Similarity, rotation_from_axis_angle, umeyama


@pytest.fixture(scope="module")
def rigid_settings(small_settings):
    return replace(small_settings, deform="none", noise=False, visible_fraction=(0.25, 0.25))


@pytest.fixture(scope="module")
def clean_case(liver_mesh, rigid_settings):
    """A noise-free rigid 320 x 180 case, about a quarter of the liver seen."""
    return synthesize(liver_mesh, 21, rigid_settings)


def _random_similarity(rng, scale=1.0):
    return Similarity(scale, rotation_from_axis_angle(rng.normal(size=3)), rng.normal(size=3) * 50)


# ---------------------------------------------------------------- PROSAC sampling

def test_prosac_pool_grows_from_the_best_ranked_matches():
    n, t = 200, 5000
    pool = prosac_pool_sizes(n, t, ramp_samples=2000)
    assert pool[0] == 3 and pool[-1] == n
    assert (np.diff(pool) >= 0).all()
    samples = prosac_samples(n, t, np.random.default_rng(0), ramp_samples=2000)
    assert samples.shape == (t, 3)
    # every sample comes from the current pool, with three distinct matches
    assert (samples.max(1) < pool).all()
    assert (np.sort(samples, 1)[:, 1:] != np.sort(samples, 1)[:, :-1]).all()
    # the first samples use only the top-ranked matches; the newest pool member is in each growing sample
    assert samples[:50].max() < 60
    grown = np.nonzero(pool < n)[0]
    assert (samples[grown, 2] == pool[grown] - 1).all()
    # the best ten matches are drawn far more often early on than the worst ten
    early = samples[:1000].ravel()
    assert (early < 10).sum() > 10 * max((early >= n - 10).sum(), 1)


def test_prosac_samples_are_reproducible():
    a = prosac_samples(150, 3000, np.random.default_rng(7), ramp_samples=1000)
    b = prosac_samples(150, 3000, np.random.default_rng(7), ramp_samples=1000)
    c = prosac_samples(150, 3000, np.random.default_rng(8), ramp_samples=1000)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def _planted_matches(rng, n_in=25, n_out=400, inliers_first=True):
    """Matches whose inliers are ranked first (or last) and the transform they obey."""
    tf = _random_similarity(rng, 1.05)
    src = rng.uniform(-80, 80, size=(n_in + n_out, 3))
    dst = tf.apply(src)
    dst[n_in:] = rng.uniform(-80, 80, size=(n_out, 3)) + tf.translation
    normals = rng.normal(size=src.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    dst_n = normals @ tf.rotation.T
    dst_n[n_in:] = normals[n_in:]
    order = np.arange(n_in + n_out) if inliers_first else np.arange(n_in + n_out)[::-1]
    return tf, src[order], dst[order], normals[order], dst_n[order]


PROSAC_KW = dict(scale_bounds=(0.8, 1.25), tol=2.0, min_edge=10.0, normal_tol_deg=20.0, max_samples=40000,
                 ramp_samples=20000, confidence=0.999, keep=5, distinct_deg=5.0, distinct_mm=5.0)


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_prosac_finds_planted_inliers_early_when_ranked_first(seed):
    rng = np.random.default_rng(seed)
    tf, src, dst, sn, dn = _planted_matches(rng)
    res = prosac(src, dst, sn, dn, np.random.default_rng(0), **PROSAC_KW)
    best = res.hypotheses[0]
    assert best.inliers >= 25
    assert np.degrees(np.arccos(np.clip((np.trace(best.rotation.T @ tf.rotation) - 1) / 2, -1, 1))) < 0.5
    assert abs(best.scale - 1.05) < 0.01
    # Ranked first, the inliers are all-inlier samples from the very start.
    assert best.drawn_at < 100
    # Ranked last, PROSAC still finds them, but only once its growing pool reaches them.
    _, src2, dst2, sn2, dn2 = _planted_matches(np.random.default_rng(seed), inliers_first=False)
    late = prosac(src2, dst2, sn2, dn2, np.random.default_rng(0), **PROSAC_KW)
    found = [h for h in late.hypotheses if h.inliers >= 25]
    assert found and found[0].drawn_at > 100 * max(best.drawn_at, 1)


def test_prosac_is_reproducible():
    tf, src, dst, sn, dn = _planted_matches(np.random.default_rng(4), n_in=15, n_out=300)
    a = prosac(src, dst, sn, dn, np.random.default_rng(1), **PROSAC_KW)
    b = prosac(src, dst, sn, dn, np.random.default_rng(1), **PROSAC_KW)
    assert len(a.hypotheses) == len(b.hypotheses) > 0
    for ha, hb in zip(a.hypotheses, b.hypotheses):
        np.testing.assert_array_equal(ha.rotation, hb.rotation)
        np.testing.assert_array_equal(ha.translation, hb.translation)
        assert ha.scale == hb.scale and ha.sample == hb.sample


def test_umeyama_batch_agrees_with_transform_umeyama_and_clamps_scale():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(6, 3, 3)) * 30
    tfs = [_random_similarity(rng, s) for s in (0.9, 1.0, 1.1, 1.2, 1.5, 0.5)]
    dst = np.stack([t.apply(p) for t, p in zip(tfs, src)]) + rng.normal(size=src.shape) * 0.1
    s, r, t = umeyama_batch(src, dst, (0.8, 1.25))
    for i in range(4):
        ref = umeyama(src[i], dst[i])
        assert s[i] == pytest.approx(ref.scale, rel=1e-9)
        np.testing.assert_allclose(r[i], ref.rotation, atol=1e-9)
        np.testing.assert_allclose(t[i], ref.translation, atol=1e-7)
    assert s[4] == 1.25 and s[5] == 0.8


def test_precheck_enforces_scale_bounds_and_handedness():
    rng = np.random.default_rng(6)
    tri = np.array([[0, 0, 0], [40.0, 0, 0], [0, 30.0, 0]])
    n = np.tile([0, 0, 1.0], (3, 1))
    rot = rotation_from_axis_angle(rng.normal(size=3))

    def check(scale, mirror=False):
        d = tri * scale
        dn = n.copy()
        if mirror:
            d = d * np.array([-1, 1, 1])
        d = d @ rot.T
        dn = dn @ rot.T
        return bool(precheck(tri[None], d[None], n[None], dn[None], (0.8, 1.25), 1.0, 5.0, np.radians(20))[0])

    assert check(1.0) and check(1.1) and check(0.85)
    assert not check(1.5) and not check(0.6)
    assert not check(1.0, mirror=True)


# ---------------------------------------------------------------- matches and features

def test_mutual_matches_keep_only_mutual_pairs_best_first():
    rng = np.random.default_rng(0)
    model = rng.random((50, 33))
    perm = rng.permutation(50)[:20]
    obs = model[perm] + rng.normal(size=(20, 33)) * np.linspace(0.001, 0.05, 20)[:, None]
    obs = np.concatenate([obs, model[[3, 3]] + 0.2])  # two observations competing for one model point
    m = mutual_matches(obs, model)
    assert set(m.obs.tolist()) >= set(range(20)) - {i for i in range(20) if perm[i] == 3}
    np.testing.assert_array_equal(m.model[m.obs < 20], perm[m.obs[m.obs < 20]])
    assert (np.diff(m.ratio) >= 0).all()
    # at most one of the competing observations survives, since mutuality is exact
    assert ((m.obs >= 20).sum()) <= 1


def test_voxel_downsample_and_mls_denoise_a_plane():
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(0, 100, (20000, 2)), rng.normal(size=20000) * 0.5]
    d, _ = voxel_downsample(p, 5.0)
    assert 400 <= len(d) < 1000  # (100 / 5)^2 cells across, one or two deep
    assert np.abs(d[:, 2]).std() < 0.25  # averaging tens of points per cell
    s = mls_project(d, 12.0)
    assert np.abs(s[:, 2]).std() < 0.5 * np.abs(d[:, 2]).std()


# ---------------------------------------------------------------- trimmed ICP

def _patch_and_outliers(case, n_out=400, seed=0):
    obs = np.concatenate([v.points_world for v in case.views])[::4]
    rng = np.random.default_rng(seed)
    out = obs[rng.integers(len(obs), size=n_out)] + rng.normal(size=(n_out, 3)) * 25
    return np.concatenate([obs, out])


def test_trimmed_icp_recovers_a_partial_overlap(clean_case):
    """A quarter of the liver seen, plus 15 % gross outliers, from a 4 degree / 6 mm error."""
    case = clean_case
    obs = _patch_and_outliers(case)
    centre = case.preop.vertices.mean(0)
    model = ModelSurface(case.preop.vertices - centre, case.preop.faces, 1.0, np.random.default_rng(0))
    truth = case.gt.transform.compose(Similarity(1.0, np.eye(3), centre))  # centred model -> world
    rng = np.random.default_rng(1)
    axis = rng.normal(size=3)
    init = Similarity(1.0, rotation_from_axis_angle(axis / np.linalg.norm(axis) * np.radians(4)) @ truth.rotation,
                      truth.translation + np.array([4.0, -3.0, 3.0]))
    kw = dict(trim=0.8, max_dist=15.0)
    p2p = trimmed_icp_point_to_point(obs, model, init, scale_bounds=(0.8, 1.25), iterations=15, **kw)
    p2l = trimmed_icp_point_to_plane(obs, model, p2p.pose, scale_bounds=(0.8, 1.25), kernel_mm=3.0, **kw)
    e = rigid_errors(p2l.pose, truth)
    assert e["rre_deg"] < 0.05 and e["rte_mm"] < 0.1 and abs(p2l.pose.scale - 1) < 1e-3
    assert trimmed_rms(residuals(obs, model, p2l.pose, exact=True), 0.8) < 0.05
    # without trimming, the outliers pull the fit away
    loose = trimmed_icp_point_to_point(obs, model, init, scale_bounds=(0.8, 1.25), trim=1.0, max_dist=np.inf)
    assert rigid_errors(loose.pose, truth)["rte_mm"] > 5 * e["rte_mm"]


def test_a_shrunken_liver_is_never_preferred(clean_case):
    """Scored observation -> model, a liver shrunk onto the patch fits worse than the truth,
    and ICP started from it grows back to the true scale instead of collapsing."""
    case = clean_case
    obs = np.concatenate([v.points_world for v in case.views])[::3]
    centre = case.preop.vertices.mean(0)
    model = ModelSurface(case.preop.vertices - centre, case.preop.faces, 1.0, np.random.default_rng(0))
    truth = case.gt.transform.compose(Similarity(1.0, np.eye(3), centre))
    # shrink about the observations' centroid, so the small liver still sits on the patch
    c = obs.mean(0)
    shrunk = Similarity(0.85, truth.rotation, c + 0.85 * (truth.translation - c))
    assert trimmed_rms(residuals(obs, model, shrunk), 0.9) > 5 * trimmed_rms(residuals(obs, model, truth), 0.9)
    kw = dict(scale_bounds=(0.8, 1.25), trim=0.9, max_dist=20.0)
    p2p = trimmed_icp_point_to_point(obs, model, shrunk, iterations=15, **kw)
    p2l = trimmed_icp_point_to_plane(obs, model, p2p.pose, kernel_mm=5.0, iterations=40, **kw)
    assert p2l.pose.scale == pytest.approx(1.0, abs=0.01)
    assert rigid_errors(p2l.pose, truth)["rre_deg"] < 0.5


# ---------------------------------------------------------------- rigid_seed

@pytest.mark.slow
def test_rigid_seed_registers_a_clean_case_and_is_reproducible(clean_case):
    a = rigid_seed(clean_case, RigidSettings(), seed=3)
    e = rigid_errors(a.transform, clean_case.gt.transform)
    assert e["rre_deg"] < 0.2 and e["rte_mm"] < 1.0
    assert not a.low_confidence and a.inlier_ratio > 0.95 and a.dice > 0.95
    b = rigid_seed(clean_case, RigidSettings(), seed=3)
    np.testing.assert_array_equal(a.transform.rotation, b.transform.rotation)
    np.testing.assert_array_equal(a.transform.translation, b.transform.translation)
    assert a.transform.scale == b.transform.scale
    assert set(a.timings) >= {"features", "matching", "prosac", "refine", "total"}


def test_rigid_seed_takes_external_matches_with_confidence(clean_case):
    """Matches from elsewhere (a learned matcher) replace FPFH's: 60 % wrong ones, ranked
    behind the right ones by confidence, still give the true pose through PROSAC + ICP."""
    from v2r.geometry.mesh import outward_vertex_normals
    from v2r.rigid import ExternalMatches

    rng = np.random.default_rng(0)
    gt = clean_case.gt.transform
    v = np.asarray(clean_case.preop.vertices)
    n = outward_vertex_normals(v, clean_case.preop.faces)
    good = rng.choice(len(v), 40, replace=False)
    bad_model, bad_obs = rng.choice(len(v), 60), rng.choice(len(v), 60)
    m = ExternalMatches(np.concatenate([v[good], v[bad_model]]), np.concatenate([n[good], n[bad_model]]),
                        gt.apply(np.concatenate([v[good], v[bad_obs]])),
                        np.concatenate([n[good], n[bad_obs]]) @ gt.rotation.T,
                        np.linspace(1.0, 0.1, 100), method="test")
    r = rigid_seed(clean_case, RigidSettings(), seed=0, matches=m)
    e = rigid_errors(r.transform, gt)
    assert e["rre_deg"] < 0.3 and e["rte_mm"] < 1.5 and not r.low_confidence
    assert r.method == "test" and r.n_matches == 100 and "features" not in r.timings
    with pytest.raises(ValueError, match="prosac"):
        rigid_seed(clean_case, RigidSettings(method="weak"), seed=0, matches=m)


@pytest.mark.parametrize("axis, local", [(0, [0.0, 0.0, 1.0]), (1, [0.0, 1.0, 0.0]), (2, [1.0, 0.0, 0.0])])
def test_a_patch_matched_the_wrong_way_round_is_flipped_back_and_placed_by_the_votes(axis, local):
    """patch_flipped: half a turn about each of the observed patch's principal axes (0 its
    normal, 1 and 2 in its plane, shorter first), then the translation most matches agree on.
    A pose flipped about one of them (and placed elsewhere) comes back to the truth in that
    axis's flip; a third of the matches wrong do not move it."""
    from v2r.geometry.transform import rotation_angle_deg
    from v2r.rigid.seed import _Putative, patch_flipped

    rng = np.random.default_rng(4)
    # a gently curved patch, symmetric on a grid (its principal axes exact): normal z, long axis x
    xy = np.stack(np.meshgrid(np.linspace(-40, 40, 20), np.linspace(-20, 20, 15)), -1).reshape(-1, 2)
    src = np.column_stack([xy, 0.004 * (xy ** 2).sum(1)])
    truth = Similarity(1.0, rotation_from_axis_angle(np.array([0.3, -0.5, 0.2])), np.array([5.0, -8.0, 120.0]))
    dst = truth.apply(src)
    wrong_dst = dst.copy()
    wrong = rng.choice(len(src), 100, replace=False)
    wrong_dst[wrong] = rng.uniform(-60, 60, size=(100, 3)) + dst.mean(0)
    matches = _Putative(src, wrong_dst, np.zeros_like(src), np.zeros_like(src), dst)
    turn = truth.rotation @ np.array(local)
    flipped = Similarity(1.1, rotation_from_axis_angle(turn * np.pi) @ truth.rotation, np.array([40.0, 0.0, 90.0]))
    back = patch_flipped(flipped, dst, matches, tol_mm=2.0)[axis]
    assert back.scale == 1.0
    assert rotation_angle_deg(back.rotation, truth.rotation) < 2.0
    assert rotation_angle_deg(flipped.rotation, truth.rotation) > 179.0
    assert np.abs(back.apply(src) - dst).max() < 2.0


def test_the_patch_flip_does_not_move_a_sound_seed(clean_case):
    """The flipped lead competes and loses where the seed is right; a flip that lost on
    residual is left out of the candidates, so the TTO's start does not rank it again."""
    on = rigid_seed(clean_case, RigidSettings(), seed=3)
    off = rigid_seed(clean_case, RigidSettings(patch_flip=False), seed=3)
    assert len(on.candidates) == len(off.candidates)
    for a, b in zip(on.candidates, off.candidates):
        np.testing.assert_array_equal(a.transform.rotation, b.transform.rotation)
    assert not on.low_confidence


@pytest.mark.slow
def test_true_scale_1_1_is_recovered(liver_mesh, rigid_settings):
    case = synthesize(liver_mesh, 22, replace(rigid_settings, scale=1.1))
    r = rigid_seed(case, RigidSettings(), seed=0)
    assert r.transform.scale == pytest.approx(1.1, abs=0.01)
    assert rigid_errors(r.transform, case.gt.transform)["rre_deg"] < 0.5
    # pinned to s = 1 the same case fits worse
    fixed = rigid_seed(case, RigidSettings(scale="fixed"), seed=0)
    assert fixed.transform.scale == 1.0 and fixed.rms_mm > 2 * r.rms_mm


def test_scale_stays_within_its_bounds(liver_mesh, rigid_settings):
    """A liver shown at 0.7 of its size: the best the bounds allow is 0.8, never below."""
    case = synthesize(liver_mesh, 23, replace(rigid_settings, scale=0.7))
    r = rigid_seed(case, RigidSettings(), seed=0)
    assert r.transform.scale == pytest.approx(0.8, abs=1e-9)
    assert all(0.8 - 1e-12 <= c.transform.scale <= 1.25 + 1e-12 for c in r.candidates)


def test_weak_init_runs_the_same_refinement_from_the_centroid(clean_case):
    r = rigid_seed(clean_case, RigidSettings(method="weak"), seed=0)
    assert r.method == "weak" and r.n_matches == 0 and len(r.candidates) == 1
    assert 0.8 <= r.transform.scale <= 1.25


def test_too_sparse_clouds_give_low_confidence(clean_case):
    from dataclasses import replace as dc_replace

    sparse = dc_replace(clean_case, views=tuple(dc_replace(v, points=v.points[::300]) for v in clean_case.views))
    r = rigid_seed(sparse, RigidSettings(), seed=0)
    assert r.low_confidence
    assert any("matches" in s or "points" in s for s in r.reasons)


@pytest.mark.slow
def test_a_doubtful_seed_is_searched_again(clean_case):
    """A search cut short (one sample) is low-confidence; the retry with a larger budget is
    what finds the pose, and it only runs when the first seed is in doubt."""
    short = RigidSettings(min_samples=1, max_samples=1, ramp_samples=1, guided_sampling=False)
    no_retry = rigid_seed(clean_case, replace(short, retry_budget=0), seed=0)
    assert no_retry.low_confidence and "retry" not in no_retry.timings
    retried = rigid_seed(clean_case, replace(short, retry_budget=20000), seed=0)
    assert "retry" in retried.timings and not retried.low_confidence
    assert rigid_errors(retried.transform, clean_case.gt.transform)["rre_deg"] < 0.2
    good = rigid_seed(clean_case, RigidSettings(), seed=0)
    assert not good.low_confidence and "retry" not in good.timings


# ---------------------------------------------------------------- placement (no features)

def test_weighted_umeyama_batch_agrees_with_umeyama_per_set():
    """The placement search's rigid fits: umeyama_batch with weights and bounds (1, 1)."""
    rng = np.random.default_rng(5)
    src = rng.normal(size=(4, 30, 3)) * 20
    w = (rng.random((4, 30)) > 0.3).astype(float)
    truths = [_random_similarity(rng) for _ in range(4)]
    dst = np.stack([t.apply(x) for t, x in zip(truths, src)]) + rng.normal(size=(4, 30, 3)) * 0.5
    s, r, t = umeyama_batch(src, dst, (1.0, 1.0), w)
    for k in range(4):
        ref = umeyama(src[k], dst[k], w[k], with_scale=False)
        np.testing.assert_allclose(r[k], ref.rotation, atol=1e-9)
        np.testing.assert_allclose(t[k], ref.translation, atol=1e-7)
        assert s[k] == 1.0 and np.linalg.det(r[k]) == pytest.approx(1.0)
    # unit weights are the unweighted estimator
    for a, b in zip(umeyama_batch(src, dst, (0.8, 1.25), np.ones((4, 30))), umeyama_batch(src, dst, (0.8, 1.25))):
        np.testing.assert_allclose(a, b, atol=1e-9)


def test_farthest_samples_cover_the_cloud_evenly_and_deterministically():
    """The placement's anchors (geometry.sampling.farthest_samples): the same every time,
    distinct, and nearer to every point than as many drawn at random."""
    from scipy.spatial import cKDTree

    from v2r.geometry.sampling import farthest_samples

    pts = np.random.default_rng(6).random((3000, 3)) * 100
    a, b = farthest_samples(pts, 40), farthest_samples(pts, 40)
    np.testing.assert_array_equal(a, b)
    assert len(set(a.tolist())) == 40
    far_spread = cKDTree(pts[a]).query(pts)[0].max()
    far_random = cKDTree(pts[np.random.default_rng(7).choice(3000, 40, replace=False)]).query(pts)[0].max()
    assert far_spread < far_random


def test_placement_lays_the_patch_near_its_true_place_without_features(clean_case):
    """From no start at all, a start among the search's best is within ~20° of the truth."""
    from v2r.rigid.placement import placement_poses
    from v2r.geometry.transform import rotation_angle_deg
    from v2r.rigid.seed import _setup

    model, _, (q, origins, _), _ = _setup(clean_case, RigidSettings(), np.random.default_rng(0))
    truth = clean_case.gt.transform.compose(Similarity(1.0, np.eye(3), model.centre))
    found = placement_poses(q, origins, model.vertices, model.faces, model.surface.samples)
    assert 1 <= len(found) <= 6
    assert [r for _, r in found] == sorted(r for _, r in found)
    assert all(p.scale == 1.0 for p, _ in found)
    assert min(rotation_angle_deg(p.rotation, truth.rotation) for p, _ in found) < 20.0
    # the same search twice is the same
    again = placement_poses(q, origins, model.vertices, model.faces, model.surface.samples)
    for (p, _), (p2, _) in zip(found, again):
        np.testing.assert_array_equal(p.rotation, p2.rotation)


def test_a_seed_that_fits_badly_is_rescued_by_the_placement(clean_case):
    """PROSAC cut to one sample misses the pose (a gross, low-confidence seed); the placement
    search among the retry's hypotheses finds it, and runs only when asked and in doubt."""
    from v2r.geometry.transform import rotation_angle_deg

    short = RigidSettings(min_samples=1, max_samples=1, ramp_samples=1, guided_sampling=False, retry_budget=1)
    off = rigid_seed(clean_case, replace(short, placement_anchors=0), seed=0)
    assert off.low_confidence and "placement" not in off.timings
    assert rotation_angle_deg(off.transform.rotation, clean_case.gt.transform.rotation) > 30.0
    on = rigid_seed(clean_case, short, seed=0)
    assert "placement" in on.timings and not on.low_confidence
    assert rigid_errors(on.transform, clean_case.gt.transform)["rre_deg"] < 0.5
    good = rigid_seed(clean_case, RigidSettings(), seed=0)
    assert "placement" not in good.timings
    # a sound seed is only checked against the search's poses, and passes
    assert "placement_check" in good.timings and not good.low_confidence and not good.check_due
    # the check can wait (v2r register runs it beside the fit): left due, it gives that seed later
    due = rigid_seed(clean_case, RigidSettings(), seed=0, check=False)
    assert due.check_due and "placement_check" not in due.timings
    later = placement_check(clean_case, due, RigidSettings(), seed=0)
    assert not later.check_due and "placement_check" in later.timings
    assert (later.low_confidence, later.reasons, later.placed_rival) == (good.low_confidence, good.reasons, None)
    np.testing.assert_array_equal(later.transform.matrix(), good.transform.matrix())
    assert placement_check(clean_case, later) is later and not on.check_due  # nothing left due
    # a learned matcher's seed keeps its own matches' hypotheses (its mode falls back to FPFH's
    # seed, which has the placement): 100 random matches, a gross seed searched again without it
    from v2r.geometry.mesh import outward_vertex_normals
    from v2r.rigid import ExternalMatches

    rng = np.random.default_rng(1)
    v = np.asarray(clean_case.preop.vertices)
    n = outward_vertex_normals(v, clean_case.preop.faces)
    a, b = rng.choice(len(v), 100), rng.choice(len(v), 100)
    gt = clean_case.gt.transform
    m = ExternalMatches(v[a], n[a], gt.apply(v[b]), n[b] @ gt.rotation.T, np.linspace(1.0, 0.1, 100), method="test")
    external = rigid_seed(clean_case, short, seed=0, matches=m)
    assert external.low_confidence and "retry" in external.timings and "placement" not in external.timings


@pytest.mark.slow
def test_a_seed_whose_patch_fits_as_well_elsewhere_is_doubted_not_moved(rigid_settings):
    """A triaxial ellipsoid's seen patch fits as well half a turn about any of its axes. With
    FPFH's own rivals kept out of the doubt (``ambiguous_deg`` 180), the seed passes every
    threshold; the placement check finds the twin pose and doubts it, and leaves its pose."""
    import trimesh

    from v2r.geometry.transform import rotation_angle_deg

    ellipsoid = trimesh.creation.icosphere(4)
    ellipsoid.vertices *= np.array([100.0, 70.0, 45.0])  # mm, the size of a liver
    case = synthesize(ellipsoid, 21, rigid_settings)
    unchecked = rigid_seed(case, RigidSettings(ambiguous_deg=180.0, placement_check_anchors=0), seed=0)
    assert not unchecked.low_confidence and "placement_check" not in unchecked.timings
    checked = rigid_seed(case, RigidSettings(ambiguous_deg=180.0), seed=0)
    assert checked.low_confidence and len(checked.reasons) == 1
    # run later (beside the fit), the check doubts it the same way, against the same pose
    later = placement_check(case, rigid_seed(case, RigidSettings(ambiguous_deg=180.0), seed=0, check=False),
                            RigidSettings(ambiguous_deg=180.0), seed=0)
    assert later.reasons == checked.reasons and later.low_confidence
    np.testing.assert_array_equal(later.placed_rival.transform.matrix(), checked.placed_rival.transform.matrix())
    angle = float(checked.reasons[0].split("fits ")[1].split(" deg")[0])
    assert angle > 150.0 and "without features" in checked.reasons[0]
    # a doubt only: the same pose, the same candidates, no rival for the start's rescue
    np.testing.assert_array_equal(checked.transform.matrix(), unchecked.transform.matrix())
    assert len(checked.candidates) == len(unchecked.candidates) and checked.rival_deg is None
    # the rival itself is kept for result.json (extra.rigid_seed.placed_rival)
    assert unchecked.placed_rival is None and checked.placed_rival_deg == pytest.approx(angle, abs=0.5)
    assert checked.placed_rival.rms_mm <= checked.rms_mm * (1.0 + RigidSettings().tie_ratio)
    # the twin is a real one: the seed's pose is 180° from the truth or at it
    assert min(rotation_angle_deg(checked.transform.rotation, case.gt.transform.rotation), 180.0 - rotation_angle_deg(
        checked.transform.rotation, case.gt.transform.rotation)) < 5.0


def test_metric_pose_drops_the_scale_keeping_the_seen_part_on_the_data(small_case):
    from v2r.evaluation.metrics import seen_vertices
    from v2r.rigid.seed import metric_pose

    x = np.asarray(small_case.preop.vertices, dtype=np.float64)
    truth = small_case.gt.transform
    seen = seen_vertices(truth.apply(x), np.asarray(small_case.preop.faces), small_case.views)
    c_seen = x[seen].mean(0)
    # a seed that fitted the seen patch with a 10 % smaller liver: the patch is on the data
    shrunk = Similarity(0.9 * truth.scale, truth.rotation, truth.apply(c_seen[None])[0] - 0.9 * truth.scale * truth.rotation @ c_seen)
    metric = metric_pose(small_case, shrunk)
    assert metric.scale == 1.0
    np.testing.assert_allclose(metric.rotation, truth.rotation)
    moved = np.linalg.norm(metric.apply(x[seen]) - truth.apply(x[seen]), axis=1).mean()
    c = x.mean(0)  # the whole liver's centroid kept instead: the seen patch leaves the data
    about_centre = Similarity(1.0, shrunk.rotation, shrunk.apply(c[None])[0] - shrunk.rotation @ c)
    off = np.linalg.norm(about_centre.apply(x[seen]) - truth.apply(x[seen]), axis=1).mean()
    assert off > 3.0 and moved < 0.3 * off
    assert metric_pose(small_case, metric) is metric


def test_guided_samples_with_no_compatible_pair_are_all_empty():
    """No two matches agree (a tiny view of a handled liver gave this): every sample is -1,
    where the partners' lookup used to index an empty array."""
    from v2r.rigid.prosac import guided_samples

    out = guided_samples(np.zeros((12, 12), bool), 50, np.random.default_rng(0), 10)
    assert out.shape == (50, 3) and (out == -1).all()
    one = np.zeros((12, 12), bool)
    one[0, 1] = one[1, 0] = True  # a pair, but no third member: still no valid sample
    assert (guided_samples(one, 50, np.random.default_rng(0), 10) == -1).all()
