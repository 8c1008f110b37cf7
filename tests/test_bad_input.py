"""The contract on bad input, one regression test per class of the issue-13 probe: one line
``error: <file>: <problem>``, exit 2, nothing written; a doubtful input a warning on stderr
and in result.json. (Output locations: tests/test_outdir.py; setting ranges:
tests/test_settings_check.py; random and mutated bytes: tests/test_fuzz.py.)"""

from __future__ import annotations

import json
import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from conftest import CASES, LIVER, cli_one_line_error
from v2r.cli.app import app
from v2r.io.decoding import MAX_PIXELS

CASE = CASES / "p2ilf-rigid"


@pytest.fixture
def case(tmp_path) -> Path:
    """A copy of the shipped rigid case to damage."""
    shutil.copytree(CASE, tmp_path / "case")
    return tmp_path / "case"


def forged_png(path: Path, width: int, height: int) -> None:
    """A PNG whose header declares width x height pixels (gray, 8-bit) with almost no data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))


def _meta(case: Path, **kw) -> None:
    m = json.loads((case / "case.json").read_text())
    m.update(kw)
    (case / "case.json").write_text(json.dumps(m))


def _register(case: Path, out: Path, *args):
    return CliRunner().invoke(app, ["register", str(case), "--pipeline", "rigid", "--out", str(out), "--quiet", *args])


# ---------------------------------------------------------------- bounded decoding

@pytest.fixture(scope="module")
def rgbd_capture(tmp_path_factory, liver_mesh):
    from rgbd_fixture import make_capture

    folder = tmp_path_factory.mktemp("rgbd") / "cap"
    make_capture(folder, liver_mesh, n=1, size=(135, 240))
    return folder


@pytest.fixture(scope="module")
def p2ilreg(tmp_path_factory, liver_mesh):
    from p2ilreg_fixture import Spec, make_patient

    root = tmp_path_factory.mktemp("p2ilreg") / "ds"
    make_patient(root, liver_mesh, "01", Spec(real_train=0, real_test=3, syn_train=0, syn_test=0))
    return root


def test_declared_image_sizes_are_read_before_decoding(case, tmp_path, rgbd_capture, p2ilreg):
    """A PNG declaring 60000 x 60000 pixels, in check, register and both importers; and a
    mask whose header differs from the camera is refused before it is decoded."""
    forged_png(case / "view0" / "mask.png", 60000, 60000)
    for args in (["check", str(case)], ["register", str(case), "--pipeline", "rigid", "--out", str(tmp_path / "o")]):
        line = cli_one_line_error(args)
        assert "mask.png: mask declares 60000 x 60000 pixels, more than v2r decodes" in line, line
    forged_png(case / "view0" / "mask.png", 961, 540)
    assert "mask is 961 x 540 but the camera is 960 x 540" in cli_one_line_error(["check", str(case)])
    src = tmp_path / "cap"
    shutil.copytree(rgbd_capture, src)
    forged_png(next(src.glob("*_mask.png")), 60000, 60000)
    line = cli_one_line_error(["import", "rgbd", str(src), str(tmp_path / "r"), "--mesh", str(LIVER), "--views", "1"])
    assert "_mask.png: mask declares 60000 x 60000 pixels" in line, line
    ds = tmp_path / "ds"
    shutil.copytree(p2ilreg, ds)
    label = next((ds / "01" / "real" / "labels").rglob("label.png"))
    forged_png(label, 60000, 60000)
    line = cli_one_line_error(["import", "p2ilreg", str(ds), str(tmp_path / "p")])
    assert "label.png: label declares 60000 x 60000 pixels" in line, line
    assert not any((tmp_path / n).exists() for n in ("o", "r", "p"))
    assert 8000 * 8000 > MAX_PIXELS  # a real 20000 x 20000 PNG is refused by the same header check


def test_depth_arrays_are_checked_from_their_header(case):
    np.save(case / "view0" / "depth.npy", np.zeros((2, 3), np.float32))
    assert "depth is (2, 3) but the camera is (540, 960)" in cli_one_line_error(["check", str(case)])
    header = {"descr": "<f4", "fortran_order": False, "shape": (100000, 100000)}
    with open(case / "view0" / "depth.npy", "wb") as f:
        np.lib.format.write_array_header_1_0(f, header)
    assert "declares shape (100000, 100000), more than v2r reads" in cli_one_line_error(["check", str(case)])


def test_json_is_bounded_and_strict(case):
    """Deep nesting, a 5000-digit integer, NaN, duplicate keys: one line each, no traceback."""
    meta = case / "case.json"
    good = meta.read_text()
    for text, problem in (("[" * 100000 + "]" * 100000, "nested deeper than"),
                          (good[:-2] + ', "x": ' + "9" * 5000 + "}", "an integer of 5000 digits"),
                          (good[:-2] + ', "x": NaN}', "NaN is not a JSON number"),
                          (good[:-2] + ', "views": ["view0"]}', "duplicate key 'views'")):
        meta.write_text(text)
        line = cli_one_line_error(["check", str(case)])
        assert line.startswith(f"error: {meta}: not valid JSON") and problem in line, line


# ---------------------------------------------------------------- meshes

def _ply(path: Path, vertices, faces) -> None:
    trimesh.Trimesh(np.asarray(vertices, float), np.asarray(faces), process=False).export(str(path))


def test_face_indices_are_validated(case, tmp_path, rgbd_capture, liver_mesh):
    """Out of range crashed check and register; negative wrapped to another vertex; import
    rgbd copied such a mesh into a case. Now all refuse it, naming the face."""
    v, f = liver_mesh.vertices, liver_mesh.faces.copy()
    for bad, problem in ((len(v) + 5, f"refers to vertex {len(v) + 5}"), (-1, "refers to vertex -1")):
        f2 = f.copy()
        f2[7, 1] = bad
        _ply(case / "preop.ply", v, f2)
        for args in (["check", str(case)], ["register", str(case), "--pipeline", "rigid", "--out", str(tmp_path / "o")],
                     ["import", "rgbd", str(rgbd_capture), str(tmp_path / "r"), "--mesh", str(case / "preop.ply"),
                      "--views", "1"]):
            line = cli_one_line_error(args)
            assert "preop.ply: face 7 " in line and problem in line and f"has {len(v)} vertices" in line, line
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


def test_surfaces_no_liver_can_be(case, liver_mesh):
    v = liver_mesh.vertices
    _ply(case / "preop.ply", v[:3], [[0, 1, 2]])
    assert "mesh has 1 face(s)" in cli_one_line_error(["check", str(case)])
    flat = v.copy()
    flat[:, 2] = flat[:, 2] * 1e-3 + 50.0
    _ply(case / "preop.ply", flat, liver_mesh.faces)
    assert "mesh is flat" in cli_one_line_error(["check", str(case)])
    far = np.vstack([v, [[5000.0, 0.0, 0.0]]])
    _ply(case / "preop.ply", far, liver_mesh.faces)
    shutil.rmtree(case / "gt")  # its vertex count is the preop's
    r = CliRunner().invoke(app, ["check", str(case)])
    assert r.exit_code == 0 and "warning:" in r.stderr and "1 vertices on no face lie up to" in r.stderr, r.output


@pytest.mark.parametrize("deform", ["smooth", "neohookean"])
def test_synth_refuses_a_slab_too_thin_for_its_targets(tmp_path, deform):
    # 100 x 100 x 12 mm: not flat, but no point lies the targets' 7 mm inside it
    trimesh.creation.box((100.0, 100.0, 12.0)).export(tmp_path / "slab.ply")
    line = cli_one_line_error(["synth", str(tmp_path / "o"), "--mesh", str(tmp_path / "slab.ply"),
                               "--deform", deform])
    assert "slab.ply: cannot synthesize a case from this mesh" in line and "inside the surface" in line, line
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- plausibility

def test_unit_mixups_are_refused(case, tmp_path):
    """convert-units --from m on a case already in mm (a 200 m liver); a preop 1000 x too
    large or in cm; a cloud in other units than the preop."""
    line = cli_one_line_error(["convert-units", str(case), str(tmp_path / "m"), "--from", "m"])
    assert "the preop is" in line and "not a liver's size" in line and "look like millimetres" in line, line
    assert not (tmp_path / "m").exists()
    preop = trimesh.load(str(CASE / "preop.ply"), process=False)
    for k, unit in ((1000.0, None), (0.1, "centimetres")):
        _ply(case / "preop.ply", preop.vertices * k, preop.faces)
        line = cli_one_line_error(["check", str(case)])
        assert "not a liver's size" in line and (unit is None or unit in line), line
    _ply(case / "preop.ply", preop.vertices, preop.faces)
    pts = trimesh.load(str(CASE / "view1" / "points.ply")).vertices
    trimesh.PointCloud(pts * 10.0).export(str(case / "view1" / "points.ply"))
    line = cli_one_line_error(["check", str(case)])
    assert "view1" in line and ("different units" in line or "not a laparoscopic" in line), line


def test_true_is_not_a_number(case, tmp_path, rgbd_capture):
    cam = json.loads((case / "view0" / "camera.json").read_text())
    (case / "view0" / "camera.json").write_text(json.dumps({**cam, "fx": True}))
    assert "camera.json: 'fx' is not a number: true" in cli_one_line_error(["check", str(case)])
    src = tmp_path / "cap"
    shutil.copytree(rgbd_capture, src)
    intr = json.loads((src / "intrinsics.json").read_text())
    (src / "intrinsics.json").write_text(json.dumps({**intr, "fy": True}))
    line = cli_one_line_error(["import", "rgbd", str(src), str(tmp_path / "r"), "--mesh", str(LIVER), "--views", "1"])
    assert "intrinsics.json: 'fy' is not a number" in line, line


def test_an_implausible_lens_is_refused(tmp_path, rgbd_capture):
    src = tmp_path / "cap"
    shutil.copytree(rgbd_capture, src)
    intr = json.loads((src / "intrinsics.json").read_text())
    (src / "intrinsics.json").write_text(json.dumps({**intr, "k1": "1e6"}))
    line = cli_one_line_error(["import", "rgbd", str(src), str(tmp_path / "r"), "--mesh", str(LIVER), "--views", "1"])
    assert "without a source pixel: not a plausible lens calibration" in line, line
    assert not (tmp_path / "r").exists()


def test_repeated_views_and_lossy_masks(case):
    _meta(case, views=["view0", "view1", "view0"])
    assert "view 'view0' is listed 2 times" in cli_one_line_error(["check", str(case)])
    _meta(case, views=["view0", "view1", "view2"])
    shutil.rmtree(case / "view2")
    shutil.copytree(case / "view1", case / "view2")
    r = CliRunner().invoke(app, ["check", str(case)])
    assert r.exit_code == 0 and "view2: identical to view1" in r.stderr, r.output
    mask = cv2.imread(str(case / "view0" / "mask.png"), cv2.IMREAD_UNCHANGED)
    ok, jpeg = cv2.imencode(".jpg", mask)
    (case / "view0" / "mask.png").write_bytes(jpeg.tobytes())
    assert "mask is a JPEG file, not a PNG" in cli_one_line_error(["check", str(case)])


@pytest.mark.slow
def test_a_view_without_known_pixels_reports_no_dice(case, tmp_path):
    """ignore.png covering everything: that view's Dice is null (not 1.000 from zero known
    pixels), a warning says so, and with every view blind the seed is low-confidence."""
    cv2.imwrite(str(case / "view0" / "ignore.png"), np.full((540, 960), 255, np.uint8))
    r = _register(case, tmp_path / "o")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["dice_per_view"][0] is None and all(0.9 < d <= 1 for d in res["dice_per_view"][1:])
    assert any("ignore.png: covers every pixel" in w for w in res["warnings"]) and "covers every pixel" in r.stderr
    for k in (1, 2):
        cv2.imwrite(str(case / f"view{k}" / "ignore.png"), np.full((540, 960), 255, np.uint8))
    r = _register(case, tmp_path / "o")
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["dice"] is None and res["rigid_seed_confidence"]["silhouette_dice"] is None and res["low_confidence"]
    assert any("no view has a known silhouette pixel" in w for w in res["warnings"])


# ---------------------------------------------------------------- paths in case.json

def test_case_json_names_stay_inside_the_case(case, tmp_path):
    """Policy (docs/case-format.md): case.json names files and folders directly inside the
    case ('..', separators and absolute paths refused); symbolic links are followed."""
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    shutil.copy(case / "preop.ply", outside / "preop.ply")
    for key, value in (("preop", "../elsewhere/preop.ply"), ("preop", str(outside / "preop.ply")),
                       ("views", ["view0", "../case/view1"]), ("views", ["gt"])):
        _meta(case, **{key: value})
        line = cli_one_line_error(["check", str(case)])
        assert line.startswith(f"error: {case / 'case.json'}: ") and (
            "directly inside the case folder" in line or "reserved" in line), line
    _meta(case, preop="linked.ply", views=["view0", "view1", "view2"])
    (case / "linked.ply").symlink_to(outside / "preop.ply")
    r = CliRunner().invoke(app, ["check", str(case)])
    assert r.exit_code == 0 and r.output.strip().endswith("ok"), r.output


# ---------------------------------------------------------------- --init

def test_init_is_a_bounded_regular_file_with_a_plausible_pose(tmp_path):
    """--init: a symlink to /dev/zero (read until the OOM killer) or a FIFO (blocks forever)
    is refused before any read; so are a huge file and an implausible pose."""
    import os
    import signal

    out = tmp_path / "out"
    base = ["register", str(CASE), "--pipeline", "rigid", "--out", str(out), "--quiet", "--init"]
    (tmp_path / "zero.json").symlink_to("/dev/zero")
    os.mkfifo(tmp_path / "fifo.json")
    (tmp_path / "big.json").write_bytes(b" " * (17 * 2**20))
    pose = json.loads((CASE / "gt" / "transform.json").read_text())
    for name, change in (("far", {"translation": [1e300, 0, 0]}), ("huge", {"scale": 1e300}),
                         ("tiny", {"scale": 1e-6}), ("twice", {"rotation": (2 * np.eye(3)).tolist()})):
        (tmp_path / f"{name}.json").write_text(json.dumps({**pose, **change}))
    signal.alarm(60)  # a blocking read would hang the suite instead of failing it
    try:
        for name, problem in (("zero", "is a device, FIFO or socket, not a regular file"),
                              ("fifo", "is a device, FIFO or socket, not a regular file"),
                              ("big", "more than a v2r JSON file may be"),
                              ("far", "translation 1e+300 mm is beyond"), ("huge", "scale 1e+300 is outside"),
                              ("tiny", "scale 1e-06 is outside"), ("twice", "not a proper rotation")):
            line = cli_one_line_error(base + [str(tmp_path / f"{name}.json")])
            assert line.startswith(f"error: {tmp_path / name}.json: ") and problem in line, line
    finally:
        signal.alarm(0)
    assert not out.exists()


# ---------------------------------------------------------------- small cameras

@pytest.fixture(scope="module")
def small_camera_cases(tmp_path_factory, liver_mesh):
    """128 x 72 and 64 x 36 synthetic cases, and a 1 x 1 one made from the second."""
    from v2r.io.case import save_case
    from v2r.synth.cases import SynthSettings, synthesize

    root = tmp_path_factory.mktemp("small-cameras")
    for w, h in ((128, 72), (64, 36)):
        save_case(synthesize(liver_mesh, 3, SynthSettings(width=w, height=h, views=2, occluders=(0, 0),
                                                          max_points=2000)), root / f"{w}x{h}")
    shutil.copytree(root / "64x36", root / "1x1")
    for v in ("view0", "view1"):
        cam = json.loads((root / "1x1" / v / "camera.json").read_text())
        cam.update(width=1, height=1, fx=cam["fx"] / 64, fy=cam["fy"] / 64, cx=0.5, cy=0.5)
        (root / "1x1" / v / "camera.json").write_text(json.dumps(cam))
        cv2.imwrite(str(root / "1x1" / v / "mask.png"), np.full((1, 1), 255, np.uint8))
        (root / "1x1" / v / "image.png").unlink(missing_ok=True)
    _meta(root / "1x1")
    return root


@pytest.mark.slow
@pytest.mark.parametrize("size", ["128x72", "64x36", "1x1"])
def test_cameras_smaller_than_the_render_size_register(small_camera_cases, tmp_path, size):
    """The TTO's working resolution follows an image smaller than it (no "downsample_mask
    only shrinks"); a 1 x 1 image registers on its cloud, with a warning saying so."""
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["register", str(small_camera_cases / size), "--out", str(out), "--quiet",
                                   "--no-cache", "--threads", "1"])
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    result = json.loads((out / "result.json").read_text())
    assert result["gt"]["tre_mean_mm"] < 30
    tiny = [w for w in result["warnings"] if "px image: its mask tells little" in w]
    assert bool(tiny) == (size == "1x1") and (not tiny or "warning: " + tiny[0] in res.output)


# ---------------------------------------------------------------- options

# (command, option, a bad value, what the line says): every numeric option of every command
# has a row (test_every_numeric_option_has_a_range_and_a_row), and so has every choice
BAD_OPTIONS = [
    ("synth", "--mesh-scale", "0", "0.0 is outside (0, inf)"),
    ("synth", "--seed", "-1", "-1 is outside [0, 4294967295]"),
    ("synth", "--views", "0", "0 is outside [1, 100]"),
    ("synth", "--deform", "bogus", "'bogus' is not one of none, smooth, fem, neohookean"),
    ("synth", "--amplitude", "9-3", "range '9-3' has low > high"),
    ("synth", "--visible-fraction", "1.5", "1.5 is outside (0, 1]"),
    ("synth", "--width", "8", "8 is outside [16, 8192]"),
    ("synth", "--height", "nan", "valid integer"),
    ("synth", "--occluders", "0-99", "99 is outside [0, 10]"),
    ("synth", "--scale", "nan", "nan is outside (0, 10]"),
    ("synth", "--max-points", "0", "0 is outside [1, inf)"),
    ("convert-units", "--from", "km", "'km' is not one of mm, cm, m"),
    ("register", "--seed", "4294967296", "4294967296 is outside [0, 4294967295]"),
    ("register", "--threads", "-1", "-1 is outside [0, 256]"),
    ("register", "--mode", "bogus", "'bogus' is not one of rigid, tto, cpd, amortized, amortized+tto"),
    ("register", "--scale", "bogus", "'bogus' is not one of bounded, fixed"),
    ("register", "--device", "cuda:99", "'cuda:99' is not one of auto, cpu, cuda"),
    ("prepare", "--seed", "-1", "-1 is outside [0, 4294967295]"),
    ("prepare", "--minutes", "0", "0.0 is outside (0, 1440]"),
    ("prepare", "--steps", "-1", "-1 is outside [0, 10000000]"),
    ("prepare", "--workers", "0", "0 is outside [1, 64]"),
    ("train", "--threads", "-1", "-1 is outside [0, 256]"),
    ("compare", "--seed", "1.5", "valid integer"),
    ("compare", "--threads", "-1", "-1 is outside [0, 256]"),
    ("compare", "--workers", "100000", "100000 is outside [1, 256]"),
    ("compare", "--methods", "tto,bogus", "'bogus' is not one of tto, amortized, amortized+tto, rigid"),
    ("compare", "--methods", ",", "give at least one of tto"),
    ("compare", "--executor", "bogus", "'bogus' is not one of local, ray"),
    ("bench", "--seed", "-1", "-1 is outside [0, 4294967295]"),
    ("bench", "--workers", "0", "0 is outside [1, 256]"),
    ("bench", "--threads", "1000", "1000 is outside [0, 256]"),
    ("bench", "--limit", "-1", "-1 is outside [0, inf)"),
    ("bench", "--init", "bogus", "'bogus' is not one of seed, truth"),
    ("bench", "--executor", "bogus", "'bogus' is not one of local, ray"),
    ("import p2ilreg", "--part", "bogus", "'bogus' is not one of real, syn"),
    ("import p2ilreg", "--split", "bogus", "'bogus' is not one of train, test, all"),
    ("import p2ilreg", "--syn-axes", "bogus", "'bogus' is not one of auto, blender, opencv"),
    ("import p2ilreg", "--views", "0", "0 is outside [1, inf)"),
    ("import p2ilreg", "--max-points", "0", "0 is outside [1, inf)"),
    ("import p2ilreg", "--min-cloud-in-mask", "2", "2.0 is outside [0, 1]"),
    ("import rgbd", "--mesh-units", "km", "'km' is not one of mm, cm, m"),
    ("import rgbd", "--depth-scale", "inf", "inf is outside (0, inf)"),
    ("import rgbd", "--views", "0", "0 is outside [1, inf)"),
    ("import rgbd", "--max-points", "0", "0 is outside [1, inf)"),
]


def _command_args(command: str, out: Path) -> list[str]:
    """The command with valid arguments: only the option under test is wrong."""
    o = str(out)
    return {"synth": ["synth", o, "--mesh", str(LIVER)], "convert-units": ["convert-units", str(CASE), o],
            "register": ["register", str(CASE), "--out", o, "--pipeline", "rigid"],
            "prepare": ["prepare", str(LIVER), "--out", o], "train": ["train", o],
            "compare": ["compare", str(CASE), "--out", o], "bench": ["bench", str(CASE), "--out", o],
            "import p2ilreg": ["import", "p2ilreg", str(CASES), o],
            "import rgbd": ["import", "rgbd", str(CASES), o, "--mesh", str(LIVER)]}[command]


@pytest.mark.parametrize("command, option, value, problem", BAD_OPTIONS,
                         ids=[f"{c}{o}={v}" for c, o, v, _ in BAD_OPTIONS])
def test_every_option_is_checked_before_any_work(tmp_path, command, option, value, problem):
    line = cli_one_line_error(_command_args(command, tmp_path / "o") + [option, value])
    assert line.startswith(f"error: {option}: ") and problem in line, line
    assert list(tmp_path.iterdir()) == []


def _commands(group, prefix=""):
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, f"{prefix}{name} ")
        else:
            yield prefix + name, cmd


def _numeric(param) -> bool:
    import typing

    hint = param.type_descriptor.annotation
    args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    return any(a in (int, float) for a in args)


def test_every_numeric_option_has_a_range_and_a_row():
    """A new number option without a range check (``cli_support.in_range``, or a setting's
    ``RANGES`` by ``setting_range``), or without a row in BAD_OPTIONS, fails here."""
    import typer

    from v2r.cli.support import in_range

    numeric = {(c, max(p.opts, key=len)): p for c, cmd in _commands(typer.main.get_command(app)) for p in cmd.params
               if p.param_type_name == "option" and _numeric(p)}
    assert len(numeric) > 20  # the introspection still finds them
    unranged = sorted(k for k, p in numeric.items() if getattr(p.callback, "__qualname__", "") !=
                      in_range(None).__qualname__)
    assert unranged == [], f"numeric options without a range callback: {unranged}"
    missing = sorted(set(numeric) - {(c, o) for c, o, _, _ in BAD_OPTIONS})
    assert missing == [], f"numeric options without a row in BAD_OPTIONS: {missing}"


# ---------------------------------------------------------------- the CLI audit (warp, synth, train, folders)

@pytest.fixture(scope="module")
def warp_result(tmp_path_factory, liver_mesh) -> Path:
    """A result folder with only a rigid deformation.npz of the liver: what ``v2r warp`` reads."""
    from v2r.geometry.transform import Similarity
    from v2r.nonrigid.deformation import VolumeDeformation

    root = tmp_path_factory.mktemp("warp-result")
    VolumeDeformation.build(liver_mesh.vertices, liver_mesh.faces, Similarity(1.0, np.eye(3), np.zeros(3))).save(
        root / "deformation.npz")
    return root


def test_warp_refuses_unreadable_geometry_in_one_line(warp_result, tmp_path):
    """meshio ended the process (its own coloured line, exit 1) on a .vtk or .vtu it could
    not parse; trimesh's empty scene for a PNG named .obj read as "several meshes"."""
    import meshio

    png = (CASE / "view0" / "mask.png").read_bytes()
    for name, data, problem in (("a.vtk", b"hello", "unreadable (ReadError"), ("a.vtu", b"hello", "unreadable (ReadError"),
                                ("a.obj", png, "holds no mesh or points: not a .obj file?"),
                                ("a.stl", b"hello", "holds no mesh or points: not a .stl file?")):
        (tmp_path / name).write_bytes(data)
        line = cli_one_line_error(["warp", str(warp_result), str(tmp_path / name), "--out", str(tmp_path / f"w{name}")])
        assert line.startswith(f"error: {tmp_path / name}: ") and problem in line, line
    (tmp_path / "d.ply").mkdir()
    assert "d.ply: is a folder, not a file" in cli_one_line_error(["warp", str(warp_result), str(tmp_path / "d.ply")])
    assert not any(p.name.startswith("w") for p in tmp_path.iterdir())
    pts = np.asarray(trimesh.load(str(LIVER), process=False).vertices)[:20]
    for suffix in (".vtk", ".vtu"):  # readable ones still warp, through the format's own reader
        meshio.write(str(tmp_path / f"ok{suffix}"), meshio.Mesh(pts, [("vertex", np.arange(20)[:, None])]))
        r = CliRunner().invoke(app, ["warp", str(warp_result), str(tmp_path / f"ok{suffix}"),
                                     "--out", str(tmp_path / f"okw{suffix}")])
        assert r.exit_code == 0 and "warped 20 points" in r.output, r.output
        np.testing.assert_allclose(meshio.read(str(tmp_path / f"okw{suffix}")).points, pts, atol=1e-6)


def test_a_damaged_deformation_npz_is_one_line(warp_result, tmp_path):
    """Empty, mis-shaped or mistyped arrays raised numpy's and Open3D's tracebacks; a negative
    face index wrapped to another node and float tetrahedra were truncated, both silently."""
    good = dict(np.load(warp_result / "deformation.npz"))
    faces = good["faces"].copy()
    faces[3, 1] = -1
    (tmp_path / "pts.csv").write_text("x,y,z\n" + ",".join(f"{c:.3f}" for c in good["nodes"][0]) + "\n")
    for change, problem in (({"tets": good["tets"][:0]}, "tets must be a non-empty (N, 4) array, got shape (0, 4)"),
                            ({"faces": good["faces"][:0]}, "faces must be a non-empty (N, 3) array"),
                            ({"faces": good["faces"][:, :2]}, "faces must be a non-empty (N, 3) array"),
                            ({"nodes": good["nodes"].astype(str)}, "nodes must be real numbers"),
                            ({"nodes": good["nodes"].astype(complex)}, "nodes must be real numbers"),
                            ({"tets": good["tets"] + 0.5}, "tets must be integer indices"),
                            ({"faces": faces}, "faces refer to node -1"),
                            ({"displacement": good["displacement"][:-1]}, "displacement must have the nodes' shape")):
        res = tmp_path / "res"
        res.mkdir(exist_ok=True)
        np.savez(res / "deformation.npz", **{**good, **change})
        line = cli_one_line_error(["warp", str(res), str(tmp_path / "pts.csv"), "--out", str(tmp_path / "w.csv")])
        assert line.startswith(f"error: {res / 'deformation.npz'}: ") and problem in line, line
    assert not (tmp_path / "w.csv").exists()


def test_synth_refuses_a_mesh_scale_that_makes_no_liver(tmp_path):
    """--mesh-scale 1000 on a liver in mm wrote a 215 m liver that `v2r check` refuses."""
    line = cli_one_line_error(["synth", str(tmp_path / "o"), "--mesh", str(LIVER), "--mesh-scale", "1000"])
    assert line.startswith(f"error: {LIVER}: at --mesh-scale 1000 the mesh is 2.148e+05 mm across"), line
    assert "not a liver's size" in line and "looks like millimetres: --mesh-scale 1" in line, line
    assert not (tmp_path / "o").exists()


def test_train_refuses_bad_livers_before_making_its_folder(tmp_path):
    """A config without a training liver, or with an unreadable one, left an empty OUT_DIR."""
    (tmp_path / "none.toml").write_text("[train]\nseed = 0\n")
    (tmp_path / "bad.ply").write_text("hello")
    (tmp_path / "bad.toml").write_text(f'[[livers]]\nname = "x"\npath = "{tmp_path / "bad.ply"}"\nrole = "train"\n')
    for cfg, problem in (("none.toml", f"{tmp_path / 'none.toml'}: the training config lists no training liver"),
                         ("bad.toml", "bad.ply: unreadable mesh")):
        line = cli_one_line_error(["train", str(tmp_path / "run"), "--config", str(tmp_path / cfg)])
        assert problem in line, line  # the first named no file
        assert not (tmp_path / "run").exists()


def test_train_resume_refuses_a_damaged_or_foreign_checkpoint_in_one_line(tmp_path):
    """A checkpoint of the run's own config but without its run state (a model.pt copied in, or
    one damaged) was a KeyError, a size mismatch, or a ValueError after the cases were built."""
    import torch

    from v2r.amortized.checkpoint import save_checkpoint
    from v2r.amortized.training import Vis2RegNet, load_train_config

    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[[livers]]\nname = "x"\npath = "{LIVER}"\nrole = "train"\n')
    s = load_train_config(cfg)
    net = Vis2RegNet(s.network, s.seed)
    state = dict(config=s.to_dict(), split={}, stage=1, step=3, history=[], seconds={})
    weights = net.state_dict()
    first = next(iter(weights))
    run = tmp_path / "run"
    for extra, model, problem in (
            ({k: v for k, v in state.items() if k != "stage"}, None, "stage None is not 1, 2 or 3"),
            ({**state, "step": -1}, None, "step -1 is not a count"),
            ({**state, "history": {}}, None, "'history' is not a list"),
            (state, {**weights, first: torch.zeros(7)}, "RuntimeError: Error(s) in loading state_dict"),
            ({**state, "optimizer": {"state": {}, "param_groups": []}}, None, "ValueError: loaded state dict has")):
        ckpt = save_checkpoint(run / "checkpoint.pt", net, **extra)
        if model is not None:
            d = torch.load(ckpt, weights_only=True)
            torch.save({**d, "model": model}, ckpt)
        line = cli_one_line_error(["train", str(run), "--config", str(cfg), "--resume", "--quiet"])
        assert line.startswith(f"error: {ckpt}: not a resumable training checkpoint: {problem}"), line
        assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt"]  # no cache built first
    ckpt.unlink()
    ckpt.mkdir()
    assert cli_one_line_error(["train", str(run), "--config", str(cfg), "--resume"]) == \
        f"error: {ckpt}: is a folder, not a checkpoint"


def test_a_folder_or_file_in_the_wrong_place_is_named(case, tmp_path):
    """A folder where a file belongs read as "missing" (or "Is a directory", or "not a valid
    .npy file"); a file where a folder belongs as "folder missing"."""
    for rel in ("preop.ply", "view0/mask.png", "view0/depth.npy", "view0/image.png"):
        saved = tmp_path / "saved"
        p = case / rel
        if p.exists():
            shutil.move(p, saved)
        p.mkdir()
        line = cli_one_line_error(["check", str(case)])
        assert line == f"error: {p}: is a folder, not a file", line
        p.rmdir()
        if saved.exists():
            shutil.move(saved, p)
    (tmp_path / "p.toml").mkdir()
    assert cli_one_line_error(["register", str(case), "--pipeline", str(tmp_path / "p.toml"), "--out",
                               str(tmp_path / "o")]).endswith("p.toml: is a folder, not a pipeline file")
    f = case / "preop.ply"
    assert cli_one_line_error(["bench", str(f), "--out", str(tmp_path / "b")]) == \
        f"error: {f}: is a file, not a cases folder"
    assert cli_one_line_error(["import", "p2ilreg", str(f), str(tmp_path / "p")]) == \
        f"error: {f}: is a file, not a folder"
    assert not any((tmp_path / n).exists() for n in ("o", "b", "p"))


def test_a_pipeline_base_error_names_the_file(tmp_path):
    (tmp_path / "p.toml").write_text('base = "no-such-pipeline"\n')
    line = cli_one_line_error(["register", str(CASE), "--pipeline", str(tmp_path / "p.toml"), "--out",
                               str(tmp_path / "o")])
    assert line.startswith(f"error: {tmp_path / 'p.toml'}: base: unknown pipeline 'no-such-pipeline'"), line


def test_intrinsics_no_laparoscope_has_are_warned(case):
    r = CliRunner().invoke(app, ["check", str(case)])
    assert r.exit_code == 0 and "warning" not in r.stderr, r.output
    cam = json.loads((case / "view0" / "camera.json").read_text())
    (case / "view0" / "camera.json").write_text(json.dumps({**cam, "cx": -1e6}))
    (case / "view1" / "camera.json").write_text(json.dumps({**cam, "fx": cam["fx"] * 1e-3}))
    r = CliRunner().invoke(app, ["check", str(case)])
    assert r.exit_code == 0 and r.output.strip().endswith("ok"), r.output
    assert "view0/camera.json: the principal point (-1e+06, " in r.stderr, r.stderr
    assert "view1/camera.json: fx / fy is 0.001" in r.stderr and "a field of view of 180 degrees" in r.stderr, r.stderr


def test_coincident_points_are_not_called_metres(case):
    """A cloud (or mesh) of one repeated point read as "extent 0 looks like metres"."""
    p = np.asarray(trimesh.load(str(case / "view0" / "points.ply")).vertices)
    trimesh.PointCloud(np.repeat(p[:1], 50, 0)).export(str(case / "view0" / "points.ply"))
    line = cli_one_line_error(["check", str(case)])
    assert line == f"error: {case / 'view0' / 'points.ply'}: point cloud's 50 points all lie at one position: " \
                   "nothing of the surface to fit", line
    _ply(case / "preop.ply", np.zeros((6, 3)), [[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5]])
    assert cli_one_line_error(["check", str(case)]).endswith("preop.ply: the mesh's 6 vertices all lie at one position")


@pytest.mark.slow
def test_clouds_too_sparse_for_any_distance_to_data_still_register(case, tmp_path):
    """Five points per view: no cloud point is left near the surface, every distance is inf
    (null in result.json), and the summary line and report.html formatted None: a traceback
    after the fit, exit 1."""
    for v in ("view0", "view1", "view2"):
        p = np.asarray(trimesh.load(str(case / v / "points.ply")).vertices)
        trimesh.PointCloud(p[:5]).export(str(case / v / "points.ply"))
    r = CliRunner().invoke(app, ["register", str(case), "--pipeline", "rigid", "--out", str(tmp_path / "o")])
    assert r.exit_code == 0 and "Traceback" not in r.output, r.output
    assert "distance to data: no cloud point is left to measure it from" in r.output and "clouds too sparse" in r.stderr
    res = json.loads((tmp_path / "o" / "result.json").read_text())
    assert res["distance_to_data"]["max_mm"] is None and res["low_confidence"]
    assert "Distance to data: no cloud point is left to measure it from" in (tmp_path / "o" / "report.html").read_text()


def test_the_amortized_network_refuses_clouds_smaller_than_its_graph(case, tmp_path):
    """One point per view: the matcher's kNN graph raised "knn_graph needs more than k = 16
    points" as a traceback; now one line that names the modes that register it."""
    for v in ("view0", "view1", "view2"):
        p = np.asarray(trimesh.load(str(case / v / "points.ply")).vertices)
        trimesh.PointCloud(p[:1]).export(str(case / v / "points.ply"))
    line = cli_one_line_error(["register", str(case), "--mode", "amortized", "--out", str(tmp_path / "o"),
                               "--no-cache", "--threads", "1", "--quiet"])
    assert line.startswith(f"error: {case}: the amortized network needs more than 16 observed points"), line
    assert "--mode tto or rigid" in line and not (tmp_path / "o").exists()


def test_rigid_settings_that_sample_the_preop_past_any_memory_are_refused(tmp_path):
    """voxel_fraction = 1e-6 is inside its range (0, 0.5] but asked numpy for 111 TiB of
    surface samples (a MemoryError traceback); so did a tiny voxel with a large spacing, by
    the FPFH samples of voxel_fraction / model_density."""
    for name, keys, problem in (("vox", "voxel_fraction = 1e-6", "voxel_fraction x surface_spacing_voxels = 2.5e-07"),
                                ("fpfh", "voxel_fraction = 1e-6\nsurface_spacing_voxels = 1000.0",
                                 "voxel_fraction / model_density = 3.33e-07"),
                                ("dense", "voxel_fraction = 0.05\nmodel_density = 100.0",
                                 "voxel_fraction / model_density = 0.0005")):
        toml = tmp_path / f"{name}.toml"
        toml.write_text(f'name = "{name}"\nmode = "rigid"\n[rigid]\n{keys}\n')
        for args in (["register", str(CASE), "--out", str(tmp_path / "o")], ["prepare", str(LIVER), "--cache",
                                                                           str(tmp_path / "c")]):
            line = cli_one_line_error(args + ["--pipeline", str(toml)])
            assert line.startswith(f"error: {toml}: [rigid]: {problem}") and "keep it >= 0.001" in line, line
    assert not (tmp_path / "o").exists() and not (tmp_path / "c").exists()


# ---------------------------------------------------------------- the fuzz14 probe

def test_a_camera_pose_past_any_laparoscope_is_refused(case, tmp_path):
    """A world_from_camera translated 1e300 mm passed the rigidity check and overflowed scipy's
    kd-tree in the rigid seed (a traceback, exit 1; in bench a failed row)."""
    cam = json.loads((case / "view1" / "camera.json").read_text())
    pose = np.eye(4)
    pose[0, 3] = 1e300
    (case / "view1" / "camera.json").write_text(json.dumps({**cam, "world_from_camera": pose.tolist()}))
    for args in (["check", str(case)], ["register", str(case), "--pipeline", "rigid", "--out", str(tmp_path / "o")]):
        line = cli_one_line_error(args)
        assert line.startswith(f"error: {case / 'view1' / 'camera.json'}: 'world_from_camera' translation "
                               "1e+300 mm"), line
    assert not (tmp_path / "o").exists()



def test_a_preop_without_area_is_refused(case, tmp_path, rgbd_capture, liver_mesh):
    """Every face degenerate (two corners the same vertex): check passed it, register and
    prepare raised numpy's "Probabilities contain NaN", import rgbd wrote such cases."""
    f = liver_mesh.faces.copy()
    f[:, 2] = f[:, 1]
    _ply(case / "preop.ply", liver_mesh.vertices, f)
    shutil.rmtree(case / "gt")
    for args in (["check", str(case)], ["register", str(case), "--pipeline", "rigid", "--out", str(tmp_path / "o")],
                 ["prepare", str(case / "preop.ply"), "--cache", str(tmp_path / "c")],
                 ["import", "rgbd", str(rgbd_capture), str(tmp_path / "r"), "--mesh", str(case / "preop.ply"),
                  "--views", "1"]):
        line = cli_one_line_error(args)
        assert line.startswith(f"error: {case / 'preop.ply'}: the mesh's 8000 faces have no area"), line
    assert not any((tmp_path / n).exists() for n in ("o", "c", "r"))
    # "v x y" lines: trimesh reads 2-D vertices (refused as "flat" before the area was measured)
    (case / "preop.obj").write_text("".join(f"v {x} {y}\n" for x, y, _ in liver_mesh.vertices)
                                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in liver_mesh.faces))
    _meta(case, preop="preop.obj")
    assert cli_one_line_error(["check", str(case)]) == \
        f"error: {case / 'preop.obj'}: mesh vertices must be x y z, got shape ({len(liver_mesh.vertices)}, 2)"



def test_control_characters_in_names_stay_on_one_line(case, tmp_path):
    """A view folder named "view\\n0" in case.json: its errors were two lines."""
    (case / "view0").rename(case / "view\n0")
    _meta(case, views=["view\n0", "view1", "view2"])
    line = cli_one_line_error(["check", str(case)])
    assert line.startswith(f"error: {case / 'case.json'}: view 'view\\n0' has a control character"), line
    odd = tmp_path / "a\nb"
    line = cli_one_line_error(["check", str(odd)])
    assert line == f"error: {tmp_path}/a\\nb: case folder missing", line



@pytest.mark.parametrize("key, value", [("fx", 1e40), ("fy", 1e300), ("cx", -1e300)])
def test_intrinsics_past_any_camera_are_refused(case, tmp_path, key, value):
    """fx = fy = 1e40 px passed (a warning-free check) and overflowed the fit's float32 splat
    radius: "radius must be > 0 pixels", a traceback from the default pipeline."""
    cam = json.loads((case / "view0" / "camera.json").read_text())
    (case / "view0" / "camera.json").write_text(json.dumps({**cam, key: value}))
    line = cli_one_line_error(["check", str(case)])
    assert line.startswith(f"error: {case / 'view0' / 'camera.json'}: '{key}' is {value:g} px, beyond"), line



def test_a_field_of_view_no_laparoscope_has_is_warned_when_narrow(case):
    cam = json.loads((case / "view0" / "camera.json").read_text())
    (case / "view0" / "camera.json").write_text(json.dumps({**cam, "fx": 1e5, "fy": 1e5}))
    r = CliRunner().invoke(app, ["check", str(case)])
    assert r.exit_code == 0 and "view0/camera.json: a field of view of 0.55 degrees" in r.stderr, r.output



def test_prepare_refuses_a_mesh_no_liver_can_be(tmp_path, liver_mesh):
    """A liver 1000 x too large or in centimetres: check and register refuse such a preop, but
    prepare filled the cache for it, exit 0."""
    for k, problem in ((1000.0, "the mesh is 2.148e+05 mm across, not a liver's size (plausible: 30-1000 mm)"),
                       (0.1, "the mesh is 21.48 mm across, not a liver's size (plausible: 30-1000 mm); the file "
                             "looks like centimetres")):
        p = tmp_path / f"x{k:g}.ply"
        _ply(p, liver_mesh.vertices * k, liver_mesh.faces)
        line = cli_one_line_error(["prepare", str(p), "--cache", str(tmp_path / "c")])
        assert line.startswith(f"error: {p}: {problem}"), line
    assert not (tmp_path / "c").exists()



def test_synth_names_its_own_option_for_a_mesh_in_metres(tmp_path, liver_mesh):
    _ply(tmp_path / "m.ply", liver_mesh.vertices * 1e-3, liver_mesh.faces)
    line = cli_one_line_error(["synth", str(tmp_path / "o"), "--mesh", str(tmp_path / "m.ply")])
    assert "looks like metres" in line and "--mesh-scale 1000" in line and "convert-units" not in line, line



@pytest.mark.parametrize("value, unit", [([1e308, 1e308, 0.0], [0.5 ** 0.5, 0.5 ** 0.5, 0.0]),
                                         ([1e-300, 0.0, 0.0], [1.0, 0.0, 0.0]), ([0.0, 0.0, 0.0], None)])
def test_a_posterior_direction_of_any_length(case, value, unit):
    """[1e308, 1e308, 0] overflowed its norm to inf and was read as (0, 0, 0), silently; a
    direction of length 1e-300 (any length > 0, docs/case-format.md) was refused as zero."""
    from v2r.io.case import load_case

    _meta(case, preop_frame={"posterior": value})
    if unit is None:
        assert "finite, non-zero direction" in cli_one_line_error(["check", str(case)])
    else:
        np.testing.assert_allclose(load_case(case).posterior, unit, atol=1e-12)



@pytest.mark.parametrize("units", [["mm"], None, "km"])
def test_units_convert_units_cannot_read_are_not_offered_to_it(case, units):
    """units null or ["mm"] said "convert with `v2r convert-units ... --from None`"."""
    _meta(case, units=units)
    line = cli_one_line_error(["check", str(case)])
    assert line.startswith(f"error: {case / 'case.json'}: units {units!r} are not one of mm, cm, m"), line
    assert "--from" not in line, line



def test_points_behind_the_camera_are_warned(case):
    """A cloud with some points at z <= 0 (fewer than half, which is refused) loaded without a
    word; no camera sees them."""
    p = np.asarray(trimesh.load(str(case / "view0" / "points.ply")).vertices)
    p[:100, 2] *= -1
    trimesh.PointCloud(p).export(str(case / "view0" / "points.ply"))
    r = CliRunner().invoke(app, ["check", str(case)])
    assert r.exit_code == 0, r.output
    assert f"warning: {case / 'view0' / 'points.ply'}: 100 of 8000 points (1.2%) are behind the camera" in r.stderr, \
        r.stderr


@pytest.mark.parametrize("change, problem", [({"scale": 1e308}, "scale 1e+308 and translation"),
                                             ({"translation": [1e308, 0, 0]}, "translation 1e+308 mm are no pose")])
def test_a_ground_truth_pose_no_synth_writes_is_refused(case, change, problem):
    """gt/transform.json with a scale of 1e308 (or a translation of 1e308 mm) loaded, and every
    gt metric of register came out inf, null or -1 (scale_error), silently."""
    tj = case / "gt" / "transform.json"
    tj.write_text(json.dumps({**json.loads(tj.read_text()), **change}))
    line = cli_one_line_error(["check", str(case)])
    assert line.startswith(f"error: {tj}: ") and problem in line, line


def test_slicer_markups_of_another_frame_or_shape_are_one_line(warp_result, tmp_path):
    """A coordinateSystem other than LPS or RAS was read as LPS without a word; a markup that is
    no object, or whose controlPoints are no list, was "unreadable (AttributeError: ...)"."""
    for name, markups, problem in (("cs", [{"coordinateSystem": "XYZ", "controlPoints": [{"position": [1, 2, 3]}]}],
                                    "coordinateSystem 'XYZ' is neither LPS nor RAS"),
                                   ("int", [5], "a Slicer markup must be an object with a list of 'controlPoints'"),
                                   ("cp", [{"controlPoints": 5}],
                                    "a Slicer markup must be an object with a list of 'controlPoints'")):
        (tmp_path / f"{name}.json").write_text(json.dumps({"markups": markups}))
        line = cli_one_line_error(["warp", str(warp_result), str(tmp_path / f"{name}.json"),
                                   "--out", str(tmp_path / f"w{name}.json")])
        assert line == f"error: {tmp_path / name}.json: {problem}", line
    assert not any(p.name.startswith("w") for p in tmp_path.iterdir())


def test_an_import_refuses_intrinsics_its_cases_could_not_load(tmp_path, rgbd_capture):
    """fx = fy = 1e40 px in an RGB-D capture's intrinsics.json: import wrote two cases, exit 0,
    that check refuses (and that the default pipeline crashed on)."""
    src = tmp_path / "cap"
    shutil.copytree(rgbd_capture, src)
    intr = json.loads((src / "intrinsics.json").read_text())
    (src / "intrinsics.json").write_text(json.dumps({**intr, "fx": "1e40", "fy": "1e40"}))
    line = cli_one_line_error(["import", "rgbd", str(src), str(tmp_path / "r"), "--mesh", str(LIVER), "--views", "1"])
    assert line.startswith(f"error: {src / 'intrinsics.json'}: 'fx' is 1e+40 px, beyond 1e+07 px"), line
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("name", ["view0/depth.npy", "view0/image.png", "view0/points.ply", "view0/mask.png",
                                  "view0/ignore.png", "preop.ply"])
def test_a_fifo_in_a_case_is_one_line_not_a_hang(case, name):
    """A FIFO as depth.npy or image.png blocked v2r check forever (their first read waits for a
    writer); as points.ply, mask.png or preop.ply it was called "missing"."""
    import os
    import signal

    (case / name).unlink(missing_ok=True)
    os.mkfifo(case / name)
    signal.alarm(60)  # a blocking read would hang the suite instead of failing it
    try:
        line = cli_one_line_error(["check", str(case)])
    finally:
        signal.alarm(0)
    assert line == f"error: {case / name}: is a device, FIFO or socket, not a regular file", line


def test_synth_refuses_a_camera_no_case_may_have(tmp_path):
    """--width 8192 --height 8192, each in its range: 67 million pixels, which check refuses in
    the case synth would write, and whose rendering peaks near 480 bytes a pixel (~25 GB here:
    the OOM killer's SIGKILL before anything was written)."""
    line = cli_one_line_error(["synth", str(tmp_path / "o"), "--mesh", str(LIVER), "--width", "8192",
                               "--height", "8192"])
    assert line.startswith("error: --width, --height: 8192 x 8192 px is 67,108,864 pixels, more than"), line
    assert not (tmp_path / "o").exists()
