"""``v2r warp``: geometry given in the preop frame mapped into the registered (world) frame.

Every point goes through the registration's :class:`v2r.nonrigid.deformation.VolumeDeformation`
(``deformation.npz`` of the result folder): ``x_world = s R (x + Δ(x)) + t``, Δ evaluated
inside the liver volume. The output keeps the input's format, everything else in it (faces,
labels, colours, other fields) unchanged; coordinates in mm in and out.

Formats, by suffix:

- meshes and clouds ``.ply .obj .stl .off`` (trimesh), ``.vtk .vtu`` (meshio), ``.vtp``
  (VTK's XML reader and writer; ``pip install 'v2r[vtk]'``);
- ``.xyz``: whitespace-separated rows ``x y z [more columns]``;
- ``.csv``: landmarks, rows ``x,y,z[,label,...]`` with an optional header row;
- ``.json``: a 3D Slicer markups file (``markups[].controlPoints[].position``, LPS or RAS
  as its ``coordinateSystem`` says, kept), or ``{"points": [...]}`` / a list whose items
  are ``[x, y, z]``, ``{"position": [x, y, z], ...}`` or ``{"x": .., "y": .., "z": .., ...}``.

Each warped point also gets the result's distance to data and uncertainty
(:mod:`v2r.geometry.confidence`, carried from the volume mesh's nodes by the rule of Δ) when its
``deformation.npz`` has them: as point data in the formats that hold per-point values
(``.ply`` vertex properties, ``.vtk`` / ``.vtu`` / ``.vtp`` point data) and, for every format,
in :class:`WarpResult` (``v2r warp`` prints the largest).
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from ..errors import InputError, first_line, missing, missing_folder
from ..io.outdir import check_file_location, hold, sibling_prefix

TRIMESH = (".ply", ".obj", ".stl", ".off")
MESHIO = (".vtk", ".vtu")
SUFFIXES = TRIMESH + MESHIO + (".vtp", ".xyz", ".csv", ".json")
# Slicer's RAS scene differs from LPS (what the preop file coordinates are read as) in the
# signs of x and y.
LPS_FROM_RAS = np.array([-1.0, -1.0, 1.0])
# A million points warp in 10-20 s and under 1 GB (.xyz, .csv); reading ten million rows of .csv
# took 3.7 GB, so 50 million would not fit a workstation. Text files are counted before they are
# read; others are refused once read, before the warp.
MAX_POINTS = 10_000_000
TEXT_ROWS = (".xyz", ".csv")


class Geometry(NamedTuple):
    """points: (N, 3) float64 mm, as read; save(points (N, 3), path, point_data): the same
    file with these coordinates instead, and point_data (name -> (N,) values, or None) added
    where the format holds per-point values (ignored elsewhere)."""

    points: np.ndarray
    save: Callable[[np.ndarray, Path, dict | None], None]


class WarpResult(NamedTuple):
    """out: the file written; n_points; warning: points outside the preop volume, or None;
    confidence: the points' :class:`v2r.geometry.confidence.Confidence`, or None for a result written
    without the maps."""

    out: Path
    n_points: int
    warning: str | None
    confidence: object = None

    def confidence_line(self) -> str | None:
        """One line: how far from data the input lies at most, and its band; None without maps."""
        c = self.confidence
        if c is None:
            return None
        return (f"distance to data: max {np.max(c.distance_mm):.1f} mm (median {np.median(c.distance_mm):.1f} mm), "
                f"uncertainty up to {np.max(c.uncertainty_mm):.1f} mm over these {self.n_points} points")


def default_out(result_dir: Path, input_path: Path) -> Path:
    return Path(result_dir) / f"{Path(input_path).stem}_warped{Path(input_path).suffix.lower()}"


def warp_file(result_dir: str | Path, input_path: str | Path, out: str | Path | None = None,
              overwrite: bool = False) -> WarpResult:
    """Warp ``input_path`` (preop frame, mm) with the registration in ``result_dir``; write
    ``out`` (default ``RESULT_DIR/<stem>_warped<suffix>``) in the same format, atomically."""
    from ..nonrigid.deformation import VolumeDeformation

    result_dir, input_path = Path(result_dir), Path(input_path)
    out = default_out(result_dir, input_path) if out is None else Path(out)
    suffix = input_path.suffix.lower()
    if suffix not in SUFFIXES:
        raise InputError(input_path, f"unknown format {suffix or '(no suffix)'!r}; v2r warp reads "
                                     f"{', '.join(SUFFIXES)}")
    if out.suffix.lower() != suffix:
        raise InputError(out, f"the output keeps the input's format: use a {suffix} name")
    if not result_dir.is_dir():
        raise missing_folder(result_dir, "result folder")
    if not input_path.is_file():
        raise missing(input_path)
    if out.resolve() == input_path.resolve():
        raise InputError(out, "would replace the input; choose another --out")
    if out.is_dir():
        raise InputError(out, "is a folder; --out takes a file name")
    if out.exists() and not overwrite:
        raise InputError(out, "already exists (pass --overwrite to replace it)")
    check_file_location(out)  # /proc, /sys, a read-only folder: before any work
    deformation = VolumeDeformation.load(result_dir / "deformation.npz")
    geom = read_geometry(input_path)
    check_units(input_path, geom.points, deformation.nodes)
    warped = deformation.warp(geom.points)
    with hold(out):  # one writer at a time; the file appears complete or not at all
        tmp = out.parent / f"{sibling_prefix(out, 'tmp')}{os.getpid()}{suffix}"
        try:
            geom.save(warped.points, tmp, None if warped.confidence is None else warped.confidence.arrays())
            os.replace(tmp, out)
        except OSError as e:
            raise InputError(out, f"could not write ({e.strerror or e}); nothing was written") from None
        finally:
            tmp.unlink(missing_ok=True)
    return WarpResult(out, len(geom.points), warped.warning(), warped.confidence)


def check_units(path: Path, points: np.ndarray, liver: np.ndarray) -> None:
    """InputError when ``points`` (the input, read as mm) are not the size of something in
    or around the ``liver`` (the preop volume's nodes, mm): a tumour in metres would be
    warped as a blob of hundredths of a millimetre. A single point has no size to judge."""
    from ..io.units import STRUCTURE_MIN_MM, check_size

    size = float(np.linalg.norm(np.ptp(points, axis=0)))
    if size == 0.0:
        return
    liver_mm = float(np.linalg.norm(np.ptp(liver, axis=0)))
    check_size(path, size, "mm", (STRUCTURE_MIN_MM, 2.0 * liver_mm), "extent",
               "v2r warp reads the preop frame in mm: convert the file first (x1000 for metres, x10 for cm)")


def read_geometry(path: Path) -> Geometry:
    """The points of a file and how to write it back with other coordinates (module doc)."""
    suffix = path.suffix.lower()
    if suffix in TEXT_ROWS:
        _check_rows(path, header=suffix == ".csv")
    try:
        reader = {".vtp": _vtp, ".xyz": _xyz, ".csv": _csv, ".json": _json}.get(suffix)
        geom = reader(path) if reader else (_meshio(path) if suffix in MESHIO else _trimesh(path))
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 - each reader raises its own kinds on a corrupt file
        raise InputError(path, f"unreadable ({first_line(e, typed=True)})") from None
    pts = np.asarray(geom.points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise InputError(path, "holds no points")
    if len(pts) > MAX_POINTS:
        raise InputError(path, f"holds {len(pts)} points, more than v2r warp takes at once ({MAX_POINTS}); "
                               "split the file")
    if not np.isfinite(pts).all():
        raise InputError(path, f"{int((~np.isfinite(pts).all(1)).sum())} point(s) with NaN or inf coordinates")
    return Geometry(pts, geom.save)


def _check_rows(path: Path, header: bool) -> None:
    """InputError when a text file (a point a line, after a ``header`` row) has more lines than
    :data:`MAX_POINTS` allows, counted a chunk at a time, before it is read whole."""
    limit = MAX_POINTS + header
    lines, last = 0, b"\n"
    try:
        with open(path, "rb") as f:
            while chunk := f.read(1 << 20):
                lines += chunk.count(b"\n")
                last = chunk[-1:]
                if lines > limit + 1:  # no need to read on
                    break
    except OSError:
        return  # the reader says what is wrong with it
    lines += last != b"\n"  # a last line without its newline
    if lines > limit:
        raise InputError(path, f"has more than {MAX_POINTS} rows, more points than v2r warp takes at once; "
                               "split the file")


def _trimesh(path: Path) -> Geometry:
    import trimesh

    g = trimesh.load(str(path), process=False)
    if isinstance(g, trimesh.Scene) and not g.geometry:  # what trimesh makes of a file it finds nothing in
        raise InputError(path, f"holds no mesh or points: not a {path.suffix.lower()} file?")
    if isinstance(g, trimesh.Scene):
        raise InputError(path, "holds a scene of several meshes; warp one mesh per file")

    def save(points, out, point_data=None):
        g.vertices = points
        if path.suffix.lower() == ".ply" and point_data:  # the other trimesh formats hold no per-point values
            # a PointCloud has no vertex_attributes of its own, but trimesh's PLY writer reads them
            attributes = getattr(g, "vertex_attributes", None)
            g.vertex_attributes = {**(attributes or {}),
                                   **{k: np.asarray(v, dtype=np.float32) for k, v in point_data.items()}}
        g.export(str(out), file_type=path.suffix.lower().lstrip("."))
    return Geometry(np.asarray(g.vertices), save)


def _meshio(path: Path) -> Geometry:
    import meshio

    # meshio.read prints its own lines and ends the process (sys.exit) on a file it cannot
    # parse; the format's own reader raises instead
    reader = {".vtk": meshio.vtk, ".vtu": meshio.vtu}[path.suffix.lower()]
    m = reader.read(str(path))

    def save(points, out, point_data=None):
        m.points = np.asarray(points, dtype=np.float64)
        m.point_data.update(point_data or {})
        meshio.write(str(out), m, file_format=path.suffix.lower().lstrip("."))
    return Geometry(np.asarray(m.points)[:, :3], save)


def _vtp(path: Path) -> Geometry:
    try:
        from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
        from vtkmodules.vtkCommonCore import vtkPoints
        from vtkmodules.vtkIOXML import vtkXMLPolyDataReader, vtkXMLPolyDataWriter
    except ImportError:
        raise InputError(path, "reading .vtp needs VTK: pip install 'v2r[vtk]'") from None
    quiet_vtk()
    r = vtkXMLPolyDataReader()
    r.SetFileName(str(path))
    r.Update()
    poly = r.GetOutput()
    if poly is None or poly.GetPoints() is None:
        raise InputError(path, "not a VTK PolyData file, or it has no points")

    def save(points, out, point_data=None):
        p = vtkPoints()
        p.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
        poly.SetPoints(p)
        for name, values in (point_data or {}).items():
            arr = numpy_to_vtk(np.ascontiguousarray(values, dtype=np.float64), deep=True)
            arr.SetName(name)
            poly.GetPointData().AddArray(arr)
        w = vtkXMLPolyDataWriter()
        w.SetFileName(str(out))
        w.SetInputData(poly)
        if not w.Write():
            raise InputError(out, "VTK could not write the file")
    return Geometry(vtk_to_numpy(poly.GetPoints().GetData()), save)


def quiet_vtk() -> None:
    """VTK prints its own coloured log lines for a file it cannot parse; v2r's one error
    line says it instead."""
    from vtkmodules.vtkCommonCore import vtkLogger, vtkObject

    vtkObject.GlobalWarningDisplayOff()
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)


def _xyz(path: Path) -> Geometry:
    rows = np.atleast_2d(np.loadtxt(path, ndmin=2))
    if rows.shape[1] < 3:
        raise InputError(path, f"rows need x y z, got {rows.shape[1]} column(s)")

    def save(points, out, point_data=None):
        np.savetxt(out, np.concatenate([points, rows[:, 3:]], 1), fmt="%.6f")
    return Geometry(rows[:, :3], save)


def _csv(path: Path) -> Geometry:
    rows = [r for r in csv.reader(io.StringIO(path.read_text())) if r and any(c.strip() for c in r)]
    header = None
    if rows and not _is_number(rows[0][0]):
        header, rows = rows[0], rows[1:]
    pts = []
    for i, r in enumerate(rows):
        if len(r) < 3 or not all(_is_number(c) for c in r[:3]):
            raise InputError(path, f"row {i + 1 + (header is not None)}: expected x,y,z[,label] in mm, got {r!r}")
        pts.append([float(c) for c in r[:3]])

    def save(points, out, point_data=None):
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        if header is not None:
            w.writerow(header)
        for p, r in zip(points, rows):
            w.writerow([f"{x:.6f}" for x in p] + r[3:])
        Path(out).write_text(buf.getvalue())
    return Geometry(np.array(pts).reshape(-1, 3), save)


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _json(path: Path) -> Geometry:
    doc = json.loads(path.read_text())
    slots = []  # (get, set) per point, in order; set receives file coordinates

    def item(container, key, flip):
        x = container[key]
        if isinstance(x, list) and len(x) == 3:
            slots.append((lambda: x, lambda p: container.__setitem__(key, p), flip))
        elif isinstance(x, dict) and isinstance(x.get("position"), list):
            slots.append((lambda: x["position"], lambda p: x.__setitem__("position", p), flip))
        elif isinstance(x, dict) and all(k in x for k in "xyz"):
            slots.append((lambda: [x["x"], x["y"], x["z"]],
                          lambda p: x.update(dict(zip("xyz", p))), flip))
        else:
            raise InputError(path, f"a point must be [x, y, z], {{'position': [...]}} or {{'x', 'y', 'z'}}, got {x!r}")

    if isinstance(doc, dict) and isinstance(doc.get("markups"), list):  # 3D Slicer markups
        for mk in doc["markups"]:
            if not isinstance(mk, dict) or not isinstance(mk.get("controlPoints") or [], list):
                raise InputError(path, "a Slicer markup must be an object with a list of 'controlPoints'")
            system = str(mk.get("coordinateSystem", "LPS")).upper()
            if system not in ("LPS", "RAS"):  # read as LPS, any other would land mirrored without a word
                raise InputError(path, f"coordinateSystem {mk['coordinateSystem']!r} is neither LPS nor RAS")
            ras = system == "RAS"
            cps = mk.get("controlPoints") or []
            for j in range(len(cps)):
                item(cps, j, ras)
    else:
        points = doc.get("points") if isinstance(doc, dict) else doc
        if not isinstance(points, list):
            raise InputError(path, "expected a Slicer markups file, {'points': [...]} or a list of points")
        for j in range(len(points)):
            item(points, j, False)
    pts = np.array([[float(c) for c in get()] for get, _, _ in slots]).reshape(-1, 3)
    flips = np.array([f for _, _, f in slots], bool)
    # Slicer's RAS markups are the preop file's coordinates with x and y negated.
    pts[flips] *= LPS_FROM_RAS

    def save(points, out, point_data=None):
        for (_, put, flip), p in zip(slots, points):
            put([float(c) for c in (p * LPS_FROM_RAS if flip else p)])
        Path(out).write_text(json.dumps(doc, indent=2) + "\n")
    return Geometry(pts, save)
