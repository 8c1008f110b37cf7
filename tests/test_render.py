import numpy as np
import pytest
import torch

from v2r.geometry.camera import Camera, project
from v2r.evaluation.metrics import surface_distances
from v2r.render.raycast import raycast_mesh
from v2r.render.points import (
    PointFragments, alpha_depth, downsample_mask, front_depth, point_spacing, rasterize_points,
    render_points, soft_silhouette, splat_alpha, splat_radius, visible_domain,
)
from v2r.geometry.transform import transform_points

CAM = Camera(12, 9, 10.0, 11.0, 5.3, 4.1)


def naive_fragments(points, camera, radius, k):
    """Per-pixel reference: every point tested at every pixel centre, then sorted by (z, index)."""
    h, w = camera.height, camera.width
    uv, z = project(points.detach(), camera)
    rad = radius if isinstance(radius, torch.Tensor) else torch.full((len(points),), float(radius))
    rad = rad.to(points.dtype)
    idx = torch.full((h, w, k), -1, dtype=torch.long)
    zbuf = torch.full((h, w, k), -1.0, dtype=points.dtype)
    dists = torch.full((h, w, k), -1.0, dtype=points.dtype)
    for row in range(h):
        for col in range(w):
            du = uv[:, 0] - col
            dv = uv[:, 1] - row
            d2 = du * du + dv * dv
            hits = [n for n in range(len(points)) if z[n] > 0 and d2[n] < rad[n] * rad[n]]
            hits.sort(key=lambda n: (float(z[n]), n))
            for j, n in enumerate(hits[:k]):
                idx[row, col, j] = n
                zbuf[row, col, j] = z[n]
                dists[row, col, j] = d2[n]
    return idx, zbuf, dists


def random_points(n, seed, dtype=torch.float64, camera=CAM):
    g = torch.Generator().manual_seed(seed)
    # Spread a little beyond the image so that border windows are clipped.
    uv = torch.rand(n, 2, generator=g, dtype=dtype) * torch.tensor([camera.width + 4.0, camera.height + 4.0],
                                                                     dtype=dtype) - 2.0
    z = 20.0 + 30.0 * torch.rand(n, generator=g, dtype=dtype)
    x = (uv[:, 0] - camera.cx) * z / camera.fx
    y = (uv[:, 1] - camera.cy) * z / camera.fy
    return torch.stack([x, y, z], 1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("per_point", [False, True])
def test_fragments_equal_the_naive_reference(dtype, per_point):
    pts = random_points(60, 1, dtype)
    pts[:5, 2] *= -1  # behind the camera: never rasterized
    pts[10:14, 2] = pts[9, 2]  # ties in z: broken by index
    pts[20] = pts[21]  # coincident points
    if per_point:
        radius = 0.6 + 2.0 * torch.rand(len(pts), generator=torch.Generator().manual_seed(2), dtype=dtype)
    else:
        radius = 1.7
    k = 4  # small enough that some pixels overflow
    got = rasterize_points(pts, CAM, radius, k)
    ref = naive_fragments(pts, CAM, radius, k)
    assert got.idx.shape == (CAM.height, CAM.width, k)
    assert (got.idx[..., -1] >= 0).any(), "the test must exercise the K cap"
    assert torch.equal(got.idx, ref[0])
    torch.testing.assert_close(got.zbuf, ref[1], rtol=0, atol=0)
    torch.testing.assert_close(got.dists, ref[2], rtol=0, atol=0)
    assert got.zbuf.dtype == dtype and got.dists.dtype == dtype
    # sorted by z, padded at the end
    filled = got.idx >= 0
    z = torch.where(filled, got.zbuf, torch.full_like(got.zbuf, float("inf")))
    assert (z[..., 1:] >= z[..., :-1]).all()
    assert not (filled[..., 1:] & ~filled[..., :-1]).any()


def test_no_points_in_view():
    pts = torch.tensor([[0.0, 0.0, -5.0], [1e4, 0.0, 10.0]])
    f = rasterize_points(pts, CAM, 1.5, 3)
    assert (f.idx == -1).all() and (f.zbuf == -1).all() and (f.dists == -1).all()
    assert soft_silhouette(f).abs().sum() == 0 and front_depth(f).abs().sum() == 0


def test_gradients_flow_through_dists_and_zbuf_only():
    pts = random_points(30, 3, torch.float32).requires_grad_()
    f = rasterize_points(pts, CAM, 1.5, 4)
    assert not f.idx.requires_grad
    (gz,) = torch.autograd.grad(f.zbuf.sum(), pts, retain_graph=True)
    assert gz[:, :2].abs().sum() == 0 and gz[:, 2].abs().sum() > 0
    (gd,) = torch.autograd.grad(f.dists.sum(), pts)
    assert gd[:, :2].abs().sum() > 0


def _gradcheck_points(seed):
    # Few points, well inside the image, so that eps-perturbations never change a fragment.
    cam = Camera(10, 8, 9.0, 9.5, 4.6, 3.4)
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(8, 2, generator=g, dtype=torch.float64) * torch.tensor([8.0, 6.0], dtype=torch.float64) + 1.0
    z = 10.0 + 5.0 * torch.rand(8, generator=g, dtype=torch.float64)
    pts = torch.stack([(uv[:, 0] - cam.cx) * z / cam.fx, (uv[:, 1] - cam.cy) * z / cam.fy, z], 1)
    return cam, pts.requires_grad_()


@pytest.mark.parametrize("what", ["silhouette", "front_depth", "alpha_depth"])
def test_gradcheck(what):
    cam, pts = _gradcheck_points(4)
    radius = torch.linspace(1.6, 2.4, len(pts), dtype=torch.float64)
    fn = {"silhouette": soft_silhouette, "front_depth": front_depth, "alpha_depth": alpha_depth}[what]
    out = fn(rasterize_points(pts, cam, radius, 3))
    assert out.abs().sum() > 0
    assert torch.autograd.gradcheck(lambda p: fn(rasterize_points(p, cam, radius, 3)), (pts,),
                                    eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("depth", ["front", "alpha"])
def test_render_points_gradcheck(depth):
    """The compact path's hand-written silhouette backward (render_points) against finite
    differences."""
    cam, pts = _gradcheck_points(5)
    radius = torch.linspace(1.6, 2.4, len(pts), dtype=torch.float64)

    def fn(p):
        s, d, _ = render_points(p, cam, radius, 3, depth=depth)
        return s, d

    assert fn(pts)[0].abs().sum() > 0
    assert torch.autograd.gradcheck(fn, (pts,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("per_point", [False, True])
@pytest.mark.parametrize("k", [4, 8])
def test_compact_path_equals_the_dense_path(dtype, per_point, k):
    """render_points (compact fragments, numpy slots, hand-written backward) gives the dense
    path's silhouette, depth and gradients bit for bit, K cap included."""
    cam = Camera(37, 23, 30.0, 31.0, 17.3, 11.1)
    pts = random_points(300, 7, dtype, cam)
    pts[:7, 2] *= -1
    pts[10:14, 2] = pts[9, 2]
    g = torch.Generator().manual_seed(8)
    radius = (0.4 + 4.0 * torch.rand(len(pts), generator=g, dtype=dtype)) if per_point else 2.3
    ws = torch.rand(cam.height, cam.width, generator=g, dtype=dtype)
    wd = torch.rand(cam.height, cam.width, generator=g, dtype=dtype)
    p1, p2 = pts.clone().requires_grad_(), pts.clone().requires_grad_()
    s1, d1, frags = render_points(p1, cam, radius, k)
    dense = rasterize_points(p2, cam, radius, k)
    s2, d2 = soft_silhouette(dense), front_depth(dense)
    assert (dense.idx[..., -1] >= 0).any(), "the test must exercise the K cap"
    assert torch.equal(s1, s2) and torch.equal(d1, d2)
    ((s1 * ws).sum() + (d1 * wd).sum()).backward()
    ((s2 * ws).sum() + (d2 * wd).sum()).backward()
    assert torch.equal(p1.grad, p2.grad)
    # the compact fragments read back as the dense ones
    back = frags.dense(k)
    assert torch.equal(back.idx, dense.idx) and torch.equal(back.dists, dense.dists)
    assert torch.equal(back.zbuf, dense.zbuf)


def test_compositing_values():
    idx = torch.tensor([[[0, 1, -1]]])
    dists = torch.tensor([[[1.0, 0.0, -1.0]]])
    zbuf = torch.tensor([[[10.0, 20.0, -1.0]]])
    f = PointFragments(idx, zbuf, dists, 2.0)
    a = splat_alpha(f)
    torch.testing.assert_close(a, torch.tensor([[[0.75, 1.0, 0.0]]]))
    assert soft_silhouette(f).item() == pytest.approx(1.0)
    assert front_depth(f).item() == 10.0
    # weights 0.75 and 0.25 * 1.0
    assert alpha_depth(f).item() == pytest.approx(0.75 * 10 + 0.25 * 20)
    f = PointFragments(idx, zbuf, torch.tensor([[[3.0, 2.0, -1.0]]]), 2.0)
    assert soft_silhouette(f).item() == pytest.approx(1 - 0.75 * 0.5)


@pytest.mark.parametrize("per_point", [False, True])
def test_silhouette_backward_equals_autograd_of_the_composition(per_point):
    """The hand-written backward of soft_silhouette against autograd through splat_alpha
    and torch.prod, with a fragment exactly on its pixel centre (1 - alpha = 0)."""
    g = torch.Generator().manual_seed(6)
    idx = torch.randint(-1, 5, (4, 5, 3), generator=g)
    r = torch.rand(5, generator=g, dtype=torch.float64) + 1.0 if per_point else 1.3
    r2 = (r * r)[idx.clamp(min=0)] if per_point else r * r
    dists = torch.where(idx >= 0, torch.rand(4, 5, 3, generator=g, dtype=torch.float64) * r2,
                        torch.full((4, 5, 3), -1.0, dtype=torch.float64))
    dists[0, 0] = torch.tensor([0.0, 0.3, 0.5], dtype=torch.float64)
    idx[0, 0] = torch.tensor([0, 1, 2])
    d1 = dists.clone().requires_grad_()
    d2 = dists.clone().requires_grad_()
    f1 = PointFragments(idx, torch.zeros_like(dists), d1, r)
    f2 = PointFragments(idx, torch.zeros_like(dists), d2, r)
    w = torch.rand(4, 5, generator=g, dtype=torch.float64)
    s1 = soft_silhouette(f1)
    s2 = 1.0 - torch.prod(1.0 - splat_alpha(f2), dim=-1)
    torch.testing.assert_close(s1, s2)
    (s1 * w).sum().backward()
    (s2 * w).sum().backward()
    torch.testing.assert_close(d1.grad, d2.grad)
    # an opaque fragment makes the pixel insensitive to the others, not to itself
    assert d1.grad[0, 0, 1] == 0 and d1.grad[0, 0, 0] != 0


def test_deterministic_with_one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        runs = []
        for _ in range(2):
            pts = random_points(400, 5, torch.float32, Camera(64, 48, 50.0, 50.0, 31.5, 23.5)).requires_grad_()
            s, d, _ = render_points(pts, Camera(64, 48, 50.0, 50.0, 31.5, 23.5), 2.5, 8)
            (s.sum() + 0.01 * d.sum()).backward()
            runs.append((s.detach(), d.detach(), pts.grad))
        for a, b in zip(*runs):
            assert torch.equal(a, b)
    finally:
        torch.set_num_threads(n)


@pytest.fixture(scope="module")
def dense_view(small_case):
    """A dense sampling of the true deformed liver in view0's camera frame, and its ray cast."""
    import trimesh

    view = small_case.views[0]
    faces = np.asarray(small_case.preop.faces)
    verts = transform_points(view.camera.camera_from_world, small_case.gt.deformed)
    mesh = trimesh.Trimesh(verts, faces, process=False)
    pts, _ = trimesh.sample.sample_surface_even(mesh, 200_000, seed=0)
    ray = raycast_mesh(small_case.gt.deformed, faces, view.camera)
    return view.camera, torch.tensor(pts, dtype=torch.float32), verts, faces, ray


def test_silhouette_and_depth_match_the_ray_cast(dense_view):
    cam, pts, _, _, ray = dense_view
    s, d, _ = render_points(pts, cam)
    sil = s.numpy() > 0.5
    iou = (sil & ray.hit).sum() / (sil | ray.hit).sum()
    assert iou >= 0.97
    both = sil & ray.hit
    err = np.abs(d.numpy()[both] - ray.depth[both])
    # Front-most depth is biased towards the camera by about radius x depth slope, so
    # grazing pixels at the rim exceed 1 mm; the bulk of the overlap does not.
    assert err.mean() < 1.0 and np.median(err) < 0.5
    assert np.mean(err < 1.0) > 0.9


@pytest.mark.slow
def test_visible_domain_lies_on_the_mesh(dense_view):
    cam, pts, verts, faces, ray = dense_view
    s, d, _ = render_points(pts, cam)
    vis = visible_domain(d, s, ray.hit, cam, cap=10**9)
    assert len(vis) > 0.9 * ray.hit.sum()
    assert surface_distances(vis.numpy(), verts, faces).mean() < 0.5
    # capped deterministically
    capped = visible_domain(d, s, ray.hit, cam)
    assert len(capped) == 5000 and torch.equal(capped, visible_domain(d, s, ray.hit, cam))
    # the front-most depth puts V_v on the visible surface; alpha compositing leaks the
    # occluded surface into it
    _, da, _ = render_points(pts, cam, depth="alpha")
    vis_a = visible_domain(da, s, ray.hit, cam, cap=10**9)
    front = surface_distances(vis.numpy(), verts, faces).mean()
    assert surface_distances(vis_a.numpy(), verts, faces).mean() > 2 * front


def test_visible_domain_gate_valid_and_cap():
    cam = Camera(6, 4, 5.0, 5.0, 2.5, 1.5)
    depth = torch.zeros(4, 6, dtype=torch.float64)
    depth[1:3, 1:5] = 50.0  # 8 rendered pixels
    mask = np.zeros((4, 6), bool)
    mask[:, :3] = True  # 4 of them in the mask, plus mask pixels with nothing rendered
    gated = visible_domain(depth, None, mask, cam)
    ungated = visible_domain(depth, None, mask, cam, gate=False)
    assert len(gated) == 4 and len(ungated) == 8
    # back-projection of pixel (u, v) at depth z
    torch.testing.assert_close(gated[0], torch.tensor([(1 - 2.5) * 50 / 5, (1 - 1.5) * 50 / 5, 50.0],
                                                      dtype=torch.float64))
    valid = np.ones((4, 6), bool)
    valid[1, 1] = False
    assert len(visible_domain(depth, None, mask, cam, valid=valid)) == 3
    capped = visible_domain(depth, None, mask, cam, gate=False, cap=3)
    assert len(capped) == 3
    assert torch.equal(capped, visible_domain(depth, None, mask, cam, gate=False, cap=3))
    # a soft mask (downsampled) counts from coverage 1/2
    assert len(visible_domain(depth, None, mask * 0.5, cam)) == 4
    assert len(visible_domain(depth, None, mask * 0.49, cam)) == 0
    # trimming the splat rim by silhouette
    sil = torch.where(depth > 0, 0.9, 0.0).double()
    sil[1, 1] = 0.2
    assert len(visible_domain(depth, sil, mask, cam)) == 4
    assert len(visible_domain(depth, sil, mask, cam, min_silhouette=0.5)) == 3
    # differentiable through depth
    d = depth.clone().requires_grad_()
    visible_domain(d, None, mask, cam)[:, 2].sum().backward()
    assert d.grad.sum() == 4


def test_downsample_mask():
    m = np.zeros((8, 12), np.uint8)
    m[:4, :6] = 255
    m[4:, 9] = 1
    out = downsample_mask(m, (4, 6))
    assert out.dtype == np.float32 and out.shape == (4, 6)
    expected = m.astype(bool).reshape(4, 2, 6, 2).mean((1, 3))
    np.testing.assert_allclose(out, expected, atol=1e-6)
    t = downsample_mask(torch.from_numpy(m > 0), (4, 6))
    assert isinstance(t, torch.Tensor)
    np.testing.assert_allclose(t.numpy(), expected, atol=1e-6)
    # non-integer ratio: area is kept
    m2 = np.random.default_rng(0).random((90, 160)) > 0.5
    assert downsample_mask(m2, (27, 48)).mean() == pytest.approx(m2.mean(), abs=1e-3)


def test_downsampled_mask_matches_the_resized_camera(small_case):
    """The area-averaged mask and a render with Camera.resized agree: same pixel edges."""
    view = small_case.views[0]
    faces = np.asarray(small_case.preop.faces)
    hit = raycast_mesh(small_case.gt.deformed, faces, view.camera).hit
    small = view.camera.resized(80, 45)
    low = raycast_mesh(small_case.gt.deformed, faces, small).hit
    down = downsample_mask(hit, (45, 80)) >= 0.5
    assert (down & low).sum() / (down | low).sum() > 0.97


def test_splat_radius_follows_the_spacing():
    g = np.stack(np.meshgrid(np.arange(-20, 21, 2.0), np.arange(-20, 21, 2.0)), -1).reshape(-1, 2)
    pts = torch.tensor(np.c_[g, np.full(len(g), 100.0)], dtype=torch.float32)
    # a grid of pitch 2 mm: the 8th neighbour is 2 sqrt(2) mm away
    spacing = 2 * np.sqrt(2) * np.sqrt(np.pi / 8)
    assert point_spacing(pts) == pytest.approx(spacing)
    cam = Camera(64, 64, 200.0, 200.0, 31.5, 31.5)
    r = splat_radius(pts, cam)
    # the spacing at 100 mm under f = 200 px
    torch.testing.assert_close(r, torch.full((len(pts),), spacing * 2.0))
    # closer points, wider splats; never below the pixel-reaching minimum
    near = pts.clone()
    near[:, 2] = 50.0
    assert (splat_radius(near, cam, spacing_mm=spacing) > r).all()
    assert (splat_radius(pts, cam.resized(4, 4), spacing_mm=spacing) == 0.75).all()
    # a regular grid is hole-free at the default radius
    s, _, _ = render_points(pts, cam, r)
    assert (s[8:56, 8:56] > 0.5).all()
    # a point thrown next to the camera plane gets a bounded splat, and still renders
    grazing = torch.cat([pts, torch.tensor([[0.0, 0.0, 1e-4]])])
    rg = splat_radius(grazing, cam, spacing_mm=spacing)
    assert rg[-1] == pytest.approx(0.1 * 64) and (rg[:-1] == r).all()
    sil, _, _ = render_points(grazing, cam, rg)
    assert sil.shape == (64, 64)


@pytest.mark.slow
def test_public_api_is_lazy():
    import subprocess
    import sys

    import v2r

    assert v2r.rasterize_points is rasterize_points and v2r.visible_domain is visible_domain
    code = "import sys, v2r; assert 'torch' not in sys.modules; v2r.LossWeights; assert 'torch' in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
