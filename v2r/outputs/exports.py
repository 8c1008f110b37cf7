"""Files for the field's tools: the rigid part as text and as an ITK transform (3D Slicer),
the warped surface as VTK PolyData (ParaView, Slicer). Lengths in mm.

Frames. ``preop``: the frame of the case's ``preop.ply``. ``world``: view0's camera frame
(OpenCV axes: x right, y down, z forward), where ``warped.ply`` lies. Neither is a patient
(LPS/RAS) frame; the files below keep the coordinates as they are.

ITK / 3D Slicer (``transform.tfm``). ITK stores a transform in the *resampling* convention:
it maps points of the *fixed* space to the *moving* space (the direction in which a moving
image is resampled onto a fixed grid). Here fixed = world and moving = preop, so the file
holds world -> preop, the inverse of the registration's preop -> world. ITK files are in
LPS; 3D Slicer reads mesh files without a coordinate header (our PLY/VTP/VTU) as LPS too,
and converts both to its RAS scene, so in Slicer: load ``preop.ply`` and
``transform.tfm``, put the model under the transform, and it lands at the registration's
pose (``warped.vtp`` without the deformation Δ); ``warped.vtp`` loads where it belongs as is.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.transform import Similarity

ITK_CLASS = "AffineTransform_double_3_3"


def write_transform_txt(path: str | Path, transform: Similarity) -> None:
    """``transform.txt``: the 4 × 4 homogeneous preop -> world matrix (mm) and its inverse,
    each as 4 rows of 4 numbers, with ``#`` comments (``numpy.loadtxt`` reads the 8 rows)."""
    m = transform.matrix()
    inv = np.linalg.inv(m)  # exact, also for a rotation orthonormal only to float32 round-off
    lines = ["# v2r registration: x_world = M @ [x_preop, 1], millimetres (world = view0's camera frame,",
             "# OpenCV axes x right, y down, z forward). M = [s R | t], the similarity of result.json's",
             "# 'transform' (the deformation Δ is not in it: see deformation.npz).",
             "# rows 1-4: M (preop -> world)"]
    lines += [" ".join(f"{x:.17g}" for x in row) for row in m]
    lines += ["# rows 5-8: inverse of M (world -> preop)"]
    lines += [" ".join(f"{x:.17g}" for x in row) for row in inv]
    Path(path).write_text("\n".join(lines) + "\n")


def read_transform_txt(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(M, M⁻¹), each (4, 4), from :func:`write_transform_txt`'s file."""
    rows = np.loadtxt(path)
    return rows[:4], rows[4:8]


def write_itk_transform(path: str | Path, transform: Similarity) -> None:
    """``transform.tfm``: ITK's text transform file of world -> preop (fixed -> moving).

    ITK's documented ``#Insight Transform File V1.0`` layout: the class
    ``AffineTransform_double_3_3``, Parameters = the 9 matrix entries row by row and the 3
    translations, FixedParameters = the centre (0, 0, 0). Written as text rather than through
    SimpleITK, whose import was 0.23 s of every registration; the tests read it back with
    SimpleITK and compare it with SimpleITK's own writer.
    """
    inv = np.linalg.inv(transform.matrix())
    a, t = inv[:3, :3], inv[:3, 3]
    params = " ".join(f"{x:.17g}" for x in list(a.ravel()) + list(t))
    Path(path).write_text("#Insight Transform File V1.0\n#Transform 0\n"
                          f"Transform: {ITK_CLASS}\nParameters: {params}\nFixedParameters: 0 0 0\n")


def write_vtp(path: str | Path, vertices: np.ndarray, faces: np.ndarray, point_data: dict | None = None) -> None:
    """A triangle surface as VTK XML PolyData (``.vtp``, inline base64 binary, little-endian,
    uncompressed), for ParaView and 3D Slicer.

    vertices: (V, 3) mm; faces: (F, 3); point_data: name -> (V,) or (V, k) float arrays.
    meshio, which writes ``deformation.vtu``, has no PolyData writer, and VTK's own Python
    wheel is ~140 MB, so this short writer follows VTK's XML file format; the tests read
    its files with VTK's ``vtkXMLPolyDataReader``. Binary keeps every bit of the float64
    coordinates and is written ~10x faster than formatting each number as text.
    """
    import base64

    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)

    def array(name, data, kind="Float64", comps=None):
        comp = f' NumberOfComponents="{comps}"' if comps else ""
        raw = np.ascontiguousarray(data, dtype="<f8" if kind == "Float64" else "<i8").tobytes()
        # VTK's binary layout: the byte count (UInt64, header_type) and the data, each base64
        payload = (base64.b64encode(np.uint64(len(raw)).astype("<u8").tobytes()) + base64.b64encode(raw)).decode()
        return f'<DataArray type="{kind}" Name="{name}"{comp} format="binary">{payload}</DataArray>'

    pd = ""
    for name, data in (point_data or {}).items():
        d = np.asarray(data, dtype=np.float64).reshape(len(v), -1)
        pd += array(name, d, comps=d.shape[1])
    text = ('<?xml version="1.0"?>\n<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" '
            'header_type="UInt64">\n<PolyData>\n'
            f'<Piece NumberOfPoints="{len(v)}" NumberOfVerts="0" NumberOfLines="0" NumberOfStrips="0" '
            f'NumberOfPolys="{len(f)}">\n'
            f'<PointData>{pd}</PointData>\n<Points>{array("Points", v, comps=3)}</Points>\n'
            f'<Polys>{array("connectivity", f, "Int64")}{array("offsets", 3 * np.arange(1, len(f) + 1), "Int64")}'
            '</Polys>\n</Piece>\n</PolyData>\n</VTKFile>\n')
    Path(path).write_text(text)
