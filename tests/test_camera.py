import numpy as np
import pytest
import torch

from v2r.geometry.camera import Camera, backproject_depth, look_at, pixel_grid, project, unproject
from v2r.render.raycast import raycast_mesh

CAM = Camera(64, 48, 50.0, 55.0, 31.2, 22.7)


def test_project_unproject_round_trip_numpy_and_torch():
    rng = np.random.default_rng(0)
    p = rng.uniform([-20, -20, 50], [20, 20, 150], size=(100, 3))
    uv, z = project(p, CAM)
    np.testing.assert_allclose(unproject(uv, z, CAM), p, atol=1e-9)
    pt = torch.tensor(p)
    uvt, zt = project(pt, CAM)
    np.testing.assert_allclose(uvt.numpy(), uv, atol=1e-9)
    np.testing.assert_allclose(unproject(uvt, zt, CAM).numpy(), p, atol=1e-9)


def test_principal_point_is_a_pixel_centre():
    uv, _ = project(np.array([[0.0, 0.0, 100.0]]), CAM)
    np.testing.assert_allclose(uv[0], [CAM.cx, CAM.cy])


def test_raycast_depth_backprojects_onto_a_plane():
    """Ray-cast a plane z = 100 + 0.2 x: back-projected depth pixels lie on it (pixel-centre convention)."""
    verts = np.array([[-300, -300, 100 - 60], [300, -300, 100 + 60], [300, 300, 100 + 60], [-300, 300, 100 - 60]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    ray = raycast_mesh(verts, faces, CAM)
    assert ray.hit.all()
    pts = backproject_depth(ray.depth, CAM)
    np.testing.assert_allclose(pts[:, 2], 100 + 0.2 * pts[:, 0], atol=1e-3)


@pytest.mark.parametrize("u, v", [(37, 21), (5, 40), (60, 3)])
def test_raycast_hits_the_pixel_a_point_projects_to(u, v):
    """A small triangle (~0.3 px) around the 3-D point on pixel (u, v)'s centre ray is hit at
    exactly that pixel; moved half a pixel off the centre, it is hit nowhere."""
    p = unproject(np.array([[u, v]], float), np.array([80.0]), CAM)[0]
    e = 0.15 * 80.0 / CAM.fx

    def hits(centre):
        tri = np.array([centre + [-e, -e, 0], centre + [e, -e, 0], centre + [0, e, 0]])
        return np.argwhere(raycast_mesh(tri, np.array([[0, 1, 2]]), CAM).hit)

    np.testing.assert_array_equal(hits(p), [[v, u]])
    assert len(hits(p + [0.5 * 80.0 / CAM.fx, 0.0, 0.0])) == 0
    uv, _ = project(p[None], CAM)
    np.testing.assert_allclose(uv[0], [u, v], atol=1e-9)


def test_resize_keeps_pixel_edges():
    small = CAM.resized(32, 24)
    # the image's left edge (u = -1/2) maps to the same ray
    assert small.cx + 0.5 == pytest.approx((CAM.cx + 0.5) / 2)
    assert small.fx == pytest.approx(CAM.fx / 2)
    p = np.array([[5.0, 7.0, 90.0]])
    uv_big, _ = project(p, CAM)
    uv_small, _ = project(p, small)
    np.testing.assert_allclose(uv_small + 0.5, (uv_big + 0.5) / 2)


def test_backproject_respects_mask_and_zero_depth():
    depth = np.zeros(CAM.size)
    depth[10, 20] = 100.0
    depth[11, 21] = 120.0
    mask = np.zeros(CAM.size, bool)
    mask[10, 20] = True
    pts = backproject_depth(depth, CAM, mask)
    assert pts.shape == (1, 3)
    np.testing.assert_allclose(pts[0], [(20 - CAM.cx) * 100 / CAM.fx, (10 - CAM.cy) * 100 / CAM.fy, 100])


def test_pixel_grid_and_look_at():
    g = pixel_grid(CAM)
    assert g.shape == (48, 64, 2) and g[0, 5, 0] == 5 and g[7, 0, 1] == 7
    m = look_at(np.array([0.0, 0, 0]), np.array([0.0, 0, 10]))
    np.testing.assert_allclose(m, np.eye(4), atol=1e-12)
    m = look_at(np.array([1.0, 2, 3]), np.array([11.0, 2, 3]))
    np.testing.assert_allclose(m[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(m[:3, :3]), 1.0)
