"""Loading, saving and validating cases; every bad input gets one line, exit 2, naming the file."""

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from v2r.io.case import load_case, save_case, write_points
from v2r.cli.app import app
from v2r.errors import InputError

from conftest import refused


def _edit_json(path, **changes):
    d = json.loads(path.read_text())
    d.update(changes)
    path.write_text(json.dumps(d))


def _del(p):
    shutil.rmtree(p) if p.is_dir() else p.unlink()


def _mask(value_fn):
    def f(c):
        p = c / "view0" / "mask.png"
        m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), value_fn(m))
    return f


def _mesh_in_metres(c):
    m = trimesh.load(c / "preop.ply", process=False)
    m.vertices = m.vertices / 1000.0
    m.export(c / "preop.ply")


BAD = {
    "missing case.json": (lambda c: _del(c / "case.json"), "case.json", "missing"),
    "missing view folder": (lambda c: _del(c / "view1"), "view1", "view folder missing"),
    "unknown format": (lambda c: _edit_json(c / "case.json", format="v2r-case/9"), "case.json", "unknown format"),
    "units not mm": (lambda c: _edit_json(c / "case.json", units="m"), "case.json", "units 'm'"),
    "fx <= 0": (lambda c: _edit_json(c / "view0" / "camera.json", fx=0), "camera.json", "'fx' must be > 0"),
    "fy negative": (lambda c: _edit_json(c / "view2" / "camera.json", fy=-3.0), "camera.json", "'fy' must be > 0"),
    "cx non-finite": (lambda c: _edit_json(c / "view0" / "camera.json", cx="nan"), "camera.json", "'cx' is not finite"),
    "mask size": (_mask(lambda m: m[:-4]), "mask.png", "but the camera is"),
    "empty mask": (_mask(lambda m: np.zeros_like(m)), "mask.png", "mask is empty"),
    "16-bit mask": (_mask(lambda m: m.astype(np.uint16) * 257), "mask.png", "must be 8-bit"),
    "rgb mask": (_mask(lambda m: np.dstack([m, m, m])), "mask.png", "single-channel"),
    "points with NaN": (lambda c: write_points(c / "view0" / "points.ply", np.array([[0, 0, 100], [np.nan, 1, 100], [5, 5, 100.0]])),
                        "points.ply", "NaN or inf"),
    "points with inf": (lambda c: write_points(c / "view0" / "points.ply", np.array([[0, 0, 100], [np.inf, 1, 100], [5, 5, 100.0]])),
                        "points.ply", "NaN or inf"),
    "empty cloud": (lambda c: (c / "view1" / "points.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"),
        "points.ply", "empty"),
    "cloud in metres": (lambda c: write_points(c / "view0" / "points.ply", np.random.default_rng(0).uniform(0, 0.2, (100, 3)) + [0, 0, 0.1]),
                        "points.ply", "looks like metres"),
    "mesh in metres": (_mesh_in_metres, "preop.ply", "looks like metres"),
    "unreadable mesh": (lambda c: (c / "preop.ply").write_bytes(b"ply\nformat garbage\n\x00\x01"), "preop.ply", "unreadable mesh"),
    "faceless mesh": (lambda c: trimesh.PointCloud(np.random.default_rng(0).uniform(0, 200, (50, 3))).export(c / "preop.ply"),
                      "preop.ply", "no faces"),
    "points behind camera": (lambda c: write_points(c / "view0" / "points.ply", np.random.default_rng(0).uniform(-100, 100, (50, 3)) - [0, 0, 150]),
                             "points.ply", "behind the camera"),
    "gt vertex count": (lambda c: write_points(c / "gt" / "deformed.ply", np.random.default_rng(0).uniform(0, 200, (50, 3))),
                        "deformed.ply", "vertices, preop has"),
    "neither points nor depth": (lambda c: _del(c / "view0" / "points.ply"), "view0", "needs points.ply or depth.npy"),
    "bad pose": (lambda c: _edit_json(c / "view1" / "camera.json", world_from_camera=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
                 "camera.json", "rigid pose"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input_is_one_line_exit_2(name, small_case_dir, tmp_path):
    mutate, fname, problem = BAD[name]
    c = tmp_path / "case"
    shutil.copytree(small_case_dir, c)
    mutate(c)
    err = refused(CliRunner().invoke(app, ["check", str(c)]))
    assert fname in err and problem in err, err


@pytest.mark.slow
def test_cli_error_has_no_traceback_in_a_real_process(tmp_path):
    p = subprocess.run([sys.executable, "-m", "v2r", "check", str(tmp_path / "nope")], capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.strip() == f"error: {tmp_path / 'nope'}: case folder missing"
    assert "Traceback" not in p.stderr


@pytest.mark.slow
def test_console_script_flushes_everything_before_its_fast_exit():
    # v2r.cli.app.main ends with os._exit: what sits in a pipe's buffer must still come out
    from conftest import CASES

    p = subprocess.run([sys.executable, "-m", "v2r", "check", str(CASES / "p2ilf-deformed")], capture_output=True,
                       text=True)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[-1] == "ok" and any(ln.strip().startswith("view2:") for ln in lines), p.stdout


def test_save_load_round_trip(small_case, tmp_path):
    out = save_case(small_case, tmp_path / "copy")
    c = load_case(out)
    assert [v.name for v in c.views] == [v.name for v in small_case.views]
    np.testing.assert_allclose(c.preop.vertices, small_case.preop.vertices, atol=1e-4)
    np.testing.assert_array_equal(c.preop.faces, small_case.preop.faces)
    for a, b in zip(c.views, small_case.views):
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_allclose(a.points, b.points, atol=1e-4)
        np.testing.assert_allclose(a.camera.world_from_camera, b.camera.world_from_camera)
        assert (a.ignore is None) == (b.ignore is None)
    np.testing.assert_allclose(c.gt.deformed, small_case.gt.deformed, atol=1e-4)
    assert c.extra["synth"]["seed"] == small_case.extra["synth"]["seed"]


def test_depth_only_view_back_projects_inside_the_mask(small_case, tmp_path):
    """A view with depth.npy and no points.ply gets Q_v from the depth inside the mask."""
    out = save_case(small_case, tmp_path / "c")
    v = small_case.views[0]
    depth = np.zeros(v.camera.size, np.float32)
    depth[v.mask] = 120.0
    depth[~v.mask] = 80.0  # outside the mask: must be ignored
    np.save(out / "view0" / "depth.npy", depth)
    (out / "view0" / "points.ply").unlink()
    c = load_case(out)
    q = c.views[0].points
    assert len(q) == int(v.mask.sum())
    np.testing.assert_allclose(q[:, 2], 120.0)


def test_save_is_atomic_and_refuses_to_overwrite(small_case, tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="already exists"):
        save_case(small_case, out)
    assert (out / "keep.txt").exists()
    save_case(small_case, out, overwrite=True)
    assert not (out / "keep.txt").exists() and (out / "case.json").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_convert_units_from_metres(small_case, tmp_path):
    src = save_case(small_case, tmp_path / "mm")
    # rewrite every length in metres
    for p in [src / "preop.ply"]:
        m = trimesh.load(p, process=False)
        m.vertices = m.vertices / 1000
        m.export(p)
    for v in small_case.views:
        write_points(src / v.name / "points.ply", v.points / 1000)
        cam = json.loads((src / v.name / "camera.json").read_text())
        pose = np.array(cam["world_from_camera"])
        pose[:3, 3] /= 1000
        _edit_json(src / v.name / "camera.json", world_from_camera=pose.tolist())
    tf = json.loads((src / "gt" / "transform.json").read_text())
    tf["translation"] = [t / 1000 for t in tf["translation"]]
    (src / "gt" / "transform.json").write_text(json.dumps(tf))
    write_points(src / "gt" / "deformed.ply", small_case.gt.deformed / 1000)
    _edit_json(src / "case.json", units="m")
    res = CliRunner().invoke(app, ["check", str(src)])
    assert res.exit_code == 2 and "convert-units" in res.stderr
    res = CliRunner().invoke(app, ["convert-units", str(src), str(tmp_path / "back"), "--from", "m"])
    assert res.exit_code == 0, res.output
    c = load_case(tmp_path / "back")
    np.testing.assert_allclose(c.preop.vertices, small_case.preop.vertices, atol=1e-2)
    np.testing.assert_allclose(c.views[1].points, small_case.views[1].points, atol=1e-2)
    np.testing.assert_allclose(c.views[1].camera.world_from_camera, small_case.views[1].camera.world_from_camera, atol=1e-4)
    np.testing.assert_allclose(c.gt.transform.translation, small_case.gt.transform.translation, atol=1e-3)


def test_preop_frame_posterior_is_read_normalised_and_written_back(small_case, tmp_path):
    """case.json ``preop_frame.posterior``: any non-zero length, read as a unit vector; written
    back by save_case; absent, None."""
    import dataclasses
    import json

    from v2r.io.case import load_case, save_case

    assert small_case.posterior is None or abs(np.linalg.norm(small_case.posterior) - 1.0) < 1e-12
    case = dataclasses.replace(small_case, posterior=np.array([0.0, 2.0, 0.0]))
    save_case(case, tmp_path / "c")
    assert json.loads((tmp_path / "c" / "case.json").read_text())["preop_frame"] == {"posterior": [0.0, 2.0, 0.0]}
    back = load_case(tmp_path / "c")
    np.testing.assert_array_equal(back.posterior, [0.0, 1.0, 0.0])
    assert "preop_frame" not in back.extra


@pytest.mark.parametrize("frame, why", [([0, 1, 0], "must be"), ({"posterior": [0, 0]}, "three numbers"),
                                        ({"posterior": [0, 0, 0]}, "non-zero"), ({"posterior": [1, "a", 0]}, "three numbers"),
                                        ({"posterior": [1, 0, 0], "anterior": [0, 1, 0]}, "must be")])
def test_a_bad_preop_frame_is_one_line(small_case, tmp_path, frame, why):
    import json

    from v2r.errors import InputError
    from v2r.io.case import load_case, save_case

    save_case(small_case, tmp_path / "c")
    meta = json.loads((tmp_path / "c" / "case.json").read_text())
    meta["preop_frame"] = frame
    (tmp_path / "c" / "case.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=why) as e:
        load_case(tmp_path / "c")
    assert "case.json" in str(e.value) and "\n" not in str(e.value)
