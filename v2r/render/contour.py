"""The occluding contour of a posed surface against a view's mask boundary: the
silhouette term of elastic ICP (issue 34, item 2; the visibility-aware part of Vis2Reg).

Where no view sees the liver, the clouds say nothing; the outline of the mask still does.
Its rim is where the model's occluding contour must project. For each view this module
holds the mask's signed distance (pixels, positive outside the liver) and where it can be
trusted, finds the model points on the outer occluding contour at the current pose, and
gives each one a residual, its signed distance to the mask boundary converted to mm at its
depth, with the residual's gradient with respect to the point (world frame), so that
Gauss-Newton can move the rim toward the boundary.

Trust follows the rigid warm-up's silhouette (:mod:`v2r.tto.problem`, the same
``ignore`` / :func:`v2r.render.masks.robust_valid` rule): a contour point projecting where the liver may be
hidden (an instrument, a notch of the mask), out of the image, or inside the mask with a
hidden stretch of boundary nearest to it is left out, since the boundary there is not the
liver's rim. Beyond the image's edge the mask is taken to go on as it meets the edge.

numpy and OpenCV; lengths in mm, image positions in pixels (OpenCV pixel-centre convention,
:mod:`v2r.geometry.camera`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# contour points: the view's ray within this cosine of the surface's tangent plane
GRAZING_COS = 0.15
# the mask's distances are computed beyond the image by this many pixels (the mask continued)
PAD_PX = 64
# with the model's own outline (contour_term's outline): a contour sample farther than this
# from it, pixels, is not on it (a grazing fold inside the liver's outline)
OUTLINE_PX = 1.5


class MaskField(NamedTuple):
    """One view's mask boundary as a field: sdf (H, W) float32 signed distance to the
    boundary, pixels, positive outside the mask; grad (H, W, 2) its (d/du, d/dv); trusted
    (H, W) bool, where a contour point's residual is believed."""

    sdf: np.ndarray
    grad: np.ndarray
    trusted: np.ndarray


def mask_field(mask: np.ndarray, valid: np.ndarray | None = None) -> MaskField:
    """mask (H, W) bool, the liver; valid (H, W) bool, where its silhouette is known
    (``~ignore``, or :func:`v2r.render.masks.robust_valid`; None: everywhere) -> :class:`MaskField`.

    Inside the mask the distance is to the nearest known background pixel; where a hidden
    one is nearer by more than a pixel the nearest boundary may be an instrument's, and the
    pixel is not trusted. Outside it, a pixel nearer to a hidden one than to the mask is not
    trusted either: the liver may go on under the instrument to there (an instrument over
    the rim hides more than the notch it leaves)."""
    import cv2

    m = np.asarray(mask, bool)
    ok = np.ones_like(m) if valid is None else np.asarray(valid, bool)
    pm = np.pad(m, PAD_PX, mode="edge")
    pok = np.pad(ok, PAD_PX, mode="edge")
    outside = cv2.distanceTransform((~pm).astype(np.uint8), cv2.DIST_L2, 5)
    inside_any = cv2.distanceTransform(pm.astype(np.uint8), cv2.DIST_L2, 5)
    inside_known = cv2.distanceTransform((pm | ~pok).astype(np.uint8), cv2.DIST_L2, 5)
    sl = (slice(PAD_PX, PAD_PX + m.shape[0]), slice(PAD_PX, PAD_PX + m.shape[1]))
    # a pixel's distance is to the nearest pixel centre across the boundary, which lies half a pixel short of it
    sdf = np.where(pm, 0.5 - inside_known, outside - 0.5)
    gv, gu = np.gradient(sdf)
    to_hidden = cv2.distanceTransform(pok.astype(np.uint8), cv2.DIST_L2, 5)
    trusted = np.where(m, inside_known[sl] <= inside_any[sl] + 1.0, ok & (outside[sl] <= to_hidden[sl]))
    return MaskField(sdf[sl].astype(np.float32), np.stack([gu[sl], gv[sl]], -1).astype(np.float32), trusted)


def outline_sdf(vertices_world: np.ndarray, faces: np.ndarray, camera) -> np.ndarray:
    """The posed model's own outline as a field: (H, W) float32 signed distance to the
    boundary of its projected triangles, pixels, positive outside (as :func:`mask_field`'s).

    vertices_world: (V, 3) the posed preop surface, world mm; faces: (F, 3). The triangles are
    filled one by one (OpenCV, 1/16 px vertices) on a canvas :data:`PAD_PX` wider than the
    image on each side, so the outline is known a little beyond the image too. A contour
    sample lies near, not on, this outline; its distance to it is what :func:`contour_term`
    takes off its residual."""
    import cv2

    from ..geometry.camera import project

    cw = camera.camera_from_world
    pc = vertices_world @ cw[:3, :3].T + cw[:3, 3]
    uv, z = project(pc, camera)
    h, w = camera.height, camera.width
    canvas = np.zeros((h + 2 * PAD_PX, w + 2 * PAD_PX), np.uint8)
    ahead = (z[faces] > 1e-6).all(1)
    tri = (uv[faces[ahead]] + PAD_PX) * 16.0
    # far off the canvas a triangle's fixed-point corners would overflow; such ones are not needed
    tri = tri[(np.abs(tri) < 2**26).all((1, 2))].astype(np.int32)
    for t in tri:  # one by one: fillPoly's even-odd rule would hollow out overlapping triangles
        cv2.fillConvexPoly(canvas, t, 1, lineType=cv2.LINE_8, shift=4)
    m = canvas.astype(bool)
    outside = cv2.distanceTransform((~m).astype(np.uint8), cv2.DIST_L2, 5)
    inside = cv2.distanceTransform(canvas, cv2.DIST_L2, 5)
    sdf = np.where(m, 0.5 - inside, outside - 0.5)
    return sdf[PAD_PX:PAD_PX + h, PAD_PX:PAD_PX + w].astype(np.float32)


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """image (H, W[, C]) sampled at uv (M, 2) pixel centres (inside the image)."""
    h, w = image.shape[:2]
    u = np.clip(uv[:, 0], 0, w - 1.001)
    v = np.clip(uv[:, 1], 0, h - 1.001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    a, b = u - u0, v - v0
    if image.ndim == 3:
        a, b = a[:, None], b[:, None]
    return ((1 - a) * (1 - b) * image[v0, u0] + a * (1 - b) * image[v0, u0 + 1]
            + (1 - a) * b * image[v0 + 1, u0] + a * b * image[v0 + 1, u0 + 1])


def outer_contour(points_cam: np.ndarray, normals_cam: np.ndarray, camera, spacing_mm: float) -> np.ndarray:
    """Indices of the model points on the outer occluding contour in one view.

    points_cam, normals_cam: (N, 3) the model's surface samples and their outward unit
    normals, this camera's frame, mm; spacing_mm: the samples' spacing. A point is on it when
    the ray grazes the surface there (|cos| < :data:`GRAZING_COS`) and it projects onto the
    edge of the model's own silhouette (the samples splatted at their spacing), not in front
    of the liver's body (a fold)."""
    import cv2

    from ..geometry.camera import project

    z = points_cam[:, 2]
    ahead = z > 1e-6
    cos = np.abs((normals_cam * points_cam).sum(1)) / np.linalg.norm(points_cam, axis=1).clip(1e-9)
    grazing = np.nonzero(ahead & (cos < GRAZING_COS))[0]
    if len(grazing) == 0:
        return grazing
    uv, _ = project(points_cam[ahead], camera)
    # the silhouette at about a pixel per sample spacing, so the splatted samples close up;
    # only over the image and a margin (a point near the camera plane projects far away, and
    # a contour point out of the image is not used)
    f = 0.5 * (camera.fx + camera.fy)
    cell = max(spacing_mm * f / float(np.median(z[ahead])), 1e-6)
    margin = 8 * cell
    lo = np.array([-margin, -margin])
    size = np.ceil((np.array([camera.width, camera.height]) + 2 * margin) / cell).astype(np.int64) + 1
    if size.max() > 4096:  # samples far sparser than the pixels: no contour
        return np.zeros(0, np.int64)
    occ = np.zeros((int(size[1]), int(size[0])), np.uint8)
    cells = np.floor((uv - lo) / cell).astype(np.int64)
    on = (cells >= 0).all(1) & (cells[:, 0] < size[0]) & (cells[:, 1] < size[1])
    occ[cells[on, 1], cells[on, 0]] = 1
    occ = cv2.morphologyEx(cv2.dilate(occ, np.ones((3, 3), np.uint8)), cv2.MORPH_CLOSE,
                           cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    depth_in = cv2.distanceTransform(occ, cv2.DIST_L2, 3)
    c = np.floor((project(points_cam[grazing], camera)[0] - lo) / cell).astype(np.int64)
    on = (c >= 0).all(1) & (c[:, 0] < size[0]) & (c[:, 1] < size[1])
    grazing, c = grazing[on], c[on]
    return grazing[depth_in[c[:, 1], c[:, 0]] <= 2.5]


class ContourTerm(NamedTuple):
    """The contour residuals of one view. index: (k,) model points; residual: (k,) their
    signed distance to the mask boundary, mm at their depth (positive outside the mask);
    jacobian: (k, 3) d residual / d point, world frame."""

    index: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray


def contour_term(points_world: np.ndarray, normals_world: np.ndarray, camera, field: MaskField,
                 spacing_mm: float, outline: np.ndarray | None = None) -> ContourTerm:
    """The residuals of the outer-contour points (:func:`outer_contour`) of one view.

    points_world, normals_world: (N, 3) the posed model's samples and outward unit normals,
    world mm; camera: the view's :class:`v2r.geometry.camera.Camera` (the field's size); field: its
    :func:`mask_field`. A residual e = sdf(π(y)) · z / f mm; its gradient, the image-plane
    direction of the field's gradient carried back through the projection, ignores how z
    changes (the contour moves across the line of sight).

    outline: the posed model's own :func:`outline_sdf` (H, W), or None. The samples near the
    rim lie up to a few pixels inside the outline they stand for, so with it a sample more
    than :data:`OUTLINE_PX` from the outline is left out, and a kept one's residual is the
    mask's distance less its own, e = (sdf(π(y)) − outline(π(y))) · z / f: the outline's
    distance to the mask's boundary, measured where the sample is."""
    from ..geometry.camera import project

    cw = camera.camera_from_world
    pc = points_world @ cw[:3, :3].T + cw[:3, 3]
    nc = normals_world @ cw[:3, :3].T
    idx = outer_contour(pc, nc, camera, spacing_mm)
    uv, z = project(pc[idx], camera) if len(idx) else (np.zeros((0, 2)), np.zeros(0))
    h, w = field.sdf.shape
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] <= h - 1)
    idx, uv, z, pcs = idx[inside], uv[inside], z[inside], pc[idx][inside]
    px = np.clip(np.rint(uv).astype(np.int64), 0, [w - 1, h - 1])
    keep = field.trusted[px[:, 1], px[:, 0]]
    idx, uv, z, pcs = idx[keep], uv[keep], z[keep], pcs[keep]
    if outline is not None:
        own = _bilinear(outline, uv)
        near = np.abs(own) <= OUTLINE_PX
        idx, uv, z, pcs, own = idx[near], uv[near], z[near], pcs[near], own[near]
    g = _bilinear(field.grad, uv)
    e = (_bilinear(field.sdf, uv) - (0.0 if outline is None else own)) * z / camera.fx
    # d(sdf · z / f)/d y with z held: (z / f) ∇sdf · dπ/dy, dπ/dy = f/z [[1, 0, −x/z], [0, 1, −y/z]]
    gv = g[:, 1] * camera.fy / camera.fx
    jc = np.column_stack([g[:, 0], gv, -(g[:, 0] * pcs[:, 0] + gv * pcs[:, 1]) / z])
    return ContourTerm(idx, e, jc @ cw[:3, :3])
