"""v2r register: the output folder (result.json, meshes, overlays) and the CLI's exit codes."""

import json
import shutil

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from v2r.cli import app
from v2r.transform import Similarity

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
    assert set(r["confidence"]) >= {"inlier_ratio", "rms_mm", "silhouette_dice", "low_confidence"}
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

    from v2r.report import MASK_RGB, overlay

    v = replace(small_case.views[0], image=None)
    img = overlay(v, small_case.gt.deformed, small_case.preop.faces, 0.9)
    assert img.shape == v.mask.shape + (3,)
    # the mask contour is drawn in its colour
    assert (np.abs(img.astype(int) - np.array(MASK_RGB)).sum(-1) < 30).sum() > 50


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

    from v2r.case import save_case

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
