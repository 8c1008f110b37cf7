"""v2r warp and the files for 3D Slicer / ParaView, on a tiny TTO registration of the small case."""

import json

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from v2r.cli.app import app
from v2r.nonrigid.deformation import VolumeDeformation
from v2r.geometry.transform import Similarity

from conftest import cli_one_line_error


def _warp(*args):
    res = CliRunner().invoke(app, ["warp", *map(str, args)])
    assert res.exit_code == 0, res.output
    return res


def _interior(result_dir, n=20):
    vd = VolumeDeformation.load(result_dir / "deformation.npz")
    return vd, vd.nodes[vd.n_surface:][:: max(1, (len(vd.nodes) - vd.n_surface) // n)][:n]


def test_warping_preop_reproduces_warped_ply(tto_result_dir, small_case_dir, tmp_path):
    out = tmp_path / "w.ply"
    res = _warp(tto_result_dir, small_case_dir / "preop.ply", "--out", out)
    assert "warning" not in res.output and "world frame, mm" in res.output
    got = trimesh.load(out, process=False)
    ref = trimesh.load(tto_result_dir / "warped.ply", process=False)
    np.testing.assert_array_equal(got.faces, ref.faces)
    assert np.abs(got.vertices - ref.vertices).max() < 0.01
    r = json.loads((tto_result_dir / "result.json").read_text())
    assert r["deformation"]["max_displacement_mm"] > 0.05  # a real deformation, not the rigid pose
    assert r["deformation"]["surface_gap_to_warped_mm"] < 0.01


def test_landmarks_csv_inside_and_outside(tto_result_dir, small_case_dir, tmp_path):
    vd, inner = _interior(tto_result_dir, 5)
    from v2r.geometry.mesh import outward_vertex_normals

    v = np.asarray(trimesh.load(small_case_dir / "preop.ply", process=False).vertices)
    n = outward_vertex_normals(v, vd.faces)
    outside = v[:2] + 8.0 * n[:2]
    rows = ["x,y,z,label"] + [f"{p[0]},{p[1]},{p[2]},inner{i}" for i, p in enumerate(inner)] \
        + [f"{p[0]},{p[1]},{p[2]},outer{i}" for i, p in enumerate(outside)]
    (tmp_path / "lm.csv").write_text("\n".join(rows) + "\n")
    res = _warp(tto_result_dir, tmp_path / "lm.csv")
    assert "warning: 2 of 7 points lie outside the preop volume" in res.output
    out = tto_result_dir / "lm_warped.csv"
    try:
        lines = out.read_text().splitlines()
    finally:
        out.unlink()
    assert lines[0] == "x,y,z,label" and lines[1].endswith(",inner0") and lines[-1].endswith(",outer1")
    got = np.array([[float(c) for c in ln.split(",")[:3]] for ln in lines[1:]])
    # Inside: the nodes' own Δ (the fit's field evaluated there when the result was written).
    np.testing.assert_allclose(got[:5], vd.transform.apply(inner + vd.displacement[vd.n_surface:][
        :: max(1, (len(vd.nodes) - vd.n_surface) // 5)][:5]), atol=1e-5)
    assert np.linalg.norm(got[:5] - vd.transform.apply(inner), axis=1).max() > 0.01  # deformed, not just posed


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".off", ".vtk", ".vtu", ".vtp", ".xyz"])
def test_mesh_and_cloud_formats_keep_their_format(tto_result_dir, small_case_dir, tmp_path, suffix):
    import meshio

    preop = trimesh.load(small_case_dir / "preop.ply", process=False)
    src = tmp_path / f"liver{suffix}"
    if suffix in (".obj", ".stl", ".off"):
        preop.export(src)
    elif suffix == ".xyz":
        np.savetxt(src, np.c_[preop.vertices, np.arange(len(preop.vertices))])
    elif suffix == ".vtp":
        from v2r.outputs.exports import write_vtp

        write_vtp(src, preop.vertices, preop.faces, {"label": np.arange(len(preop.vertices), dtype=float)})
    else:
        meshio.write(src, meshio.Mesh(preop.vertices, [("triangle", preop.faces)]))
    out = tmp_path / f"out{suffix}"
    _warp(tto_result_dir, src, "--out", out)
    from v2r.outputs.warp import read_geometry

    before, after = read_geometry(src).points, read_geometry(out).points
    vd = VolumeDeformation.load(tto_result_dir / "deformation.npz")
    np.testing.assert_allclose(after, vd.apply(before), atol=1e-4 if suffix in (".stl", ".xyz") else 1e-6)
    if suffix == ".xyz":
        np.testing.assert_array_equal(np.loadtxt(out)[:, 3], np.arange(len(preop.vertices)))


def test_point_cloud_ply_and_json(tto_result_dir, tmp_path):
    vd, inner = _interior(tto_result_dir, 4)
    trimesh.PointCloud(inner).export(tmp_path / "c.ply")
    _warp(tto_result_dir, tmp_path / "c.ply", "--out", tmp_path / "cw.ply")
    np.testing.assert_allclose(trimesh.load(tmp_path / "cw.ply").vertices, vd.apply(inner), atol=1e-4)
    raw = trimesh.load(tmp_path / "cw.ply").metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_allclose(raw["distance_to_data_mm"], vd.warp(inner).confidence.distance_mm, atol=1e-4)
    # A 3D Slicer markups file in RAS: coordinates negated in x and y against the preop file.
    ras = inner * [-1, -1, 1]
    doc = {"markups": [{"type": "Fiducial", "coordinateSystem": "RAS",
                        "controlPoints": [{"label": f"T{i}", "position": p.tolist()} for i, p in enumerate(ras)]}]}
    (tmp_path / "m.mrk.json").write_text(json.dumps(doc))
    _warp(tto_result_dir, tmp_path / "m.mrk.json", "--out", tmp_path / "mw.json")
    back = json.loads((tmp_path / "mw.json").read_text())["markups"][0]
    assert back["coordinateSystem"] == "RAS" and back["controlPoints"][1]["label"] == "T1"
    got = np.array([cp["position"] for cp in back["controlPoints"]]) * [-1, -1, 1]
    np.testing.assert_allclose(got, vd.apply(inner), atol=1e-6)
    (tmp_path / "p.json").write_text(json.dumps({"points": [{"x": 1.0 * inner[0, 0], "y": inner[0, 1],
                                                             "z": inner[0, 2], "name": "a"}, inner[1].tolist()]}))
    _warp(tto_result_dir, tmp_path / "p.json", "--out", tmp_path / "pw.json")
    pw = json.loads((tmp_path / "pw.json").read_text())["points"]
    assert pw[0]["name"] == "a"
    np.testing.assert_allclose([[pw[0]["x"], pw[0]["y"], pw[0]["z"]], pw[1]], vd.apply(inner[:2]), atol=1e-6)


def test_warp_bad_input_is_one_line(tto_result_dir, small_case_dir, tmp_path):
    (tmp_path / "a.dxf").write_text("x")
    assert "unknown format" in cli_one_line_error(["warp", str(tto_result_dir), str(tmp_path / "a.dxf")])
    assert "deformation.npz" in cli_one_line_error(["warp", str(small_case_dir), str(small_case_dir / "preop.ply"),
                                                    "--out", str(tmp_path / "x.ply")])
    (tmp_path / "bad.csv").write_text("x,y,z\n1,2\n")
    assert "row 2" in cli_one_line_error(["warp", str(tto_result_dir), str(tmp_path / "bad.csv"),
                                          "--out", str(tmp_path / "o.csv")])
    (tmp_path / "taken.ply").write_text("keep")
    assert "--overwrite" in cli_one_line_error(["warp", str(tto_result_dir), str(small_case_dir / "preop.ply"),
                                                "--out", str(tmp_path / "taken.ply")])
    assert (tmp_path / "taken.ply").read_text() == "keep"
    assert "keeps the input's format" in cli_one_line_error(["warp", str(tto_result_dir),
                                                             str(small_case_dir / "preop.ply"), "--out",
                                                             str(tmp_path / "o.obj")])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# ---------------------------------------------------------------- files for Slicer and ParaView

def test_result_json_names_every_file(tto_result_dir):
    r = json.loads((tto_result_dir / "result.json").read_text())
    on_disk = {p.name for p in tto_result_dir.iterdir()}
    assert set(r["files"]) == on_disk
    assert {"deformation.npz", "deformation.vtu", "warped.vtp", "transform.txt", "transform.tfm",
            "report.html", "loss.png"} <= on_disk
    assert r["deformation"]["file"] == "deformation.npz" and "P1" in r["deformation"]["convention"]
    assert "fixed" in r["transform_files"]["transform.tfm"] and "LPS" in r["transform_files"]["transform.tfm"]


def test_transform_txt_and_itk_files_read_back(tto_result_dir):
    import SimpleITK as sitk

    from v2r.outputs.exports import read_transform_txt

    r = json.loads((tto_result_dir / "result.json").read_text())
    tf = Similarity.from_json(r["transform"])
    m, inv = read_transform_txt(tto_result_dir / "transform.txt")
    np.testing.assert_allclose(m, tf.matrix(), atol=1e-12)
    np.testing.assert_allclose(m @ inv, np.eye(4), atol=1e-9)
    itk = sitk.ReadTransform(str(tto_result_dir / "transform.tfm"))
    p = np.array([12.0, -30.0, 45.0])
    # ITK's direction: fixed (world) -> moving (preop).
    np.testing.assert_allclose(itk.TransformPoint(tf.apply(p[None])[0].tolist()), p, atol=1e-9)


def test_itk_text_matches_simpleitk_writer(tmp_path):
    import SimpleITK as sitk

    from v2r.outputs.exports import write_itk_transform

    tf = Similarity(0.97, np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0] * [1, 1, 1], [5, 6, 7])
    if np.linalg.det(tf.rotation) < 0:
        tf = Similarity(0.97, -tf.rotation, tf.translation)
    write_itk_transform(tmp_path / "hand.tfm", tf)
    inv = np.linalg.inv(tf.matrix())
    tx = sitk.AffineTransform(3)
    tx.SetMatrix(inv[:3, :3].ravel().tolist())
    tx.SetTranslation(inv[:3, 3].tolist())
    tx.SetCenter((0.0, 0.0, 0.0))
    sitk.WriteTransform(tx, str(tmp_path / "lib.tfm"))
    a, b = sitk.ReadTransform(str(tmp_path / "lib.tfm")), sitk.ReadTransform(str(tmp_path / "hand.tfm"))
    assert b.GetName() == a.GetName()
    for p in ([0, 0, 0], [10, -20, 30]):
        np.testing.assert_allclose(a.TransformPoint(p), b.TransformPoint(p), atol=1e-9)


def test_vtu_and_vtp_read_back_with_meshio_and_vtk(tto_result_dir):
    import meshio
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader, vtkXMLUnstructuredGridReader

    vd = VolumeDeformation.load(tto_result_dir / "deformation.npz")
    m = meshio.read(tto_result_dir / "deformation.vtu")
    np.testing.assert_array_equal(m.points, vd.nodes)
    np.testing.assert_array_equal(m.cells_dict["tetra"], vd.tets)
    np.testing.assert_array_equal(m.point_data["displacement_mm"], vd.displacement)
    r = vtkXMLUnstructuredGridReader()
    r.SetFileName(str(tto_result_dir / "deformation.vtu"))
    r.Update()
    grid = r.GetOutput()
    assert grid.GetNumberOfCells() == len(vd.tets) and grid.GetCellType(0) == 10  # VTK_TETRA
    np.testing.assert_allclose(vtk_to_numpy(grid.GetPointData().GetArray("displacement_mm")), vd.displacement)
    p = vtkXMLPolyDataReader()
    p.SetFileName(str(tto_result_dir / "warped.vtp"))
    p.Update()
    poly = p.GetOutput()
    ref = trimesh.load(tto_result_dir / "warped.ply", process=False)
    np.testing.assert_allclose(vtk_to_numpy(poly.GetPoints().GetData()), ref.vertices, atol=1e-6)
    cells = vtk_to_numpy(poly.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    np.testing.assert_array_equal(cells, ref.faces)
    d = vtk_to_numpy(poly.GetPointData().GetArray("displacement_mm"))
    np.testing.assert_allclose(d, vd.displacement[: vd.n_surface], atol=1e-6)


def _forged_result(tto_result_dir, tmp_path, **changes):
    """A copy of the result folder whose deformation.npz has ``changes`` applied."""
    import shutil

    out = tmp_path / "forged"
    shutil.copytree(tto_result_dir, out)
    with np.load(out / "deformation.npz") as z:
        arrays = {k: z[k] for k in z.files}
    for k, f in changes.items():
        arrays[k] = f(arrays[k].astype(np.float64) if k != "format" else arrays[k])
    np.savez(out / "deformation.npz", **arrays)
    return out


def _nan_first(a):
    a = a.copy()
    a.reshape(-1)[0] = np.nan
    return a


@pytest.mark.parametrize("key, change, problem", [
    ("displacement", _nan_first, "displacement holds NaN or inf"),
    ("nodes", _nan_first, "nodes holds NaN or inf"),
    ("scale", lambda a: np.float64(np.nan), "scale nan is outside"),
    ("scale", lambda a: np.float64(-1.0), "scale -1 is outside"),
    ("rotation", lambda a: 2 * np.eye(3), "not a proper rotation"),
    ("translation", lambda a: np.array([1e300, 0, 0]), "translation 1e+300 mm is beyond"),
])
def test_a_forged_deformation_is_refused_in_one_line(tto_result_dir, small_case_dir, tmp_path, key, change, problem):
    forged = _forged_result(tto_result_dir, tmp_path, **{key: change})
    line = cli_one_line_error(["warp", str(forged), str(small_case_dir / "preop.ply"), "--out", str(tmp_path / "w.ply")])
    assert line.startswith(f"error: {forged / 'deformation.npz'}: ") and problem in line, line
    assert not (tmp_path / "w.ply").exists()


def test_a_tumour_in_metres_is_refused(tto_result_dir, small_case_dir, tmp_path):
    preop = trimesh.load(small_case_dir / "preop.ply", process=False)
    tumour = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    tumour.apply_translation(preop.vertices.mean(0))
    tumour.apply_scale(0.001)  # the same tumour in metres
    tumour.export(tmp_path / "tumour.ply")
    line = cli_one_line_error(["warp", str(tto_result_dir), str(tmp_path / "tumour.ply"), "--out",
                               str(tmp_path / "w.ply")])
    assert "looks like metres, but millimetres are expected" in line and "convert" in line, line
    # one landmark has no size: it is warped
    (tmp_path / "one.csv").write_text("x,y,z\n" + ",".join(map(str, preop.vertices[0])) + "\n")
    _warp(tto_result_dir, tmp_path / "one.csv", "--out", tmp_path / "one_w.csv")


@pytest.mark.parametrize("where", ["/proc/v2r-x.ply", "/sys/v2r-x.ply"])
def test_warp_output_on_a_pseudo_file_system_is_one_line(tto_result_dir, small_case_dir, where):
    line = cli_one_line_error(["warp", str(tto_result_dir), str(small_case_dir / "preop.ply"), "--out", where])
    assert line.startswith(f"error: {where}: cannot create a file in "), line


def test_a_garbage_vtp_is_one_line_without_vtk_log(tto_result_dir, tmp_path):
    """VTK's own log goes to the C stderr, which only a real process shows."""
    import os
    import subprocess
    import sys

    from conftest import ROOT

    (tmp_path / "bad.vtp").write_bytes(b"<VTKFile type='PolyData'>garbage" + bytes(range(256)))
    r = subprocess.run([sys.executable, "-m", "v2r", "warp", str(tto_result_dir), str(tmp_path / "bad.vtp"),
                        "--out", str(tmp_path / "w.vtp")], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    lines = [ln for ln in (r.stdout + r.stderr).splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith(f"error: {tmp_path / 'bad.vtp'}: "), lines


# ---------------------------------------------------------------- distance to data through v2r warp

def test_warp_carries_the_distance_to_data(tto_result_dir, small_case_dir, tmp_path):
    import meshio

    vd, inner = _interior(tto_result_dir, 6)
    conf = vd.confidence
    assert conf is not None and conf.distance_mm.shape == (len(vd.nodes),)
    # the preop surface: its vertices are the first nodes, so they get the nodes' own values
    res = _warp(tto_result_dir, small_case_dir / "preop.ply", "--out", tmp_path / "w.ply")
    d_max = conf.distance_mm[: vd.n_surface].max()
    assert f"distance to data: max {d_max:.1f} mm" in res.output
    raw = trimesh.load(tmp_path / "w.ply", process=False).metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_allclose(raw["distance_to_data_mm"], conf.distance_mm[: vd.n_surface], atol=1e-4)
    np.testing.assert_allclose(raw["uncertainty_mm"], conf.uncertainty_mm[: vd.n_surface], atol=1e-4)
    # interior nodes as a .vtu cloud: point data equal to the nodes' values (P1 at a node is the node)
    idx = np.arange(vd.n_surface, len(vd.nodes))[:: max(1, (len(vd.nodes) - vd.n_surface) // 6)][:6]
    meshio.write(tmp_path / "t.vtu", meshio.Mesh(vd.nodes[idx], [("vertex", np.arange(len(idx))[:, None])]))
    _warp(tto_result_dir, tmp_path / "t.vtu", "--out", tmp_path / "tw.vtu")
    m = meshio.read(tmp_path / "tw.vtu")
    np.testing.assert_allclose(m.point_data["distance_to_data_mm"], conf.distance_mm[idx], atol=1e-6)
    # and between nodes: the interpolation of the nodes' values, within their range
    mid = 0.5 * (vd.nodes[vd.tets[:20, 0]] + vd.nodes[vd.tets[:20, 1]])
    w = vd.warp(mid).confidence
    lo = np.minimum(conf.distance_mm[vd.tets[:20, 0]], conf.distance_mm[vd.tets[:20, 1]])
    hi = np.maximum(conf.distance_mm[vd.tets[:20, 0]], conf.distance_mm[vd.tets[:20, 1]])
    assert np.all(w.distance_mm >= lo - 1e-9) and np.all(w.distance_mm <= hi + 1e-9)


def test_vtp_input_gets_the_maps_as_point_data(tto_result_dir, small_case_dir, tmp_path):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    from v2r.outputs.exports import write_vtp

    vd = VolumeDeformation.load(tto_result_dir / "deformation.npz")
    preop = trimesh.load(small_case_dir / "preop.ply", process=False)
    write_vtp(tmp_path / "l.vtp", preop.vertices, preop.faces, {"label": np.arange(len(preop.vertices), dtype=float)})
    _warp(tto_result_dir, tmp_path / "l.vtp", "--out", tmp_path / "lw.vtp")
    r = vtkXMLPolyDataReader()
    r.SetFileName(str(tmp_path / "lw.vtp"))
    r.Update()
    pd = r.GetOutput().GetPointData()
    np.testing.assert_allclose(vtk_to_numpy(pd.GetArray("uncertainty_mm")), vd.confidence.uncertainty_mm[: vd.n_surface],
                               atol=1e-6)
    assert vtk_to_numpy(pd.GetArray("label"))[3] == 3.0  # the input's own data kept


def test_a_deformation_without_the_maps_still_warps(tto_result_dir, small_case_dir, tmp_path):
    import shutil

    from v2r.geometry.confidence import NAMES

    old = tmp_path / "old"
    shutil.copytree(tto_result_dir, old)
    with np.load(old / "deformation.npz") as z:
        arrays = {k: z[k] for k in z.files if k not in NAMES}
    np.savez(old / "deformation.npz", **arrays)  # as the files written before the maps
    res = _warp(old, small_case_dir / "preop.ply", "--out", tmp_path / "w.ply")
    assert "distance to data" not in res.output
    assert VolumeDeformation.load(old / "deformation.npz").confidence is None
    np.testing.assert_array_equal(trimesh.load(tmp_path / "w.ply", process=False).vertices,
                                  trimesh.load(tto_result_dir / "warped.ply", process=False).vertices)
    np.savez(old / "deformation.npz", **arrays, distance_to_data_mm=np.zeros(len(arrays["nodes"])))
    line = cli_one_line_error(["warp", str(old), str(small_case_dir / "preop.ply"), "--out", str(tmp_path / "x.ply")])
    assert "holds distance_to_data_mm without uncertainty_mm" in line, line


def test_the_volume_files_carry_the_maps_for_paraview(tto_result_dir):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader, vtkXMLUnstructuredGridReader

    vd = VolumeDeformation.load(tto_result_dir / "deformation.npz")
    r = vtkXMLUnstructuredGridReader()
    r.SetFileName(str(tto_result_dir / "deformation.vtu"))
    r.Update()
    pd = r.GetOutput().GetPointData()
    np.testing.assert_allclose(vtk_to_numpy(pd.GetArray("distance_to_data_mm")), vd.confidence.distance_mm)
    np.testing.assert_allclose(vtk_to_numpy(pd.GetArray("uncertainty_mm")), vd.confidence.uncertainty_mm)
    p = vtkXMLPolyDataReader()
    p.SetFileName(str(tto_result_dir / "warped.vtp"))
    p.Update()
    d = vtk_to_numpy(p.GetOutput().GetPointData().GetArray("distance_to_data_mm"))
    np.testing.assert_allclose(d, vd.confidence.distance_mm[: vd.n_surface])
    r = json.loads((tto_result_dir / "result.json").read_text())["distance_to_data"]
    assert abs(r["max_mm"] - d.max()) < 1e-9 and 0.0 < r["fraction_within_mm"]["5"] <= r["fraction_within_mm"]["20"]


def test_a_file_of_more_points_than_warp_takes_is_refused_before_it_is_read(tto_result_dir, tmp_path, monkeypatch):
    """50 million rows of .xyz or .csv were read whole (hundreds of bytes a point) before any check."""
    from v2r.outputs import warp

    monkeypatch.setattr(warp, "MAX_POINTS", 20)
    _, inner = _interior(tto_result_dir, 20)
    pts = np.concatenate([inner] * 2)[:21]
    for suffix, sep, header in ((".xyz", " ", ""), (".csv", ",", "x,y,z\n")):
        f = tmp_path / f"big{suffix}"
        f.write_text(header + "".join(sep.join(f"{c:.3f}" for c in p) + "\n" for p in pts))
        monkeypatch.setattr(warp, f"_{suffix[1:]}", lambda path: pytest.fail("read before it was counted"))
        line = cli_one_line_error(["warp", str(tto_result_dir), str(f), "--out", str(tmp_path / f"w{suffix}")])
        assert line == f"error: {f}: has more than 20 rows, more points than v2r warp takes at once; split the file"
    trimesh.PointCloud(pts).export(str(tmp_path / "big.ply"))
    line = cli_one_line_error(["warp", str(tto_result_dir), str(tmp_path / "big.ply"), "--out", str(tmp_path / "w.ply")])
    assert line.endswith("big.ply: holds 21 points, more than v2r warp takes at once (20); split the file"), line
    assert not any(tmp_path.glob("w*"))
    monkeypatch.undo()
    monkeypatch.setattr(warp, "MAX_POINTS", 21)  # as many as it takes, a header and no final newline
    f = tmp_path / "ok.csv"
    f.write_text("x,y,z\n" + "\n".join(",".join(f"{c:.3f}" for c in p) for p in pts))
    _warp(tto_result_dir, f, "--out", tmp_path / "w.csv")
    assert len((tmp_path / "w.csv").read_text().splitlines()) == 22
