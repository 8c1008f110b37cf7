"""Is a well-formed case plausible? Errors where nothing sensible can come out, warnings
where the result is doubtful.

:func:`v2r.io.case.load_case` calls :func:`check_case` on every case it loads, so ``v2r check``
and ``v2r register`` agree; warnings are kept in ``Case.warnings`` (``check`` prints them,
``register`` puts them on stderr and in ``result.json``). Lengths in mm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.transform import POSE_SCALE, POSE_TRANSLATION_MM
from .units import CLOUD_EXTENT_MM, DEPTH_MM, LIVER_EXTENT_MM, UNIT_MM, UNIT_NAME, likely_unit

# Square pixels give fx = fy; a ratio past this is a swapped or mis-scaled calibration.
PIXEL_ASPECT = 2.0
# A laparoscope sees 60-120 degrees across; past this the focal length is in other units.
MAX_FOV_DEG = 170.0
# ... and below this it is no laparoscope (or the intrinsics are of a much larger image).
MIN_FOV_DEG = 5.0
# A liver is a closed surface: its thinnest principal extent is far above 2 % of its largest.
FLAT_RATIO = 0.02
# A surface whose faces add up to less than this fraction of its extent squared has no area.
ZERO_AREA = 1e-9
# Vertices on no face farther than this fraction of the surface's diagonal outside its box.
FAR_UNREFERENCED = 0.1
# A cloud that spans more than this many times the preop's extent is in another unit.
CLOUD_OVER_PREOP = 3.0
# An image smaller than this on a side still registers (the fit renders at its size), but its
# mask tells little of the silhouette: the result leans on the cloud.
MIN_IMAGE_SIDE = 16
# Surface pieces besides the largest that are worth a warning: outside its bounding box (a
# piece inside it is a vessel's or a cyst's inner wall) and above this share of the area.
PIECE_AREA = 0.002
# A second piece above this share of the area makes the preop "several livers".
LARGE_PIECE_AREA = 0.2


def check_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> list[str]:
    """InputError for a mesh no liver can be (out-of-range face indices, fewer than 4
    faces, flat); warnings for vertices on no face far from the surface.

    vertices: (V, 3) mm; faces: (F, 3) int indices.
    """
    faces = np.asarray(faces)
    n = len(vertices)
    if np.ndim(vertices) != 2 or np.shape(vertices)[1] != 3:  # an OBJ of "v x y" lines reads as 2-D
        raise InputError(path, f"mesh vertices must be x y z, got shape {np.shape(vertices)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(path, f"faces must be triangles, got shape {faces.shape}")
    bad = (faces < 0) | (faces >= n)
    if bad.any():
        i = int(np.nonzero(bad.any(1))[0][0])
        raise InputError(path, f"face {i} refers to vertex {int(faces[i][bad[i]][0])}, but the mesh has {n} "
                               f"vertices (indices 0-{n - 1})")
    if len(faces) < 4:
        raise InputError(path, f"mesh has {len(faces)} face(s): a liver surface is a closed triangle mesh")
    # Surface samples are drawn by area: triangles that all repeat a corner (or lie on a line)
    # leave nothing to draw from, however 3-D their vertices are.
    v = np.asarray(vertices, np.float64)
    area = 0.5 * np.linalg.norm(np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]]), axis=1)
    extent = float(np.ptp(v[faces.ravel()], axis=0).max())
    if not area.sum() > ZERO_AREA * extent ** 2:
        raise InputError(path, f"the mesh's {len(faces)} faces have no area (every triangle degenerate: a corner "
                               "repeated, or three on a line): no surface to fit")
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    x = vertices[used]
    sv = np.pad(np.linalg.svd(x - x.mean(0), compute_uv=False), (0, 3))[:3]  # fewer than 3 vertices: 0s
    if not sv[2] >= FLAT_RATIO * sv[0] or sv[0] == 0:
        raise InputError(path, f"mesh is flat (thinnest principal extent {sv[2] / max(sv[0], 1e-300):.1%} of the largest): "
                               "a liver surface is a closed 3-D mesh")
    warnings = []
    if not used.all():
        lo, hi = x.min(0), x.max(0)
        diag = float(np.linalg.norm(hi - lo))
        out = np.maximum(np.maximum(lo - vertices[~used], vertices[~used] - hi), 0.0)
        far = np.linalg.norm(out, axis=1)
        if far.max() > FAR_UNREFERENCED * diag:
            warnings.append(f"{path}: {int((far > FAR_UNREFERENCED * diag).sum())} vertices on no face lie up to "
                            f"{far.max():.0f} mm outside the surface; they widen its bounding box (the voxel "
                            "sizes follow it); remove them")
    warnings += _piece_warnings(path, vertices, faces)
    return warnings


def surface_pieces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The connected pieces of a surface, vertices merged by position first (a triangle soup
    is one piece): (label per face (F,), area per piece (K,) mm², largest first)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    scale = float(np.ptp(v[np.unique(f)], 0).max()) or 1.0
    _, same = np.unique(np.round(v / (1e-7 * scale)), axis=0, return_inverse=True)
    g = same.ravel()[f]
    n = int(g.max()) + 1
    adj = sp.csr_matrix((np.ones(2 * len(g)), (np.concatenate([g[:, 0], g[:, 1]]), np.concatenate([g[:, 1], g[:, 2]]))),
                        shape=(n, n))
    _, label = connected_components(adj, directed=False)
    face_label = label[g[:, 0]]
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    pieces, face_label = np.unique(face_label, return_inverse=True)
    piece_area = np.bincount(face_label, weights=area, minlength=len(pieces))
    order = np.argsort(-piece_area, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[face_label], piece_area[order]


def _piece_warnings(path: Path, vertices: np.ndarray, faces: np.ndarray) -> list[str]:
    """Floating islands and a preop of several large pieces (the volume models keep the
    largest body; the rest moves with the nearest part of it, v2r.geometry.volume)."""
    label, area = surface_pieces(vertices, faces)
    if len(area) < 2:
        return []
    v = np.asarray(vertices, np.float64)
    main = v[np.unique(faces[label == 0])]
    lo, hi = main.min(0), main.max(0)
    out = []
    islands = []
    for k in range(1, len(area)):
        pts = v[np.unique(faces[label == k])]
        if area[k] < PIECE_AREA * area.sum() or ((pts >= lo).all() and (pts <= hi).all()):
            continue  # a speck, or an inner wall inside the liver's box
        gap = float(np.linalg.norm(np.maximum(np.maximum(lo - pts, pts - hi), 0.0), axis=1).max())
        islands.append((k, gap))
    large = [k for k, _ in islands if area[k] >= LARGE_PIECE_AREA * area[0]]
    if large:
        out.append(f"{path}: {1 + len(large)} large separate surface pieces (areas "
                   f"{', '.join(f'{area[k] / 100:.0f}' for k in [0, *large])} cm²): is it one liver? The largest is "
                   "modelled as the liver and the others move with the nearest part of it")
    small = [(k, g) for k, g in islands if k not in large]
    if small:
        out.append(f"{path}: {len(small)} floating piece(s) apart from the liver's surface ({sum(area[k] for k, _ in small) / 100:.1f} "
                   f"cm², up to {max(g for _, g in small):.0f} mm outside its bounding box); they move with the "
                   "nearest part of the liver: remove them if they are not liver")
    return out


def _unit_hint(size_mm: float, k: float, plausible: tuple[float, float]) -> str:
    """'; the files look like <unit>' for a size whose file value (size_mm / k) fits a unit."""
    guess = likely_unit(size_mm / k, plausible)
    if guess is None:
        return ""
    if k != 1.0:
        return f"; as written, the files look like {UNIT_NAME[guess]}"
    return (f"; the files look like {UNIT_NAME[guess]}: "
            f"convert the case with `v2r convert-units CASE_DIR OUT_DIR --from {guess}`" if guess != "mm" else "")


def _require(where: Path, size_mm: float, plausible: tuple[float, float], text: str, k: float,
             hint=_unit_hint) -> None:
    """InputError unless ``size_mm`` is in ``plausible``; ``text`` states it ({} = the size),
    ``hint(size_mm, k, plausible)`` what to do about it."""
    if not plausible[0] <= size_mm <= plausible[1]:
        raise InputError(where, text.format(f"{size_mm:.4g}") + f" (plausible: {plausible[0]:g}-{plausible[1]:g} mm)"
                         + hint(size_mm, k, plausible))


def surface_extent(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The largest side (mm) of the bounding box of the vertices some face uses."""
    v = np.asarray(vertices)[np.unique(np.asarray(faces))]
    return float(np.ptp(v, axis=0).max())


def check_synth_mesh_size(path: Path, mesh, mesh_scale: float) -> None:
    """InputError unless ``mesh`` (read from ``path``, times ``mesh_scale``) is a liver's size:
    ``v2r synth`` would otherwise write a case that ``v2r check`` refuses."""
    def scale_hint(size_mm, k, plausible):
        guess = likely_unit(size_mm / k, plausible)
        return f"; the file looks like {UNIT_NAME[guess]}: --mesh-scale {UNIT_MM[guess]:g}" if guess else ""

    _require(path, surface_extent(mesh.vertices, mesh.faces), LIVER_EXTENT_MM,
             f"at --mesh-scale {mesh_scale:g} the mesh is {{}} mm across, not a liver's size", mesh_scale, scale_hint)


def check_preop_size(path: Path, mesh) -> None:
    """InputError unless ``mesh`` (a preop read from ``path``, mm) is a liver's size: ``v2r
    prepare`` would otherwise fill the cache for a preop that ``check`` and ``register`` refuse."""
    def file_hint(size_mm, k, plausible):
        guess = likely_unit(size_mm, plausible)
        return f"; the file looks like {UNIT_NAME[guess]}" if guess and guess != "mm" else ""

    _require(path, surface_extent(mesh.vertices, mesh.faces), LIVER_EXTENT_MM,
             "the mesh is {} mm across, not a liver's size", 1.0, file_hint)


def camera_warnings(path: Path, camera) -> list[str]:
    """Warnings for intrinsics no laparoscope has: a principal point off the image, pixels
    far from square, a field of view near 180 degrees or of a few. Any of them still projects, but
    every silhouette and depth term then rests on a calibration that is likely wrong."""
    c, out = camera, []
    if not (0.0 <= c.cx <= c.width and 0.0 <= c.cy <= c.height):
        out.append(f"{path}: the principal point ({c.cx:g}, {c.cy:g}) lies outside the {c.width} x {c.height} px "
                   "image: are the intrinsics for this image size?")
    if not 1.0 / PIXEL_ASPECT <= c.fx / c.fy <= PIXEL_ASPECT:
        out.append(f"{path}: fx / fy is {c.fx / c.fy:.3g}; pixels this far from square suggest swapped or "
                   "mis-scaled intrinsics")
    fov = np.degrees(2.0 * np.arctan(0.5 * max(c.width / c.fx, c.height / c.fy)))
    if fov > MAX_FOV_DEG:
        out.append(f"{path}: a field of view of {fov:.0f} degrees (fx {c.fx:g}, fy {c.fy:g} px for "
                   f"{c.width} x {c.height} px): is the focal length in pixels?")
    if fov < MIN_FOV_DEG:
        out.append(f"{path}: a field of view of {fov:.2g} degrees (fx {c.fx:g}, fy {c.fy:g} px for "
                   f"{c.width} x {c.height} px), where a laparoscope sees 60-120: are the intrinsics for this "
                   "image size, in pixels?")
    return out


def check_case(case, length_scale: float = 1.0) -> list[str]:
    """InputError for what no registration can use; returns warnings for doubtful input.

    length_scale: mm per file unit the case was read with (``convert-units --from``), so
    a unit mistake can be named.
    """
    path = case.path or Path("case")
    meta = path / "case.json"
    extent = surface_extent(case.preop.vertices, case.preop.faces)
    _require(meta, extent, LIVER_EXTENT_MM, "the preop is {} mm across, not a liver's size", length_scale)
    warnings = []
    seen = {}
    for v in case.views:
        where = path / v.name
        ext = float(np.ptp(v.points, axis=0).max()) if len(v.points) > 1 else 0.0
        if len(v.points) > 1:
            _require(where, ext, CLOUD_EXTENT_MM, "the cloud is {} mm across, not a laparoscopic view's size",
                     length_scale)
        if ext > CLOUD_OVER_PREOP * extent:
            raise InputError(where, f"the cloud is {ext:.4g} mm across, {ext / extent:.1f} x the preop's "
                                    f"{extent:.4g} mm: cloud and preop are in different units")
        _require(where, float(np.median(v.points[:, 2])), DEPTH_MM,
                 "the cloud's median depth is {} mm, not a laparoscopic distance", length_scale)
        behind = int((v.points[:, 2] <= 0).sum())  # more than half is refused (v2r.io.case.load_view)
        if behind:
            warnings.append(f"{where / 'points.ply'}: {behind} of {len(v.points)} points "
                            f"({behind / len(v.points):.1%}) are behind the camera (z <= 0), where it sees nothing: outliers, or points in "
                            "another frame? they are fitted as data")
        warnings += camera_warnings(where / "camera.json", v.camera)
        if min(v.camera.size) < MIN_IMAGE_SIDE:
            warnings.append(f"{where / 'camera.json'}: a {v.camera.width} x {v.camera.height} px image: its mask "
                            "tells little of the liver's silhouette, so the result leans on the cloud alone")
        if v.ignore is not None and v.ignore.all():
            warnings.append(f"{where / 'ignore.png'}: covers every pixel, so the view's silhouette is unknown "
                            "(its Dice is not reported and it gives no silhouette term)")
        key = (v.camera.size, v.mask.tobytes(), v.points.tobytes())
        if key in seen:
            warnings.append(f"{where}: identical to {seen[key]} (same mask and points): it adds nothing")
        seen.setdefault(key, v.name)
    # any pose's bounds (synth draws scales in (0, 10]), after the sizes that name a unit mix-up: a
    # scale of 1e308 made every gt metric of register inf, null or -1, silently
    tf = case.gt.transform if case.gt is not None else None
    if tf is not None and not (tf.scale <= POSE_SCALE[1] and np.abs(tf.translation).max() <= POSE_TRANSLATION_MM):
        raise InputError(path / "gt" / "transform.json",
                         f"scale {tf.scale:g} and translation {np.abs(tf.translation).max():.4g} mm are no pose "
                         f"(scale at most {POSE_SCALE[1]:g}, translation within {POSE_TRANSLATION_MM:g} mm)")
    return warnings
