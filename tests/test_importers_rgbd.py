"""``v2r import rgbd`` on a capture ray-cast through the P2ILF laparoscope's distorting lens."""

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from v2r.io.case import load_case
from v2r.cli.app import app
from v2r.errors import InputError
from v2r.importers.intrinsics import read_intrinsics
from v2r.importers.rgbd import RGBDSettings, import_rgbd
from v2r.importers.undistort import fold_radius
from v2r.evaluation.metrics import dice, silhouette, surface_distances

from conftest import LIVER, data_file, nothing_written, refused
from rgbd_fixture import P2ILF_DISTORTION, make_capture


@pytest.fixture(scope="session")
def capture(tmp_path_factory, liver_mesh):
    """4 frames (frame2, frame6, frame10, frame14), depth .npy in mm: do not modify, copy it first."""
    folder = tmp_path_factory.mktemp("rgbd") / "cap"
    return folder, make_capture(folder, liver_mesh)


@pytest.fixture
def cap(capture, tmp_path):
    folder, frames = capture
    shutil.copytree(folder, tmp_path / "cap")
    return tmp_path / "cap", frames


def _import(src, out, *args, mesh=LIVER):
    return CliRunner().invoke(app, ["import", "rgbd", str(src), str(out), "--mesh", str(mesh), *args])


def _fit(case_dir, frame, mesh):
    """(Dice of the view's mask vs the ideal pinhole render, p95 distance of its cloud to the mesh, mm)."""
    v = load_case(case_dir).views[0]
    assert (v.camera.width, v.camera.height, v.camera.fx) == (frame.camera.width, frame.camera.height, frame.camera.fx)
    sil = silhouette(mesh.vertices, mesh.faces, frame.camera)
    world = v.points @ frame.camera.world_from_camera[:3, :3].T + frame.camera.world_from_camera[:3, 3]
    return dice(sil, v.mask, v.valid), float(np.percentile(surface_distances(world, mesh.vertices, mesh.faces), 95))


def test_undistortion_recovers_the_ideal_pinhole_views(capture, tmp_path, liver_mesh):
    """Undistorted, each view matches the pinhole render of its camera.json; left distorted
    (--no-undistort), masks and clouds are measurably off, so the check can fail."""
    src, frames = capture
    assert _import(src, tmp_path / "u", "--views", "1").exit_code == 0
    assert _import(src, tmp_path / "d", "--views", "1", "--no-undistort").exit_code == 0
    for i, f in enumerate(frames[:2]):
        d_u, p95_u = _fit(tmp_path / "u" / f"rgbd-{i:03d}", f, liver_mesh)
        d_d, p95_d = _fit(tmp_path / "d" / f"rgbd-{i:03d}", f, liver_mesh)
        assert d_u > 0.99 and p95_u < 0.3, (d_u, p95_u)
        assert d_d < 0.97 and p95_d > 1.0, (d_d, p95_d)
    case = load_case(tmp_path / "u" / "rgbd-000")
    v = case.views[0]
    # past the fold of the P2ILF lens model (corners of the ideal image) nothing is known
    assert v.ignore is not None and 0.0 < v.ignore.mean() < 0.1 and v.ignore[0, 0] and not v.ignore[135, 240]
    assert case.extra["rgbd"]["undistorted"] is True and "lens distortion NOT corrected" in load_case(
        tmp_path / "d" / "rgbd-000").notes


def test_frames_grouped_in_natural_order(cap, tmp_path):
    src, _ = cap
    res = _import(src, tmp_path / "out")
    assert res.exit_code == 0, res.output
    assert "wrote 1 case(s)" in res.output and "frame14" in res.output
    case = load_case(tmp_path / "out" / "rgbd-000")
    assert case.extra["rgbd"]["frames"] == ["frame2", "frame6", "frame10"]
    assert [v.image is not None for v in case.views] == [True] * 3
    assert all(np.allclose(v.camera.world_from_camera, np.eye(4)) for v in case.views)
    index = json.loads((tmp_path / "out" / "import.json").read_text())
    assert index["left_out"] == ["frame14"] and index["settings"]["views"] == 3
    assert CliRunner().invoke(app, ["check", str(tmp_path / "out" / "rgbd-000")]).exit_code == 0


@pytest.mark.parametrize("frame, posterior", [("lps", [0, 1, 0]), ("RAS", [0, -1, 0]), ("0,0,-2", [0, 0, -1])])
def test_the_preop_frame_is_recorded_in_every_case(frame, posterior, cap, tmp_path):
    """``--preop-frame``: the CT frame's name or the posterior direction itself, in every
    case.json as ``preop_frame`` (the default pipeline's support reads it), and in
    import.json's settings; without it, no frame."""
    src, _ = cap
    assert _import(src, tmp_path / "f", "--views", "1", "--preop-frame", frame).exit_code == 0
    for i in range(4):
        np.testing.assert_allclose(load_case(tmp_path / "f" / f"rgbd-{i:03d}").posterior, posterior, atol=1e-12)
    index = json.loads((tmp_path / "f" / "import.json").read_text())
    np.testing.assert_allclose(index["settings"]["preop_posterior"], posterior, atol=1e-12)
    shown = CliRunner().invoke(app, ["check", str(tmp_path / "f" / "rgbd-000")]).output
    assert f"preop frame: posterior {[float(c) for c in posterior]}" in shown, shown
    assert _import(src, tmp_path / "n", "--views", "1").exit_code == 0
    assert load_case(tmp_path / "n" / "rgbd-000").posterior is None
    assert "preop frame" not in CliRunner().invoke(app, ["check", str(tmp_path / "n" / "rgbd-000")]).output


@pytest.mark.parametrize("fmt,unit_mm,scale", [("png", 0.1, "0.1"), ("exr", 1000.0, "1000")])
def test_depth_formats_and_scale(fmt, unit_mm, scale, capture, tmp_path, liver_mesh):
    """16-bit PNG in 0.1 mm and EXR in metres, with --depth-scale, give the .npy-in-mm clouds."""
    src, _ = capture
    make_capture(tmp_path / fmt, liver_mesh, n=1, depth_format=fmt, depth_unit_mm=unit_mm)
    assert _import(src, tmp_path / "ref", "--views", "1", "--depth").exit_code == 0
    res = _import(tmp_path / fmt, tmp_path / "out", "--views", "1", "--depth-scale", scale, "--depth")
    assert res.exit_code == 0, res.output
    ref = load_case(tmp_path / "ref" / "rgbd-000").views[0]
    got = load_case(tmp_path / "out" / "rgbd-000").views[0]
    np.testing.assert_allclose(got.depth, ref.depth, atol=0.06)
    np.testing.assert_allclose(got.points, ref.points, atol=0.06)


def test_intrinsics_files_agree(tmp_path):
    """P2ILF JSON (strings, named k1..k3), OpenCV YAML, ROS-style YAML and a K + list JSON."""
    cam = json.loads(data_file("p2ilf-patient2/camera.json").read_text())
    ref = read_intrinsics(data_file("p2ilf-patient2/camera.json"))
    np.testing.assert_allclose(ref.distortion, [float(cam["k1"]), float(cam["k2"]), 0, 0, float(cam["k3"])])
    assert ref.distorted and (ref.camera.width, ref.camera.height) == (1920, 1080)
    k, d = ref.camera.K, ref.distortion
    fs = cv2.FileStorage(str(tmp_path / "cv.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1920)
    fs.write("image_height", 1080)
    fs.write("camera_matrix", k)
    fs.write("distortion_coefficients", d.reshape(1, -1))
    fs.release()
    (tmp_path / "ros.yaml").write_text(
        "image_width: 1920\nimage_height: 1080\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {k.ravel().tolist()}\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: {d.tolist()}\n")
    (tmp_path / "k.json").write_text(json.dumps({"width": 1920, "height": 1080, "K": k.tolist(), "dist": d.tolist()}))
    for name in ("cv.yml", "ros.yaml", "k.json"):
        got = read_intrinsics(tmp_path / name)
        np.testing.assert_allclose(got.camera.K, k, err_msg=name)
        np.testing.assert_allclose(got.distortion, d, err_msg=name)
        assert got.camera.size == (1080, 1920)


def test_fold_radius_of_the_p2ilf_lens():
    r = fold_radius(P2ILF_DISTORTION, 3.0)
    assert 1.0 < r < 1.1  # k3 < 0: r (1 + k1 r^2 + k2 r^4 + k3 r^6) turns back at ~1.05
    assert fold_radius(np.zeros(5), 3.0) == float("inf")


def test_mesh_in_metres_needs_mesh_units(cap, tmp_path, liver_mesh):
    src, _ = cap
    trimesh.Trimesh(liver_mesh.vertices / 1000, liver_mesh.faces).export(tmp_path / "m.ply")
    res = _import(src, tmp_path / "out", mesh=tmp_path / "m.ply")
    assert res.exit_code == 2 and "m.ply" in res.stderr and "looks like metres" in res.stderr
    assert "--mesh-units" in res.stderr and not (tmp_path / "out").exists()
    res = _import(src, tmp_path / "out", "--mesh-units", "m", mesh=tmp_path / "m.ply")
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(load_case(tmp_path / "out" / "rgbd-000").preop.vertices, liver_mesh.vertices, atol=1e-3)


def _edit_intrinsics(**changes):
    def f(src):
        p = src / "intrinsics.json"
        d = json.loads(p.read_text())
        d.update(changes)
        for k, v in changes.items():
            if v is None:
                del d[k]
        p.write_text(json.dumps(d))
    return f


def _mask(stem, fn):
    def f(src):
        p = src / f"{stem}_mask.png"
        cv2.imwrite(str(p), fn(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)))
    return f


def _depth(stem, fn):
    def f(src):
        p = src / f"{stem}_depth.npy"
        np.save(p, fn(np.load(p)))
    return f


BAD = {
    "missing intrinsics": (lambda s: (s / "intrinsics.json").unlink(), [], "intrinsics.json", "missing"),
    "intrinsics without fx": (_edit_intrinsics(fx=None), [], "intrinsics.json", "missing 'fx'"),
    "intrinsics with skew": (_edit_intrinsics(skew="0.5"), [], "intrinsics.json", "skew"),
    "intrinsics 3 coefficients": (_edit_intrinsics(dist=[0.1, 0.0, 0.0]), [], "intrinsics.json", "4, 5 or 8 coefficients"),
    "two intrinsics files": (lambda s: (s / "intrinsics.yml").write_text("image_width: 3\n"), [], "cap",
                             "several intrinsics files"),
    "missing mask": (lambda s: (s / "frame6_mask.png").unlink(), [], "frame6_mask.png", "missing"),
    "missing depth": (lambda s: (s / "frame6_depth.npy").unlink(), [], "frame6_depth.png", "missing (or .npy / .exr)"),
    "two depth files": (lambda s: shutil.copy(s / "frame6_depth.npy", s / "frame6_depth.exr"), [], "cap",
                        "several depth files"),
    "mask other size": (_mask("frame10", lambda m: m[:-2]), [], "frame10_mask.png", "but the intrinsics are for 480 x 270"),
    "depth other size": (_depth("frame10", lambda d: d[:, :-2]), [], "frame10_depth.npy", "but the intrinsics are for"),
    "rgb other size": (lambda s: cv2.imwrite(str(s / "frame2_rgb.png"), np.zeros((10, 10, 3), np.uint8)), [],
                       "frame2_rgb.png", "but the camera is"),
    "mask values 0/1/2": (_mask("frame2", lambda m: np.where(m > 0, 2, 1).astype(np.uint8)), [], "frame2_mask.png",
                          "unknown mask encoding: values {1, 2}"),
    "empty mask": (_mask("frame2", lambda m: np.zeros_like(m)), [], "frame2_mask.png", "mask is empty"),
    "depth in metres": (_depth("frame2", lambda d: d / 1000), [], "frame2_depth.npy",
                        "the depth looks like metres; pass --depth-scale"),
    "negative depth": (_depth("frame2", lambda d: d - 500), [], "frame2_depth.npy", "negative value"),
    "8-bit depth png": (lambda s: ((s / "frame2_depth.npy").unlink(),
                                   cv2.imwrite(str(s / "frame2_depth.png"), np.full((270, 480), 9, np.uint8))),
                        [], "frame2_depth.png", "8-bit depth PNG"),
    "unreadable depth": (lambda s: (s / "frame2_depth.npy").write_bytes(b"not numpy"), [], "frame2_depth.npy",
                         "unreadable depth array"),
    "no frames": (lambda s: [p.unlink() for p in s.glob("*_*.*")], [], "cap", "no frame found"),
    "bad depth scale": (lambda s: None, ["--depth-scale", "-1"], "--depth-scale", "-1.0 is outside (0, inf)"),
    "bad mesh unit": (lambda s: None, ["--mesh-units", "inch"], "--mesh-units", "'inch' is not one of mm, cm, m"),
    "bad preop frame": (lambda s: None, ["--preop-frame", "lpi"], "--preop-frame", "'lpi' is not one of lps, ras"),
    "zero posterior": (lambda s: None, ["--preop-frame", "0,0,0"], "--preop-frame", "non-zero direction x,y,z"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input_is_one_line_exit_2_and_nothing_written(name, cap, tmp_path):
    src, _ = cap
    mutate, args, fname, problem = BAD[name]
    mutate(src)
    err = refused(_import(src, tmp_path / "out", *args))
    assert fname in err and problem in err, err
    assert nothing_written(tmp_path / "out", tmp_path)


def test_library_call_raises_input_error(cap, tmp_path):
    src, _ = cap
    with pytest.raises(InputError, match="views must be >= 1"):
        import_rgbd(src, tmp_path / "out", LIVER, RGBDSettings(views=0))
