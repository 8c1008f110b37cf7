"""v2r register: the output folder (result.json, meshes, overlays) and the CLI's exit codes."""

import json
import shutil

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from v2r.cli.app import app
from v2r.geometry.transform import Similarity

FILES = {"result.json", "warped.ply", "rigid.ply", "overlay_view0.png", "overlay_view1.png", "overlay_view2.png",
         "warped.vtp", "deformation.npz", "deformation.vtu", "transform.txt", "transform.tfm", "report.html"}


@pytest.fixture(scope="module")
def registered(small_case_dir, tmp_path_factory):
    """``v2r register`` run once on a copy of the small case; (case dir, out dir, CLI result)."""
    case = tmp_path_factory.mktemp("reg") / "case"
    shutil.copytree(small_case_dir, case)
    res = CliRunner().invoke(app, ["register", str(case), "--pipeline", "rigid", "--seed", "1"])
    return case, case / "v2r-out", res


def test_register_writes_every_output(registered):
    case, out, res = registered
    assert res.exit_code == 0, res.output
    assert {p.name for p in out.iterdir()} == FILES
    assert "rigid seed" in res.output and "registered" in res.output and "RRE" in res.output


def test_result_json_schema(registered):
    case, out, _ = registered
    r = json.loads((out / "result.json").read_text())
    assert r["format"] == "v2r-result/1" and r["mode"] == "rigid" and r["pipeline"] == "rigid" and r["seed"] == 1
    gt_schema = json.loads((case / "gt" / "transform.json").read_text())
    assert set(r["transform"]) == set(gt_schema)
    tf = Similarity.from_json(r["transform"])
    assert np.allclose(tf.rotation.T @ tf.rotation, np.eye(3)) and 0.8 <= tf.scale <= 1.25
    assert len(r["dice_per_view"]) == 3 and all(0 <= d <= 1 for d in r["dice_per_view"])
    for k in ("chamfer_obs_to_surface_mm", "l3d_obs_to_surface_mm2", "chamfer_sym_visible_mm",
              "chamfer_sym_visible_sq_sum_mm2"):
        assert r[k] >= 0
    assert set(r["timings_s"]) >= {"rigid_seed", "outputs"}
    assert set(r["rigid_seed_confidence"]) >= {"inlier_ratio", "rms_mm", "silhouette_dice", "low_confidence"}
    assert set(r["confidence"]) >= {"dice", "chamfer_obs_to_surface_mm", "low_confidence", "reasons"}
    assert isinstance(r["warnings"], list) and isinstance(r["low_confidence"], bool)
    assert set(r["versions"]) >= {"v2r", "numpy", "torch", "open3d"}
    g = r["gt"]
    assert set(g) >= {"tre_mean_mm", "tre_seen_mean_mm", "tre_unseen_mean_mm", "rre_deg", "rte_mm", "gt_dice"}
    assert g["rre_deg"] < 10 and g["tre_mean_mm"] < 30  # a deformed, noisy case: rigid gets close, not exact
    assert r["settings"]["rigid"]["scale_bounds"] == [0.8, 1.25]


def test_meshes_keep_the_preop_vertices_and_faces(registered):
    case, out, _ = registered
    preop = trimesh.load(case / "preop.ply", process=False)
    r = json.loads((out / "result.json").read_text())
    tf = Similarity.from_json(r["transform"])
    for name in ("warped.ply", "rigid.ply"):
        m = trimesh.load(out / name, process=False)
        assert len(m.vertices) == len(preop.vertices)
        np.testing.assert_array_equal(m.faces, preop.faces)
    rigid = trimesh.load(out / "rigid.ply", process=False)
    np.testing.assert_allclose(rigid.vertices, tf.apply(preop.vertices), atol=1e-6)


def test_overlays_have_the_view_size(registered):
    import cv2

    case, out, _ = registered
    cam = json.loads((case / "view0" / "camera.json").read_text())
    for k in range(3):
        img = cv2.imread(str(out / f"overlay_view{k}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (cam["height"], cam["width"], 3)
        assert img.std() > 10  # not blank


def test_overlay_without_image_uses_the_mask(small_case):
    from dataclasses import replace

    from v2r.outputs.report import MASK_RGB, overlay

    v = replace(small_case.views[0], image=None)
    img = overlay(v, small_case.gt.deformed, small_case.preop.faces, 0.9)
    assert img.shape == v.mask.shape + (3,)
    # the mask contour is drawn in its colour
    assert (np.abs(img.astype(int) - np.array(MASK_RGB)).sum(-1) < 30).sum() > 50


def test_the_figures_cast_each_view_once_for_the_metrics_and_the_overlay(small_case):
    """figures() hands its ray casts to evaluate() and overlay(): the same metrics and pixels
    as each casting its own."""
    from v2r.evaluation.metrics import evaluate
    from v2r.outputs.report import figures, overlay, png_bytes

    warped, faces = small_case.gt.deformed, np.asarray(small_case.preop.faces)
    metrics, pngs = figures(small_case, warped, small_case.gt.transform)
    assert metrics == evaluate(small_case, warped, small_case.gt.transform)
    assert pngs == [png_bytes(overlay(v, warped, faces, d)) for v, d in zip(small_case.views, metrics["dice_per_view"])]


@pytest.mark.slow
def test_rerun_replaces_a_previous_result_but_not_other_folders(registered, tmp_path):
    case, out, _ = registered
    runner = CliRunner()
    before = (out / "result.json").stat().st_mtime_ns
    res = runner.invoke(app, ["register", str(case), "--pipeline", "rigid", "--quiet"])
    assert res.exit_code == 0 and res.output.strip() == ""
    assert (out / "result.json").stat().st_mtime_ns != before
    other = tmp_path / "busy"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    res = runner.invoke(app, ["register", str(case), "--pipeline", "rigid", "--out", str(other), "--quiet"])
    assert res.exit_code == 2 and "--overwrite" in res.output and (other / "keep.txt").exists()
    res = runner.invoke(app, ["register", str(case), "--pipeline", "rigid", "--out", str(other), "--quiet", "--overwrite"])
    assert res.exit_code == 0 and not (other / "keep.txt").exists() and (other / "result.json").exists()
    res = runner.invoke(app, ["register", str(case), "--pipeline", "rigid", "--out", str(case), "--overwrite"])
    assert res.exit_code == 2 and (case / "case.json").exists()


@pytest.mark.slow
def test_low_confidence_still_writes_outputs_and_strict_exits_3(small_case, tmp_path):
    """Clouds thinned to a few dozen points: outputs are written, with a warning; --strict fails."""
    from dataclasses import replace

    from v2r.io.case import save_case

    sparse = replace(small_case, views=tuple(replace(v, points=v.points[::150]) for v in small_case.views))
    case = save_case(sparse, tmp_path / "sparse")
    runner = CliRunner()
    res = runner.invoke(app, ["register", str(case), "--pipeline", "rigid", "--quiet"])
    assert res.exit_code == 0
    assert "warning: low-confidence rigid seed" in res.output
    r = json.loads((case / "v2r-out" / "result.json").read_text())
    assert r["low_confidence"] is True and r["warnings"] and r["confidence"]["reasons"]
    assert {p.name for p in (case / "v2r-out").iterdir()} == FILES
    res = runner.invoke(app, ["register", str(case), "--pipeline", "rigid", "--quiet", "--strict"])
    assert res.exit_code == 3 and "warning:" in res.output


# ---------------------------------------------------------------- distance to data (v2r.geometry.confidence)

def _ply_properties(path):
    """A PLY's vertex records (x, y, z and the extra properties), as trimesh reads them."""
    return trimesh.load(path, process=False).metadata["_ply_raw"]["vertex"]["data"]


def test_distance_to_data_is_zero_on_the_data_and_grows_away_from_it():
    from v2r.geometry.confidence import CALIBRATION, confidence_at

    rng = np.random.default_rng(0)
    data = np.c_[rng.uniform(0, 50, (4000, 2)), np.zeros(4000)]  # a seen patch, z = 0
    above = np.c_[rng.uniform(10, 40, (50, 2)), np.zeros(50)] + [0, 0, 1.0] * np.arange(50)[:, None]
    c = confidence_at(above, data)
    assert c.distance_mm[0] < 1.0 and np.all(np.diff(c.distance_mm[1:]) > 0)  # on the patch, then farther
    np.testing.assert_allclose(c.distance_mm[5:], np.arange(5, 50), rtol=0.02)
    np.testing.assert_array_equal(c.uncertainty_mm, CALIBRATION.band(c.distance_mm))
    assert np.all(np.diff(CALIBRATION.band(np.linspace(0, 500, 50))) >= 0)
    assert CALIBRATION.band(np.array([0.0]))[0] == CALIBRATION.band_mm[0]
    assert CALIBRATION.band(np.array([np.inf, 1e6]))[0] == CALIBRATION.cap_mm == CALIBRATION.band_mm[-1]


def test_a_calibration_reads_back_from_result_json_and_so_does_the_line_before_it():
    """result.json's ``uncertainty`` gives the band back; one written with the line
    ``min(floor + slope · d, cap)`` (2026-12-23) reads as that same line."""
    from v2r.geometry.confidence import CALIBRATION, Calibration

    d = np.linspace(0, 300, 301)
    np.testing.assert_array_equal(Calibration.from_json(CALIBRATION.to_json()).band(d), CALIBRATION.band(d))
    old = Calibration.from_json({"floor_mm": 4.98, "slope": 0.212, "cap_mm": 31.5, "source": "x"})
    np.testing.assert_allclose(old.band(d), np.minimum(4.98 + 0.212 * d, 31.5), atol=1e-12)
    assert old.describe().startswith("5.0 mm at the data, 9.2 mm 20 mm from it, 32 mm far")


def test_data_points_follow_the_fits_depth_corrections(small_case):
    from v2r.geometry.confidence import data_points

    plain = data_points(small_case)
    assert len(plain) == sum(len(v.points) for v in small_case.views)
    np.testing.assert_allclose(plain[: len(small_case.views[0].points)], small_case.views[0].points_world)
    scaled = data_points(small_case, [{"scale": 1.1, "tilt_x": 0.0, "tilt_y": 0.0}] * 3)
    w = small_case.views[0].camera.world_from_camera
    n0 = len(small_case.views[0].points)
    np.testing.assert_allclose((scaled[:n0] - w[:3, 3]), 1.1 * (plain[:n0] - w[:3, 3]))
    far = data_points(small_case, surface=plain[:1], gate_mm=1e-9)  # gated by a one-point "surface"
    assert len(far) >= 1 and np.allclose(far[0], plain[0])


def test_register_writes_the_distance_to_data_map(registered, small_case):
    import meshio

    from v2r.geometry.confidence import CALIBRATION
    from v2r.nonrigid.deformation import VolumeDeformation

    case, out, _ = registered
    r = json.loads((out / "result.json").read_text())
    s = r["distance_to_data"]
    assert set(s["fraction_within_mm"]) == {"5", "10", "20"} and s["frame"].startswith("world")
    assert set(s["files"]) == {"warped.ply", "warped.vtp", "deformation.npz", "deformation.vtu"}
    v = _ply_properties(out / "warped.ply")
    d, u = v["distance_to_data_mm"].astype(float), v["uncertainty_mm"].astype(float)
    assert abs(s["max_mm"] - d.max()) < 1e-3 and abs(s["fraction_within_mm"]["10"] - np.mean(d <= 10)) < 1e-3
    np.testing.assert_allclose(u, CALIBRATION.band(d), atol=1e-4)
    # the seen vertices are on the data, the unseen far from it: the rigid fit used the clouds as given
    from scipy.spatial import cKDTree

    cloud = np.concatenate([vw.points_world for vw in small_case.views])
    warped = trimesh.load(out / "warped.ply", process=False).vertices
    cloud = cloud[cKDTree(warped).query(cloud)[0] <= 20.0]  # the points the fit could match
    near, _ = cKDTree(cloud).query(warped)
    np.testing.assert_allclose(d, near, atol=1e-3)
    assert d.min() < 1.0 and d.max() > 20.0
    vd = VolumeDeformation.load(out / "deformation.npz")
    np.testing.assert_allclose(vd.confidence.distance_mm[: len(d)], d, atol=1e-4)  # surface = the first nodes
    m = meshio.read(out / "deformation.vtu")
    np.testing.assert_array_equal(m.point_data["distance_to_data_mm"], vd.confidence.distance_mm)
    np.testing.assert_array_equal(m.point_data["uncertainty_mm"], vd.confidence.uncertainty_mm)
    # interior nodes lie below the surface, most of them farther from data than the seen surface
    assert np.median(vd.confidence.distance_mm[vd.n_surface:]) > 5.0


def test_the_maps_add_fields_and_leave_the_geometry_bit_for_bit(tmp_path, small_case):
    from v2r.io.case import write_mesh
    from v2r.geometry.confidence import confidence_at
    from v2r.nonrigid.deformation import VolumeDeformation

    v, f = np.asarray(small_case.preop.vertices), np.asarray(small_case.preop.faces)
    vd = VolumeDeformation.build(v, f, Similarity(1.0, np.eye(3), np.array([1.0, 2.0, 3.0])),
                                 lambda p: 0.01 * np.sin(p))
    with_maps = vd.with_confidence(confidence_at(vd.world_nodes(), small_case.views[0].points_world))
    vd.save(tmp_path / "a.npz")
    with_maps.save(tmp_path / "b.npz")
    a, b = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert set(b.files) - set(a.files) == {"distance_to_data_mm", "uncertainty_mm"}
    assert all(a[k].tobytes() == b[k].tobytes() for k in a.files)
    write_mesh(tmp_path / "a.ply", v, f)
    write_mesh(tmp_path / "b.ply", v, f, with_maps.confidence.take(slice(0, len(v))).arrays())
    pa, pb = _ply_properties(tmp_path / "a.ply"), _ply_properties(tmp_path / "b.ply")
    assert all(pa[k].tobytes() == pb[k].tobytes() for k in "xyz")
    pts = np.r_[v[:50], vd.nodes[-50:]]
    assert vd.warp(pts).displacement.tobytes() == with_maps.warp(pts).displacement.tobytes()
    assert vd.warp(pts).confidence is None and with_maps.warp(pts).confidence.distance_mm.shape == (100,)


@pytest.fixture(scope="module")
def registered_tto(small_case_dir, tmp_path_factory):
    """``v2r register`` with the tests' tiny default pipeline (pose warm-up, elastic ICP), its
    progress shown: (out dir, CLI output)."""
    from conftest import tiny_pipeline

    root = tmp_path_factory.mktemp("reg-tto")
    out = root / "out"
    res = CliRunner().invoke(app, ["register", str(small_case_dir), "--pipeline", str(tiny_pipeline(root)),
                                   "--out", str(out), "--threads", "1"])
    assert res.exit_code == 0, res.output
    return out, res.output


def test_the_progress_and_the_summary_name_the_stages_that_ran(registered_tto):
    out, text = registered_tto
    assert "pose warm-up 5/5" in text and "tto 5/5" not in text
    assert any(line.startswith("v2r register: elastic ICP") and line.endswith(" s") for line in text.splitlines())
    warmup = next(line for line in text.splitlines() if line.strip().startswith("pose warm-up:"))
    assert "5 iterations" in warmup and "ranked" in warmup and "depth scale per view" in warmup
    assert "max |Δ|" not in warmup and "TTO" not in text  # the SIREN phase did not run
    r = json.loads((out / "result.json").read_text())
    assert r["extra"]["tto"]["siren_phase"] is False
    assert {"pose_warmup", "elastic_icp"} <= set(r["timings_s"]) and "tto" not in r["timings_s"]


def test_the_timings_add_up_to_the_total_printed(registered_tto):
    import re

    out, text = registered_tto
    total = float(re.search(r"\) in ([0-9.]+) s ->", text).group(1))
    t = json.loads((out / "result.json").read_text())["timings_s"]
    assert list(t)[:2] == ["start", "load"] and {"imports", "outputs"} <= set(t)
    assert abs(sum(t.values()) - total) < 0.1 + 0.03 * total, (t, total)


def test_confidence_is_the_results_and_the_seeds_has_its_own_name(registered_tto, registered):
    for out in (registered_tto[0], registered[1]):
        r = json.loads((out / "result.json").read_text())
        c, s = r["confidence"], r["rigid_seed_confidence"]
        assert c["dice"] == r["dice"] and c["chamfer_obs_to_surface_mm"] == r["chamfer_obs_to_surface_mm"]
        assert c["low_confidence"] == r["low_confidence"] and isinstance(c["reasons"], list)
        assert set(s) >= {"inlier_ratio", "rms_mm", "silhouette_dice", "low_confidence", "reasons"}


def test_an_older_result_json_still_reads_its_seed_confidence():
    from v2r.outputs.report import seed_confidence

    old = {"confidence": {"inlier_ratio": 0.5, "rms_mm": 1.0, "silhouette_dice": 0.9, "low_confidence": False}}
    assert seed_confidence(old)["inlier_ratio"] == 0.5
    assert seed_confidence({**old, "rigid_seed_confidence": {"inlier_ratio": 0.7}})["inlier_ratio"] == 0.7


def test_the_deformation_names_the_stage_whose_field_it_is(registered_tto, registered):
    from v2r.pipeline import ELASTIC_ICP_SOURCE

    assert json.loads((registered_tto[0] / "result.json").read_text())["deformation"]["source"] == ELASTIC_ICP_SOURCE
    assert json.loads((registered[1] / "result.json").read_text())["deformation"]["source"] == "zero (rigid)"


def test_loss_png_shades_the_pose_warm_up_and_plots_elastic_icp_as_its_own_segment(tmp_path, registered_tto):
    from v2r.outputs.plot import ELASTIC_ICP_SERIES, loss_series
    from v2r.outputs.report import plot_loss

    warm = [{"iteration": i, "phase": "rigid", "total": 2.0 - 0.1 * i, "l3d": 1.0, "sil": 0.5} for i in range(5)]
    rms = [2.0, 1.5, 1.4]
    ls = loss_series(warm, rms)
    assert list(ls.iterations) == list(range(8)) and ls.warmup == (-0.5, 4.5)  # the warm-up shaded alone
    total, icp = ls.series[0], ls.series[-1]
    assert icp.label == ELASTIC_ICP_SERIES and np.isnan(icp.y[:5]).all() and list(icp.y[5:]) == rms
    assert np.isfinite(total.y[:5]).all() and np.isnan(total.y[5:]).all()  # two segments, side by side
    drawn, _, png = plot_loss(tmp_path / "loss.png", warm, "t", rms)
    assert ELASTIC_ICP_SERIES in drawn and "total" in drawn and len(png) > 1000
    out, _ = registered_tto  # and the register run drew it
    assert (out / "loss.png").stat().st_size > 1000
