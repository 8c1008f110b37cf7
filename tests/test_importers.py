"""``v2r import p2ilreg`` (and the pieces importers share) on a fixture in P2I-LReg's exact layout.

The fixture (tests/p2ilreg_fixture.py) is ray-cast from the shipped liver, so every
imported view can be checked against the truth: the ground-truth pose must render the
mesh onto the label, the clouds must sit on the posed mesh, and each pitfall of the
layout (metres vs mm, liver = 1 vs liver = 0, camPose's direction and axes) must either
be handled or stop with one line naming the file.
"""

import json
import shutil

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from v2r.io.case import load_case, write_points
from v2r.cli.app import app
from v2r.errors import InputError
from v2r.importers.caseset import natural_key, windows
from v2r.importers.labels import liver_mask
from v2r.importers.p2ilreg import OPENCV_FROM_BLENDER, P2ILRegSettings, import_p2ilreg, opencv_camera_from_world
from v2r.importers.units import read_mesh_mm
from v2r.evaluation.metrics import dice, silhouette, surface_distances
from v2r.geometry.transform import rigid_inverse, transform_points

from conftest import nothing_written, refused
from p2ilreg_fixture import Spec, make_patient


@pytest.fixture(scope="session")
def dataset(tmp_path_factory, liver_mesh):
    """A P2I-LReg root with patient 01 (and 05, a copy): do not modify, copy it first."""
    root = tmp_path_factory.mktemp("p2ilreg") / "ds"
    p = make_patient(root, liver_mesh, "01")
    shutil.copytree(p.dir, root / "05")
    return root, p


@pytest.fixture
def ds(dataset, tmp_path):
    root, p = dataset
    shutil.copytree(root, tmp_path / "ds")
    return tmp_path / "ds", p


def _import(src, out, *args):
    return CliRunner().invoke(app, ["import", "p2ilreg", str(src), str(out), *args])


# ---------------------------------------------------------------- camPose convention

def test_campose_conversion_by_hand():
    """A Blender camera at world (0, 0, 500) with R = I looks down world -z, y up."""
    c2w = np.eye(4)
    c2w[:3, 3] = [0.0, 0.0, 500.0]
    cv_from_world = opencv_camera_from_world(c2w, "blender")
    # The world origin is 500 mm in front of the camera; world +y (up) is image-up (OpenCV -y).
    np.testing.assert_allclose(transform_points(cv_from_world, np.array([[0.0, 0, 0], [10, 20, 0]])),
                               [[0, 0, 500], [10, -20, 500]], atol=1e-12)
    # Taking camPose for world-to-camera would put the world origin behind the camera.
    axes = np.eye(4)
    axes[:3, :3] = OPENCV_FROM_BLENDER
    assert transform_points(axes @ c2w, np.zeros((1, 3)))[0, 2] == -500.0
    # With OpenCV camera axes camPose is simply inverted.
    np.testing.assert_allclose(opencv_camera_from_world(c2w, "opencv"), rigid_inverse(c2w))


@pytest.mark.parametrize("axes,style", [("blender", "dict"), ("opencv", "block")])
def test_synthetic_ground_truth_renders_the_mesh_onto_the_labels(axes, style, tmp_path, liver_mesh):
    """gt/transform.json (from camPose) renders the preop onto every liver = 0 label, the
    views' relative poses are camPose's, and the clouds lie on the posed mesh."""
    p = make_patient(tmp_path / "ds", liver_mesh, spec=Spec(syn_axes=axes, campose_style=style))
    res = _import(tmp_path / "ds", tmp_path / "out", "--part", "syn")
    assert res.exit_code == 0, res.output
    case = load_case(tmp_path / "out" / "01-syn-test-000")
    ranks = [int(f[-5:]) for f in case.extra["p2ilreg"]["frames"]]
    assert ranks == [3, 5, 40]  # test_syn.txt lists 3, 40, 41, 5: time order, 41 left over
    np.testing.assert_allclose(case.gt.transform.matrix(), p.truth[3], atol=1e-6)
    np.testing.assert_allclose(case.preop.vertices, liver_mesh.vertices, atol=1e-4)  # metres -> mm
    for view, rank, rec in zip(case.views, ranks, case.extra["p2ilreg"]["views"]):
        assert rec["camera_axes"] == axes
        np.testing.assert_allclose(view.camera.world_from_camera, p.truth[3] @ rigid_inverse(p.truth[rank]), atol=1e-6)
        sil = silhouette(case.gt.deformed, case.preop.faces, view.camera)
        assert dice(sil, view.mask) > 0.98
        assert np.median(surface_distances(view.points_world, case.gt.deformed, case.preop.faces)) < 0.01
    res = CliRunner().invoke(app, ["check", str(tmp_path / "out" / "01-syn-test-000")])
    assert res.exit_code == 0 and "ground truth" in res.output, res.output


def test_an_inverted_conversion_would_fail_both_checks(ds, tmp_path, monkeypatch):
    """Were camPose read the other way round, the importer's own check refuses the frame,
    and without that check the ground truth would not render onto the labels."""
    from v2r.importers import p2ilreg

    src, _ = ds
    right = p2ilreg.opencv_camera_from_world
    monkeypatch.setattr(p2ilreg, "opencv_camera_from_world", lambda m, axes: right(rigid_inverse(m), axes))
    with pytest.raises(InputError, match="does not put the preop mesh onto ptsLiverCam00003.ply"):
        import_p2ilreg(src, tmp_path / "out", P2ILRegSettings(part="syn", patients=("01",)))
    import_p2ilreg(src, tmp_path / "out", P2ILRegSettings(part="syn", patients=("01",), pose_tolerance_mm=1e9,
                                                          min_cloud_in_mask=0.0))
    case = load_case(tmp_path / "out" / "01-syn-test-000")
    assert dice(silhouette(case.gt.deformed, case.preop.faces, case.views[0].camera), case.views[0].mask) < 0.5


def test_inverted_campose_is_refused_with_a_hint(tmp_path, liver_mesh):
    """camPose written world-to-camera does not pose the mesh onto the cloud: exit 2, nothing written."""
    make_patient(tmp_path / "ds", liver_mesh, spec=Spec(campose="w2c"))
    err = refused(_import(tmp_path / "ds", tmp_path / "out", "--part", "syn"))
    assert "camPose.yml" in err and "does not put the preop mesh" in err, err
    assert "fits when read as world-to-camera" in err
    assert nothing_written(tmp_path / "out", tmp_path)


def test_wrong_camera_axes_are_refused(ds, tmp_path):
    src, _ = ds
    res = _import(src, tmp_path / "out", "--part", "syn", "--syn-axes", "opencv")
    # camPose and the cloud agree in any axes; only the camera's viewing direction tells them apart
    assert res.exit_code == 2, res.output
    assert "ptsLiverCam00003.ply" in res.stderr and "behind the camera" in res.stderr and "opencv camera axes" in res.stderr


# ---------------------------------------------------------------- real keyframes

def test_real_keyframes_become_cases_in_time_order(ds, tmp_path):
    src, p = ds
    res = _import(src, tmp_path / "out", "--patients", "1")
    assert res.exit_code == 0, res.output
    assert "wrote 1 case(s)" in res.output and "frame_57_json" in res.output  # the 4th test frame is left over
    case = load_case(tmp_path / "out" / "01-real-test-000")
    meta = case.extra["p2ilreg"]
    assert meta["frames"] == ["frame_4_json", "frame_10_json", "frame_23_json"]
    assert meta["scale"] == [pytest.approx(1.04), pytest.approx(1.02), pytest.approx(1.03)]  # kept, not applied
    assert case.gt is None and "not applied" in case.notes
    for v, rec in zip(case.views, meta["views"]):
        np.testing.assert_allclose(v.camera.world_from_camera, np.eye(4))
        np.testing.assert_allclose(v.camera.K, p.real_k)
        assert v.image is not None and 0.02 < v.mask.mean() < 0.9
        assert rec["cloud_in_mask"] > 0.99  # the palette label's liver (= 1) is where the cloud is
        assert np.ptp(v.points, axis=0).max() > 50  # mm, as in the file
    assert CliRunner().invoke(app, ["check", str(tmp_path / "out" / "01-real-test-000")]).exit_code == 0


def test_one_view_per_case_all_splits_and_patients(ds, tmp_path):
    src, _ = ds
    res = _import(src, tmp_path / "out", "--views", "1", "--split", "all", "--preop-frame", "lps")
    assert res.exit_code == 0, res.output
    names = sorted(q.name for q in (tmp_path / "out").iterdir() if q.is_dir())
    assert len(names) == 12 and names[0] == "01-real-test-000" and names[-1] == "05-real-train-001"
    # --preop-frame lps: every case records the mesh frame's posterior (+y in LPS)
    assert all(load_case(tmp_path / "out" / n).posterior.tolist() == [0.0, 1.0, 0.0] for n in names)
    index = json.loads((tmp_path / "out" / "import.json").read_text())
    assert index["format"] == "v2r-import/1" and index["left_out"] == []
    assert index["cases"][0] == {"name": "01-real-train-000", "frames": ["frame_9_json"]}
    assert index["cases"][1]["frames"] == ["frame_100_json"]  # 9 < 100 numerically


@pytest.mark.slow
def test_true_image_size(tmp_path, liver_mesh):
    """The dataset's real 1080 x 1920 frames (rows x columns) import with their own K."""
    size = (1080, 1920)
    make_patient(tmp_path / "ds", liver_mesh, spec=Spec(size=size, real_train=0, real_test=1, syn_train=0, syn_test=1))
    res = _import(tmp_path / "ds", tmp_path / "out", "--views", "1", "--max-points", "5000")
    assert res.exit_code == 0, res.output
    v = load_case(tmp_path / "out" / "01-real-test-000").views[0]
    assert v.mask.shape == size and v.image.shape == size + (3,) and (v.camera.width, v.camera.height) == (1920, 1080)
    assert len(v.points) == 5000


# ---------------------------------------------------------------- bad input

def _rewrite_label(rel, fn):
    def f(src):
        p = src / "01" / rel
        a = np.asarray(Image.open(p))
        Image.fromarray(fn(a).astype(np.uint8)).save(p)
    return f


def _mesh_in_mm(src):
    p = src / "01" / "model" / "reconstructed_mesh_world_m.obj"
    m = trimesh.load(p, process=False)
    m.vertices = m.vertices * 1000
    m.export(p)


def _cloud_in_metres(src):
    p = src / "01" / "real" / "liverPcds" / "frame_10_json.ply"
    write_points(p, np.asarray(trimesh.load(p).vertices) / 1000)


def _half_size_label(src):
    p = src / "01" / "real" / "labels" / "frame_4_json" / "label.png"
    im = Image.open(p)
    im.resize((im.width // 2, im.height // 2), Image.NEAREST).save(p)


def _delete(rel):
    def f(src):
        (src / "01" / rel).unlink()
    return f


def _write(rel, text):
    def f(src):
        (src / "01" / rel).write_text(text)
    return f


REAL = "real/labels/frame_4_json/label.png"
BAD = {
    "mesh in mm": (_mesh_in_mm, [], "reconstructed_mesh_world_m.obj", "looks like millimetres, but metres"),
    "cloud in metres": (_cloud_in_metres, [], "frame_10_json.ply", "looks like metres, but millimetres"),
    "label values 0/1/7": (lambda s: (_rewrite_label(REAL, lambda a: np.where(np.arange(a.shape[1]) < 3, 7, a))(s),
                                      (s / "01" / "real/labels/frame_4_json/label_names.txt").unlink()),
                           [], "label.png", "unknown mask encoding: values {0, 1, 7}"),
    "label value without a name": (_rewrite_label(REAL, lambda a: a * 3), [], "label.png",
                                   "label value 3 has no name in"),
    "label 0/1/2 w/o names": (lambda s: (_rewrite_label(REAL, lambda a: np.where(np.arange(a.shape[1]) < 3, 2, a))(s),
                                         (s / "01" / "real/labels/frame_4_json/label_names.txt").unlink()),
                              [], "label.png", "unknown mask encoding: values {0, 1, 2}"),
    "no liver class": (_write("real/labels/frame_4_json/label_names.txt", "_background_\ntool\n"), [],
                       "label_names.txt", "no class named 'liver'"),
    "inverted real label": (_rewrite_label(REAL, lambda a: 1 - a), [], "frame_4_json.ply", "projects onto the liver"),
    "syn label 3 values": (_rewrite_label("syn/labels/lbl00003.png", lambda a: np.where(a == 0, 0, 255) - (np.arange(a.shape[1]) < 2)),
                           ["--part", "syn"], "lbl00003.png", "unknown mask encoding"),
    "syn label liver = 1": (_rewrite_label("syn/labels/lbl00005.png", lambda a: (a == 0)),
                            ["--part", "syn"], "ptsLiverCam00005.ply", "projects onto the liver"),
    "label half size": (_half_size_label, [], "label.png", "principal point"),
    "image other size": (lambda s: Image.new("RGB", (50, 40)).save(s / "01" / "real/labels/frame_10_json/img.png"),
                         [], "img.png", "but the camera is"),
    "missing CAM_K": (_delete("real/CAM_K.yml"), [], "CAM_K.yml", "missing"),
    "CAM_K 8 values": (_write("real/CAM_K.yml", "{'00000': [{'cam_K': [1, 0, 2, 0, 1, 2, 0, 0]}]}\n"), [],
                       "CAM_K.yml", "cam_K must be 9"),
    "CAM_K not yaml": (_write("real/CAM_K.yml", "{'00000': [{'cam_K': [1, 0\n"), [], "CAM_K.yml", "not valid YAML"),
    "missing cloud": (_delete("real/liverPcds/frame_23_json.ply"), [], "frame_23_json.ply", "missing"),
    "missing label": (_delete("real/labels/frame_23_json/label.png"), [], "label.png", "missing"),
    "missing scale": (_delete("real/scale/frame_10_json.txt"), [], "frame_10_json.txt", "missing"),
    "bad scale": (_write("real/scale/frame_10_json.txt", "1.0 2.0\n"), [], "frame_10_json.txt", "one finite number"),
    "missing split list": (_delete("test_real.txt"), [], "test_real.txt", "missing"),
    "missing mesh": (_delete("model/reconstructed_mesh_world_m.obj"), [], "reconstructed_mesh_world_m.obj", "missing"),
    "camPose without the frame": (lambda s: (s / "01" / "syn/camPose.yml").write_text(
        (s / "01" / "syn/camPose.yml").read_text().replace("'00040'", "'00099'")),
        ["--part", "syn"], "camPose.yml", "no entry for frame ptsLiverCam00040"),
    "camPose not a rotation": (lambda s: (s / "01" / "syn/camPose.yml").write_text(
        "{'00003': [{'cam_R_c2w': [2, 0, 0, 0, 1, 0, 0, 0, 1], 'cam_t_c2w': [0, 0, 0]}]}\n"),
        ["--part", "syn"], "camPose.yml", "not a rotation"),
    "syn id without rank": (_write("test_syn.txt", "ptsLiverCamX\n"), ["--part", "syn"], "test_syn.txt", "5-digit rank"),
    "unknown patient": (lambda s: None, ["--patients", "07"], "07", "missing (not a P2I-LReg patient folder)"),
    "unknown part": (lambda s: None, ["--part", "both"], "--part", "'both' is not one of real, syn"),
    "views 0": (lambda s: None, ["--views", "0"], "--views", "0 is outside [1, inf)"),
}


@pytest.mark.parametrize("name", list(BAD))
def test_bad_input_is_one_line_exit_2_and_nothing_written(name, ds, tmp_path):
    src, _ = ds
    mutate, args, fname, problem = BAD[name]
    mutate(src)
    err = refused(_import(src, tmp_path / "out", *args))
    assert fname in err and problem in err, err
    assert nothing_written(tmp_path / "out", tmp_path)


def test_not_a_dataset_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a P2I-LReg folder"):
        import_p2ilreg(tmp_path / "empty", tmp_path / "out")


def test_failure_on_the_fifth_case_leaves_nothing(ds, tmp_path):
    """Cases are written one by one into one temporary folder: the 5th failing removes them all,
    and an OUT_DIR being replaced (--overwrite) is kept as it was."""
    src, _ = ds
    # patient 01, views 1, split all: train 9, 100, then test 4, 10, 23 (the 5th), 57
    _rewrite_label("real/labels/frame_23_json/label.png", lambda a: a * 3)(src)
    with pytest.raises(InputError, match="frame_23_json/label.png"):
        import_p2ilreg(src, tmp_path / "out", P2ILRegSettings(views=1, split="all", patients=("01",)))
    assert nothing_written(tmp_path / "out", tmp_path)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("x")
    res = _import(src, tmp_path / "out", "--views", "1", "--split", "all", "--overwrite")
    assert res.exit_code == 2 and "frame_23_json" in res.stderr
    assert [q.name for q in (tmp_path / "out").iterdir()] == ["keep.txt"]
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".")]


# ---------------------------------------------------------------- shared pieces

def test_mask_encodings(tmp_path):
    p = tmp_path / "m.png"
    a = np.zeros((4, 5), np.uint8)
    a[1:3, 1:4] = 1
    for stored, encoding, liver in [(a, "nonzero", a == 1), (a * 255, "nonzero", a == 1),
                                    (np.where(a == 1, 0, 255), "zero", a == 1), (np.where(a == 1, 0, 1), "zero", a == 1)]:
        Image.fromarray(stored.astype(np.uint8)).save(p)
        np.testing.assert_array_equal(liver_mask(p, encoding), liver)
    Image.fromarray(np.dstack([a * 255] * 3)).save(p)  # gray stored as RGB
    np.testing.assert_array_equal(liver_mask(p, "nonzero"), a == 1)
    Image.fromarray(a + 1).save(p)  # {1, 2}
    with pytest.raises(InputError, match=r"m.png: unknown mask encoding: values \{1, 2\}"):
        liver_mask(p, "nonzero")
    with pytest.raises(InputError, match="expected liver = 0"):
        liver_mask(p, "zero")
    Image.fromarray(np.dstack([a * 255, a, a])).save(p)
    with pytest.raises(InputError, match="colour image"):
        liver_mask(p, "nonzero")
    # labelme: a palette PNG of class indices, named by label_names.txt
    np.testing.assert_array_equal(liver_mask(_indexed(tmp_path, a * 2), "nonzero", ["_background_", "tool", "liver"]),
                                  a == 1)


def _indexed(tmp_path, values):
    p = tmp_path / "idx.png"
    im = Image.fromarray(values.astype(np.uint8))
    im.putpalette([0, 0, 0, 128, 0, 0, 0, 128, 0] + [0] * 759)
    im.save(p)
    return p


def test_mesh_units_are_checked(tmp_path, liver_mesh):
    p = tmp_path / "liver.ply"
    liver_mesh.export(p)
    np.testing.assert_allclose(read_mesh_mm(p, "mm").vertices, liver_mesh.vertices, atol=1e-4)
    with pytest.raises(InputError, match="liver.ply: mesh extent .* looks like millimetres, but metres are expected"):
        read_mesh_mm(p, "m")
    trimesh.Trimesh(liver_mesh.vertices / 1000, liver_mesh.faces).export(p)
    with pytest.raises(InputError, match=r"looks like metres, but millimetres are expected \(0.2\d+ mm; .*\); pass it"):
        read_mesh_mm(p, "mm", "pass it")
    np.testing.assert_allclose(read_mesh_mm(p, "m").vertices, liver_mesh.vertices, atol=1e-3)


def test_windows_and_natural_order():
    assert sorted(["frame_10_json", "frame_9_json", "frame_100_json"], key=natural_key) == [
        "frame_9_json", "frame_10_json", "frame_100_json"]
    assert windows(list("abcdefg"), 3) == ([("a", "b", "c"), ("d", "e", "f")], ["g"])
    assert windows(list("ab"), 3) == ([], ["a", "b"])
    assert windows(list("ab"), 1) == ([("a",), ("b",)], [])
