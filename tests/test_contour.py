"""The silhouette term of elastic ICP (issue 34, item 2): the mask's signed distance, the
occluding contour of a posed surface and its residual's gradient, on a sphere in front of a
camera whose mask is a disc."""

import numpy as np
import pytest

from v2r.geometry.camera import Camera
from v2r.render.contour import contour_term, mask_field, outer_contour

F, W, H = 400.0, 321, 241


def camera():
    return Camera(W, H, F, F, (W - 1) / 2, (H - 1) / 2)


def disc(radius_px: float, centre=((W - 1) / 2, (H - 1) / 2)) -> np.ndarray:
    v, u = np.mgrid[0:H, 0:W]
    return (u - centre[0]) ** 2 + (v - centre[1]) ** 2 <= radius_px ** 2


def sphere(radius_mm: float, centre, count: int = 4000):
    """(N, 3) points and outward normals of a sphere, evenly spread (Fibonacci), mm."""
    i = np.arange(count) + 0.5
    phi = np.arccos(1 - 2 * i / count)
    theta = np.pi * (1 + 5 ** 0.5) * i
    n = np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])
    return np.asarray(centre) + radius_mm * n, n


def spacing(radius_mm: float, count: int = 4000) -> float:
    return float(np.sqrt(4 * np.pi * radius_mm ** 2 / count))


def test_the_masks_signed_distance_is_positive_outside_and_zero_on_its_boundary():
    f = mask_field(disc(50.0))
    centre = (H - 1) // 2, (W - 1) // 2
    # far from the boundary within the 5 × 5 distance transform's 3 %, near it within a tenth
    assert f.sdf[centre] == pytest.approx(-50.0, rel=0.03)  # the disc's radius, inside
    assert f.sdf[centre[0], centre[1] + 80] == pytest.approx(30.0, rel=0.03)  # 30 px outside
    assert f.sdf[centre[0], centre[1] + 53] == pytest.approx(2.5, abs=0.1)
    # the boundary is where the sign flips, within a pixel of the radius
    row = f.sdf[centre[0], centre[1]:]
    assert abs(int(np.argmax(row > 0)) - 50) <= 1
    # its gradient points away from the disc
    assert f.grad[centre[0], centre[1] + 70, 0] > 0.9 and f.grad[centre[0] - 70, centre[1], 1] < -0.9


def test_a_boundary_an_instrument_may_hide_is_not_trusted():
    """Pixels where the liver may be hidden are not trusted, nor the mask's pixels whose nearest
    boundary is a hidden one; a mask that meets the image's edge goes on beyond it."""
    mask = disc(50.0)
    hidden = np.zeros_like(mask)
    hidden[:, (W - 1) // 2 + 45:] = True  # an instrument over the disc's right edge
    f = mask_field(mask, ~hidden)
    cy, cx = (H - 1) // 2, (W - 1) // 2
    assert not f.trusted[cy, cx + 60] and not f.trusted[cy, cx + 48]
    assert f.trusted[cy, cx - 48] and f.trusted[cy, cx - 60] and f.trusted[cy, cx]
    # an instrument across the rim: beyond its tip the liver may go on under it
    band = np.zeros_like(mask)
    band[cy - 5:cy + 6, cx + 40:cx + 75] = True
    g = mask_field(mask & ~band, ~band)
    assert not g.trusted[cy + 8, cx + 62]  # 12 px from the mask, 3 px from the instrument
    assert g.trusted[cy + 30, cx + 52] and g.trusted[cy, cx - 60]  # 10 px out, far from it
    edge = mask_field(np.ones((H, W), bool))
    assert (edge.sdf < -30).all()  # no boundary at the image's edge


def test_the_contour_is_the_spheres_outline_and_its_residual_is_its_distance_to_the_disc():
    """A sphere of radius 20 mm at 200 mm projects to a disc of radius ≈ F·20/200 = 40 px; in a
    mask of radius 50 px the whole outline is inside, by 10 px = 5 mm at its depth; in one of
    30 px it spills over by 5 mm. The contour points are on the rim, none on the front."""
    pts, nrm = sphere(20.0, (0.0, 0.0, 200.0))
    idx = outer_contour(pts, nrm, camera(), spacing(20.0))
    assert len(idx) > 40
    assert np.abs(nrm[idx, 2]).max() < 0.25  # the rim faces across the line of sight
    for radius, expected in ((50.0, -5.0), (30.0, 5.0)):
        t = contour_term(pts, nrm, camera(), mask_field(disc(radius)), spacing(20.0))
        assert len(t.index) > 40
        assert np.median(t.residual) == pytest.approx(expected, abs=0.6), (radius, np.median(t.residual))


def test_the_residual_shrinks_when_the_contour_moves_toward_the_mask_as_its_gradient_says():
    """The rim spills over a smaller disc: a small step of each contour point against its
    residual's gradient lowers every residual by about the step's linear prediction, and the
    sphere shrunk toward the disc fits it better."""
    cam, field = camera(), mask_field(disc(30.0))
    pts, nrm = sphere(20.0, (0.0, 0.0, 200.0))
    t = contour_term(pts, nrm, cam, field, spacing(20.0))
    assert (t.residual > 0).mean() > 0.9
    step = -0.2 * t.jacobian / np.linalg.norm(t.jacobian, axis=1, keepdims=True)
    moved = pts.copy()
    moved[t.index] += step
    from v2r.render.contour import _bilinear
    from v2r.geometry.camera import project

    def residual_of(p):
        uv, z = project(p, cam)
        return _bilinear(field.sdf, uv) * z / cam.fx

    drop = residual_of(pts[t.index]) - residual_of(moved[t.index])
    predicted = -(t.jacobian * step).sum(1)
    assert (drop > 0).mean() > 0.95
    np.testing.assert_allclose(np.median(drop / predicted), 1.0, atol=0.05)
    smaller, _ = sphere(17.0, (0.0, 0.0, 200.0))
    t2 = contour_term(smaller, nrm, cam, field, spacing(17.0))
    assert np.abs(t2.residual).mean() < 0.5 * np.abs(t.residual).mean()


def test_a_point_behind_the_body_on_a_fold_is_not_on_the_outer_contour():
    """Two spheres, a small one in front of a large one: the small one's rim projects inside
    the large one's silhouette, so only the large sphere's rim is the outer contour."""
    big, nb = sphere(30.0, (0.0, 0.0, 300.0))
    small, ns = sphere(8.0, (0.0, 0.0, 150.0), 1000)
    idx = outer_contour(np.vstack([big, small]), np.vstack([nb, ns]), camera(), spacing(30.0))
    assert len(idx) > 40 and (idx < len(big)).all()


def test_the_models_own_outline_takes_the_samples_inward_offset_off_their_residuals():
    """The samples near a rim lie up to a few pixels inside the outline they stand for, so a
    rim exactly on the mask reads as inside it. With the posed mesh's own outline
    (``outline_sdf``), the samples off it are left out and the kept ones read zero there: a
    sphere's mesh whose mask is its own outline, and the same sphere 1 mm nearer the camera."""
    import trimesh

    from v2r.render.contour import OUTLINE_PX, outline_sdf

    cam = camera()
    ball = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    verts, faces = np.asarray(ball.vertices) + [0.0, 0.0, 200.0], np.asarray(ball.faces)
    own = outline_sdf(verts, faces, cam)
    mask = own <= 0
    assert abs(np.sqrt(mask.sum() / np.pi) - F * 20.0 / np.sqrt(200.0 ** 2 - 20.0 ** 2)) < 1.0
    field = mask_field(mask)
    pts, nrm = sphere(20.0, (0.0, 0.0, 200.0))
    plain = contour_term(pts, nrm, cam, field, spacing(20.0))
    exact = contour_term(pts, nrm, cam, field, spacing(20.0), own)
    px_per_mm = F / 200.0
    assert np.median(plain.residual) * px_per_mm < -0.2  # read as inside the mask
    assert 0.8 * len(plain.index) <= len(exact.index) <= len(plain.index)  # a sphere has no folds
    assert abs(np.median(exact.residual)) * px_per_mm < 0.15
    assert (np.abs(exact.residual) * px_per_mm <= 2 * OUTLINE_PX).all()
    # 10 mm nearer the camera the outline grows by ~2 px: it spills over the mask by that much
    nearer = verts - [0.0, 0.0, 10.0]
    grown = contour_term(pts - [0.0, 0.0, 10.0], nrm, cam, field, spacing(20.0), outline_sdf(nearer, faces, cam))
    growth_px = F * 20.0 / np.sqrt(190.0 ** 2 - 20.0 ** 2) - F * 20.0 / np.sqrt(200.0 ** 2 - 20.0 ** 2)
    assert np.mean(grown.residual) * F / 190.0 == pytest.approx(growth_px, abs=0.3)
