"""Differentiable point rendering: rasterize, composite, back-project the visible domain.

Plain torch (autograd, CPU) with PyTorch3D's point-rasterizer semantics, so that
figures are comparable with the paper's PyTorch3D renderer:

- :func:`rasterize_points` keeps, for every pixel, up to K points by increasing z
  among the points in front of the camera (z > 0) whose projection lies strictly
  closer than ``radius`` to the pixel centre. It returns :class:`PointFragments`
  (``idx``, ``zbuf``, ``dists``), like PyTorch3D's ``rasterize_points``, except that
  lengths are *pixels* and *mm* instead of NDC units.
- Compositing follows PyTorch3D's ``AlphaCompositor`` with the weights of its point
  renderers, ``alpha_k = 1 - d_k^2 / r^2``: the soft silhouette is
  ``S = 1 - prod_k (1 - alpha_k)``. A hard ``idx >= 0`` mask has no gradient (the flaw
  of Self-P2IR's renderer); this one pulls points towards uncovered mask pixels.
- :func:`visible_domain` back-projects the rendered depth of the pixel set
  ``U_v = {D > 0 and M = 1}`` to 3-D (the paper's V_v).

Conventions are those of :mod:`v2r.camera`: pixel (u, v) = (column, row), the centre
of pixel index (u, v) is at image coordinates (u, v); camera frame x right, y down,
z forward; lengths in mm. Images are (H, W) = (camera.height, camera.width): render at
a working resolution by passing ``camera.resized(w, h)`` and compare against masks
brought to the same size with :func:`downsample_mask`.

Speed (CPU): the discrete part of the rasterizer (which point lands in which slot) has
no gradient and runs in numpy, where nonzero, the radix sort of 16-bit keys and small
integer ops are several times faster than torch's; only the gathers that carry gradients
are torch. The soft silhouette has a hand-written backward. ``benchmarks/render.py``
times it; the figures are in the README (``## Rendering``).

Determinism: the rasterizer writes each fragment slot once (no accumulation) and its
numpy part is single-threaded, so the forward pass is bit-identical run to run. The
backward pass accumulates gradients of points shared by several pixels
(``index_select`` backward = ``index_add``); on CPU this is bit-identical with
``torch.set_num_threads(1)`` (tested) and may differ in the last bits with more threads.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np
import torch

from .camera import Camera, project

# Relative slack on the splat window so that float rounding of u - r never drops a pixel
# that the exact ``d^2 < r^2`` test would accept; the test itself decides membership.
_WINDOW_SLACK = 1e-6

DEPTH_MODES = ("front", "alpha")


class PointFragments(NamedTuple):
    """What :func:`rasterize_points` keeps per pixel, sorted by increasing z.

    idx: (H, W, K) int64 index into ``points``, -1 where fewer than K points cover the pixel.
    zbuf: (H, W, K) the points' dtype: z of that point, mm (camera frame); -1 where empty.
    dists: (H, W, K) the points' dtype: squared 2-D distance from the point's projection
        to the pixel centre, pixels²; -1 where empty.
    radius: the splat radius used, pixels: a float, or (N,) one per point.

    ``zbuf`` carries gradients to the points' z, ``dists`` to their projection (x, y and,
    through the perspective division, z); ``idx`` none.
    """

    idx: torch.Tensor
    zbuf: torch.Tensor
    dists: torch.Tensor
    radius: float | torch.Tensor


def splat_radius(points: torch.Tensor, camera: Camera, spacing_mm: float | None = None,
                 scale: float = 1.0, min_radius: float = 0.75, max_fraction: float = 0.1) -> torch.Tensor:
    """Per-point splat radii (pixels) that close the holes between neighbouring points.

    points: (N, 3) camera frame, mm (gradients ignored).
    spacing_mm: the cloud's mean sampling spacing, mm (:func:`point_spacing`); None:
        computed from ``points``. Compute it once on the preop cloud and pass it in when
        rendering the same cloud repeatedly: it does not change with the pose.
    Returns (N,), the points' dtype: ``max(scale * spacing_mm * f / z, min_radius)``, capped at
    ``max_fraction`` of the image's longer side (a point that an optimisation step throws
    next to the camera plane would otherwise splat a window of millions of pixels),
    f = max(fx, fy): the mean spacing projected at each point's own depth, so near parts
    of the surface get wider splats than far ones (one radius for all either leaves holes
    near the camera, where the occluded back of the liver then shows through, or blurs
    the far parts).

    Why these defaults: with r = 1 x the projected mean spacing an even sampling leaves no
    pixel uncovered and a random one leaves a fraction ~exp(-pi) = 4 % of holes; wider
    splats close those too but bias the front-most depth towards the camera (by ~r x the
    depth slope per pixel) and grow the silhouette (by ~r/sqrt(2)), which measured worse
    on synthetic livers (IoU against the ray cast, 6k-200k points, 160-320 px wide).
    ``min_radius`` = 0.75 px: when the cloud is denser than the pixels, every pixel
    centre must still be reached (a pixel's corner is 0.71 px from its centre).
    """
    pts = points.detach()
    if spacing_mm is None:
        spacing_mm = point_spacing(pts)
    z = pts[:, 2].clamp(min=1e-6)
    cap = max(max_fraction * max(camera.width, camera.height), min_radius)
    return (scale * float(spacing_mm) * max(camera.fx, camera.fy) / z).clamp(min=min_radius, max=cap)


def point_spacing(points, k: int = 8) -> float:
    """Mean sampling spacing of a surface cloud, mm: sqrt of the surface area per point.

    points: (N, 3) mm, N > k. The disk reaching a point's k-th neighbour (radius r_k)
    holds about k points, so a point owns ``pi r_k² / k`` of surface; the spacing is the
    median over points of ``r_k sqrt(pi / k)``. For a regular grid of pitch s this gives
    0.89 s; unlike the nearest-neighbour distance it does not shrink for random (clumpy)
    samplings, whose holes are as wide as their mean spacing.
    """
    from scipy.spatial import cKDTree

    p = points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else np.asarray(points)
    p = np.asarray(p, dtype=np.float64)
    if len(p) <= k:
        raise ValueError(f"point_spacing needs more than {k} points, got {len(p)}")
    rk = cKDTree(p).query(p, k=k + 1)[0][:, k]
    return float(np.median(rk) * np.sqrt(np.pi / k))


def rasterize_points(points: torch.Tensor, camera: Camera, radius: float | torch.Tensor | None = None,
                     points_per_pixel: int = 16) -> PointFragments:
    """Rasterize a point cloud into ``camera``'s image, PyTorch3D style.

    points: (N, 3) float32 or float64, camera frame, mm.
    camera: intrinsics; the image is (camera.height, camera.width) (pass
        ``camera.resized(w, h)`` for a working resolution).
    radius: splat radius in *pixels* of this image: a float, or an (N,) tensor with one
        radius per point (no gradient; as PyTorch3D). A point covers the pixels whose
        centre is strictly closer than its radius to its projection, ``d² < r²``
        evaluated in the points' dtype. None: :func:`splat_radius` of the points.
    points_per_pixel: K, the number of nearest-in-z points kept per pixel.
    Returns :class:`PointFragments` with (H, W, K) tensors.

    Each point is splatted into the square window of pixels its radius can reach; the
    candidates are made in z order, brought into (pixel, z) order by one stable sort by
    pixel, and written once into their slot. No Python loop over points or pixels. Ties
    in z are broken by point index.
    """
    return rasterize_compact(points, camera, radius, points_per_pixel).dense(int(points_per_pixel))


def rasterize_compact(points: torch.Tensor, camera: Camera, radius: float | torch.Tensor | None = None,
                      points_per_pixel: int = 16) -> "CompactFragments":
    """:func:`rasterize_points`' fragments at the covered pixels only (:class:`CompactFragments`):
    the same arguments, checks and values, without the (H, W, K) buffers."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError("points must be a floating-point tensor")
    k = int(points_per_pixel)
    if k < 1:
        raise ValueError("points_per_pixel must be >= 1")
    dtype, device = points.dtype, points.device
    if radius is None:
        radius = splat_radius(points, camera)
    if isinstance(radius, torch.Tensor):
        radius = radius.detach().to(dtype=dtype, device=device)
        if radius.numel() == 1:
            radius = radius.reshape(()).expand(len(points))
        if radius.shape != (len(points),):
            raise ValueError(f"radius must be a float or ({len(points)},), got {tuple(radius.shape)}")
        if not bool((radius > 0).all()):
            raise ValueError("radius must be > 0 pixels")
    else:
        if not float(radius) > 0:
            raise ValueError(f"radius must be > 0 pixels, got {radius}")
        radius = float(radius)
    return _compact(points, camera, radius, k)


class CompactFragments:
    """:class:`PointFragments` of the covered pixels only (the rasterizer's own layout).

    pixels: (P,) int64 flat indices ``v * W + u`` of the pixels some point covers, increasing.
    idx, zbuf, dists: (P, K'), as PointFragments' (H, W, K) at those pixels, K' <= K the
    most fragments any pixel holds (the slots beyond are empty in the dense layout).
    radius: as PointFragments'. size: (H, W). r2: (P, K') squared radius per slot, -1
    where empty, with per-point radii (else None). front: (P,) z of each pixel's front-most
    fragment, mm. ``idx`` and ``zbuf`` are built when first read.

    The compositing functions (:func:`soft_silhouette`, :func:`front_depth`,
    :func:`alpha_depth`, :func:`splat_alpha`) work on the last axis, so they take these
    too and give (P,) values; :meth:`image` puts them into the (H, W) image. On a liver
    that covers half the image this is less than half the work of the dense (H, W, K)
    layout, with the same values bit for bit: each pixel's slots are the same numbers in
    the same order, and the slots left out are transparent.
    """

    def __init__(self, pixels, dists, r2, radius, size, slot, points_index, z, front):
        self.pixels, self.dists, self.r2, self.radius, self.size = pixels, dists, r2, radius, size
        self._slot, self._pt, self._z, self.front = slot, points_index, z, front
        self._idx = self._zbuf = None

    def _spread(self, values, fill):
        shape = self.dists.shape
        return torch.full((shape[0] * shape[1],), fill, dtype=values.dtype, device=values.device).index_copy_(
            0, self._slot, values).view(shape)

    @property
    def idx(self) -> torch.Tensor:
        if self._idx is None:
            self._idx = self._spread(self._pt, -1)
        return self._idx

    @property
    def zbuf(self) -> torch.Tensor:
        if self._zbuf is None:
            self._zbuf = self._spread(torch.index_select(self._z, 0, self._pt), -1.0)
        return self._zbuf

    def image(self, rows: torch.Tensor) -> torch.Tensor:
        """(H, W) image with per-pixel values ``rows`` (P,) at the covered pixels, 0 elsewhere."""
        h, w = self.size
        return torch.zeros(h * w, dtype=rows.dtype, device=rows.device).index_copy(0, self.pixels, rows).view(h, w)

    def dense(self, k: int | None = None) -> PointFragments:
        """The (H, W, K) :class:`PointFragments` (K = ``k``, at least the columns held)."""
        (h, w), kk = self.size, self.dists.shape[1]
        k = max(kk, k or kk)

        def spread(x, fill):
            if kk < k:
                x = torch.cat([x, torch.full((len(x), k - kk), fill, dtype=x.dtype, device=x.device)], 1)
            return torch.full((h * w, k), fill, dtype=x.dtype, device=x.device).index_copy_(0, self.pixels, x)

        return PointFragments(spread(self.idx, -1).view(h, w, k), spread(self.zbuf, -1.0).view(h, w, k),
                              spread(self.dists, -1.0).view(h, w, k), self.radius)


def _compact(points: torch.Tensor, camera: Camera, radius, k: int) -> CompactFragments:
    """The fragments of :func:`rasterize_points` (its checks done) at the covered pixels."""
    h, w = camera.height, camera.width
    dtype, device = points.dtype, points.device
    if isinstance(radius, torch.Tensor):
        rad = radius
    else:
        rad = torch.full((len(points),), radius, dtype=dtype, device=device)
    uv, z = project(points, camera)
    pix, pt, rank, counts = _fragment_slots(uv.detach().cpu().numpy(), z.detach().cpu().numpy(),
                                            rad.cpu().numpy(), h, w, k)
    # Rows: the covered pixels in increasing order. Columns: as many as the fullest pixel
    # needs (K at most); the missing ones are empty slots, which the compositing treats as
    # transparent, so no value changes.
    pixels = np.flatnonzero(counts)
    k = int(min(k, counts.max())) if len(pixels) else 1
    row_of = np.zeros(h * w, np.int64)
    row_of[pixels] = np.arange(len(pixels)) * k
    slot_np = row_of[pix] + rank
    # The differentiable part: gather the kept points once and recompute exactly the d²
    # that selected them (same operations, same dtype). index_select / index_copy_ rather
    # than advanced indexing: same values, several times faster on CPU, both ways.
    pt_t = torch.from_numpy(pt).to(device)
    slot = torch.from_numpy(slot_np).to(device)
    cols, rows = _pixel_centres(h, w, uv.dtype)
    du = torch.index_select(uv[:, 0], 0, pt_t) - torch.from_numpy(cols[pix]).to(device)
    dv = torch.index_select(uv[:, 1], 0, pt_t) - torch.from_numpy(rows[pix]).to(device)
    size = len(pixels) * k
    shape = (len(pixels), k)
    # Written in place into fresh buffers (no clone); autograd records index_copy_.
    dists = torch.full((size,), -1.0, dtype=dtype, device=device).index_copy_(0, slot, du * du + dv * dv)
    r2 = None
    if isinstance(radius, torch.Tensor):
        r2 = torch.full((size,), -1.0, dtype=dtype, device=device).index_copy_(
            0, slot, torch.index_select(radius * radius, 0, pt_t)).view(shape)
    front = torch.index_select(z, 0, torch.from_numpy(pt[rank == 0]).to(device))
    return CompactFragments(torch.from_numpy(pixels).to(device), dists.view(shape), r2, radius, (h, w), slot,
                            pt_t, z, front)


@functools.lru_cache(maxsize=16)
def _pixel_centres(h: int, w: int, dtype: torch.dtype) -> tuple[np.ndarray, np.ndarray]:
    """(h w,) column u and row v of each flat pixel index, in the points' dtype (exact:
    small integers)."""
    np_dtype = torch.empty(0, dtype=dtype).numpy().dtype
    flat = np.arange(h * w)
    return (flat % w).astype(np_dtype), (flat // w).astype(np_dtype)


# Above this many window sizes the z-ordered points are cut into this many equal chunks
# instead (radii that do not follow depth); each chunk is padded to its largest window.
_MAX_CHUNKS = 16


def _fragment_slots(uv: np.ndarray, z: np.ndarray, rad: np.ndarray, h: int, w: int, k: int):
    """The kept (pixel, point, rank) triples, ordered by (pixel, z, point index).

    uv: (N, 2) projections, z: (N,), rad: (N,) radii in pixels, all of the points' dtype.
    Returns three (M,) int64: flat pixel index v w + u, point index, rank (< k) in the
    pixel's z order; and (h w,) int64 candidates per pixel (before the cap at k).

    numpy, not torch: this part has no gradient, and numpy's nonzero, its radix sort of
    small integers and its small-array ops are several times faster here; it runs on
    one thread, so it is deterministic.
    """
    dtype = uv.dtype
    u, v = uv[:, 0], uv[:, 1]
    empty = np.zeros(0, np.int64)
    if h * w >= 2**31:
        raise ValueError("image too large for the rasterizer's int32 pixel indices")
    # Square windows of side S = ceil(2 r') + 1 from floor(u - r'), r' = r (1 + slack): they
    # hold every pixel centre within r' of the projection, so float rounding never drops a
    # pixel the exact d² < r² test accepts.
    with np.errstate(invalid="ignore", over="ignore"):
        rs = rad.astype(np.float64) * (1.0 + _WINDOW_SLACK)
        u0 = np.floor(u.astype(np.float64) - rs)
        v0 = np.floor(v.astype(np.float64) - rs)
        side = np.ceil(2.0 * rs) + 1.0
        ok = (z > 0) & np.isfinite(u) & np.isfinite(v) & np.isfinite(z)
        ok &= (u0 + side > 0) & (u0 < w) & (v0 + side > 0) & (v0 < h)
    cand = np.flatnonzero(ok)
    if len(cand) == 0:
        return empty, empty, empty, np.zeros(h * w, np.int64)
    # z order, ties by index. Radii from splat_radius fall with z, so runs of equal window
    # size are long and few: each run is one dense (P, S, S) block, and the concatenated
    # candidates stay in z order.
    order = cand[np.argsort(z[cand], kind="stable")]
    side_o = side[order].astype(np.int64)
    cuts = np.flatnonzero(np.diff(side_o)) + 1
    if len(cuts) >= _MAX_CHUNKS:
        cuts = np.linspace(0, len(order), _MAX_CHUNKS + 1).astype(np.int64)[1:-1]
    bounds = np.concatenate([[0], cuts, [len(order)]])
    r2 = rad * rad
    inf = np.array(np.inf, dtype)
    pix_parts, pt_parts = [], []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if hi <= lo:
            continue
        g = order[lo:hi]
        s = int(side_o[lo:hi].max())
        ar = np.arange(s, dtype=np.int32)
        # int32 blocks: half the memory traffic of int64 (h w < 2^31 is checked above).
        cu = u0[g].astype(np.int32)[:, None, None] + ar[None, None, :]
        cv = v0[g].astype(np.int32)[:, None, None] + ar[None, :, None]
        du = u[g][:, None, None] - cu.astype(dtype)
        dv = v[g][:, None, None] - cv.astype(dtype)
        # Out-of-image cells get an infinite distance on the thin (P, 1, S) / (P, S, 1)
        # factors rather than a mask over the whole block.
        du2 = np.where((cu >= 0) & (cu < w), du * du, inf)
        dv2 = np.where((cv >= 0) & (cv < h), dv * dv, inf)
        inside = (du2 + dv2 < r2[g][:, None, None]).reshape(len(g), -1)
        pix_parts.append((cv * w + cu).reshape(-1)[np.flatnonzero(inside)])
        pt_parts.append(np.repeat(g, np.count_nonzero(inside, axis=1)))
    pix = np.concatenate(pix_parts).astype(np.int64)
    pt = np.concatenate(pt_parts)
    if len(pix) == 0:
        return empty, empty, empty, np.zeros(h * w, np.int64)
    n_pix = h * w
    # A stable sort by pixel keeps the z order within each pixel. numpy radix-sorts
    # 16-bit keys; beyond, torch's stable integer sort beats numpy's.
    if n_pix <= 2**16:
        perm = np.argsort(pix.astype(np.uint16), kind="stable")
    else:
        perm = torch.sort(torch.from_numpy(pix.astype(np.int32)), stable=True).indices.numpy()
    # One gather of (pixel, point) packed in one integer instead of two (32 bits when both
    # fit in 16: half the memory traffic).
    if n_pix <= 2**16 and len(uv) <= 2**16:
        packed = ((pix.astype(np.uint32) << 16) | pt.astype(np.uint32))[perm]
        pix, pt = (packed >> 16).astype(np.int64), (packed & 0xFFFF).astype(np.int64)
    else:
        packed = ((pix << 32) | pt)[perm]
        pix, pt = packed >> 32, packed & 0xFFFFFFFF
    counts = np.bincount(pix, minlength=n_pix)
    rank = np.arange(len(pix)) - (np.cumsum(counts) - counts)[pix]
    if counts.max() > k:
        keep = rank < k
        pix, pt, rank = pix[keep], pt[keep], rank[keep]
    return pix, pt, rank, counts


# ---------------------------------------------------------------- compositing

def _fragment_r2(fragments: PointFragments) -> torch.Tensor | float:
    """Squared splat radius of each fragment: a float, or (..., K) gathered per point."""
    r = fragments.radius
    if not isinstance(r, torch.Tensor):
        return r * r
    idx = fragments.idx
    return torch.index_select(r * r, 0, idx.clamp(min=0).reshape(-1)).view(idx.shape)


def splat_alpha(fragments: PointFragments) -> torch.Tensor:
    """(H, W, K) opacity of each fragment, ``alpha = 1 - d²/r²`` in (0, 1], 0 where empty
    (PyTorch3D's point-renderer weights)."""
    a = (1.0 - fragments.dists / _fragment_r2(fragments)).clamp(0.0, 1.0)
    return a.masked_fill(fragments.idx < 0, 0.0)


def _transmittance(alpha: torch.Tensor) -> torch.Tensor:
    """(H, W, K + 1): T_k = prod_{j<k} (1 - alpha_j), T_0 = 1."""
    t = torch.cumprod(1.0 - alpha, dim=-1)
    return torch.cat([torch.ones_like(t[..., :1]), t], dim=-1)


class _SoftSilhouette(torch.autograd.Function):
    """S = 1 - prod_k (1 - alpha_k(d_k)) with a hand-written backward.

    The same function as composing :func:`splat_alpha` with ``torch.prod``, but the
    autograd chain of that composition (clamp, masked_fill, prod with its zero checks)
    costs about twice the forward on CPU; here the backward is a few dense ops.
    dS/dd_k = -prod_{j != k} (1 - alpha_j) / r_k² on filled slots. Filled fragments have
    0 <= d < r², so the clamp in alpha never binds for them and contributes no term.
    """

    @staticmethod
    def forward(ctx, dists, idx, r2):
        filled = idx >= 0
        a = (1.0 - dists / r2).clamp_(0.0, 1.0).masked_fill_(~filled, 0.0)
        om = 1.0 - a
        ctx.save_for_backward(om, filled, r2 if isinstance(r2, torch.Tensor) else None)
        ctx.r2 = r2
        return 1.0 - torch.prod(om, dim=-1)

    @staticmethod
    def backward(ctx, grad):
        om, filled, r2t = ctx.saved_tensors
        r2 = r2t if r2t is not None else ctx.r2
        # prod_{j != k} from exclusive prefix and suffix products: exact even when some
        # 1 - alpha_j is 0 (a point exactly on the pixel centre).
        ones = torch.ones_like(om[..., :1])
        before = torch.cat([ones, torch.cumprod(om[..., :-1], dim=-1)], dim=-1)
        after = torch.cat([torch.cumprod(om[..., 1:].flip(-1), dim=-1).flip(-1), ones], dim=-1)
        g = (before * after).mul_(grad[..., None]).div_(r2).neg_().masked_fill_(~filled, 0.0)
        return g, None, None


class _CompactSilhouette(torch.autograd.Function):
    """:class:`_SoftSilhouette` on the rasterizer's own compact buffers, whose empty slots
    hold d = -1 and r² = -1: their alpha is 1 - (-1)/(-1) = 0 exactly, so no mask is
    needed, and the gradient they get is never read (the buffers' empty slots are
    constants; only the filled ones reach the points). Same values, bit for bit."""

    @staticmethod
    def forward(ctx, dists, r2):
        om = 1.0 - (1.0 - dists / r2).clamp_(0.0, 1.0)
        ctx.save_for_backward(om, r2)
        return 1.0 - torch.prod(om, dim=-1)

    @staticmethod
    def backward(ctx, grad):
        om, r2 = ctx.saved_tensors
        ones = torch.ones_like(om[..., :1])
        before = torch.cat([ones, torch.cumprod(om[..., :-1], dim=-1)], dim=-1)
        after = torch.cat([torch.cumprod(om[..., 1:].flip(-1), dim=-1).flip(-1), ones], dim=-1)
        return (before * after).mul_(grad[..., None]).div_(r2).neg_(), None


def soft_silhouette(fragments: PointFragments) -> torch.Tensor:
    """(H, W) soft silhouette ``S = 1 - prod_k (1 - alpha_k)`` in [0, 1]; 0 on empty pixels
    ((P,) at the covered pixels for :class:`CompactFragments`).

    Gradient to ``fragments.dists`` (hence to the points' projections), none to the radius.
    """
    if getattr(fragments, "r2", None) is not None:
        return _CompactSilhouette.apply(fragments.dists, fragments.r2)
    return _SoftSilhouette.apply(fragments.dists, fragments.idx, _fragment_r2(fragments))


def front_depth(fragments: PointFragments) -> torch.Tensor:
    """(H, W) z of the front-most fragment, mm; 0 on empty pixels. Gradient to that point's z.
    ((P,) at the covered pixels for :class:`CompactFragments`.)"""
    if isinstance(fragments, CompactFragments):
        return fragments.front
    z = fragments.zbuf[..., 0]
    return torch.where(fragments.idx[..., 0] >= 0, z, torch.zeros_like(z))


def alpha_depth(fragments: PointFragments) -> torch.Tensor:
    """(H, W) alpha-composited z, mm: ``sum_k w_k z_k / sum_k w_k`` with the compositing
    weights ``w_k = alpha_k T_k``; 0 on empty pixels.

    Normalised by ``sum_k w_k = S`` (the silhouette), so it is a depth and not PyTorch3D's
    raw composite over a black background, which would pull edge pixels towards z = 0.
    """
    alpha = splat_alpha(fragments)
    wk = alpha * _transmittance(alpha)[..., :-1]
    s = wk.sum(-1)
    num = (wk * torch.where(fragments.idx >= 0, fragments.zbuf, torch.zeros_like(fragments.zbuf))).sum(-1)
    covered = s > 0
    # Divide by 1 off the silhouette so that no inf/NaN reaches the gradient through where().
    return torch.where(covered, num / torch.where(covered, s, torch.ones_like(s)), torch.zeros_like(s))


def render_points(points: torch.Tensor, camera: Camera, radius: float | torch.Tensor | None = None,
                  points_per_pixel: int = 16, depth: str = "front"
                  ) -> tuple[torch.Tensor, torch.Tensor, CompactFragments]:
    """Rasterize and composite: (silhouette (H, W) in [0, 1], depth (H, W) mm, fragments
    at the covered pixels, :class:`CompactFragments`; ``.dense()`` gives PointFragments).

    points: (N, 3) camera frame, mm. radius: pixels, float or (N,) (None: :func:`splat_radius`).
    depth: "front" (:func:`front_depth`, the default and what the losses use) or "alpha"
    (:func:`alpha_depth`).

    Why front-most depth for the losses: the visible domain V_v must lie on the *visible*
    surface. The front-most fragment is a point of that surface, so its z is the surface's
    depth up to the splat footprint. The alpha composite mixes in fragments behind it
    wherever the front splats leave some transmittance (sparse areas, silhouette rims,
    folds), so its depth is pulled deeper, onto occluded surfaces. The silhouette already
    carries the soft, x/y gradient; the depth is there to carry z.
    """
    if depth not in DEPTH_MODES:
        raise ValueError(f"unknown depth mode {depth!r}; choose from {', '.join(DEPTH_MODES)}")
    frags = rasterize_compact(points, camera, radius, points_per_pixel)
    d = front_depth(frags) if depth == "front" else alpha_depth(frags)
    return frags.image(soft_silhouette(frags)), frags.image(d), frags


# ---------------------------------------------------------------- masks and the visible domain

def downsample_mask(mask, size: tuple[int, int]):
    """Area-average a mask to a working resolution.

    mask: (H, W) bool / uint8 (non-zero = set) / float in [0, 1], numpy or torch.
    size: (h, w) with h <= H and w <= W. Returns (h, w) float32 coverage fractions in
    [0, 1], numpy or torch like the input. Pixel *edges* stay aligned, as in
    :meth:`Camera.resized` (OpenCV ``INTER_AREA`` computes exact fractional overlaps).
    """
    import cv2

    is_t = isinstance(mask, torch.Tensor)
    m = mask.detach().cpu().numpy() if is_t else np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {m.shape}")
    m = (m != 0).astype(np.float32) if m.dtype == bool or np.issubdtype(m.dtype, np.integer) \
        else m.astype(np.float32)
    h, w = int(size[0]), int(size[1])
    if h > m.shape[0] or w > m.shape[1]:
        raise ValueError(f"downsample_mask only shrinks: {m.shape} -> {(h, w)}")
    out = m if (h, w) == m.shape else cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA)
    out = np.clip(out, 0.0, 1.0)
    return torch.from_numpy(np.ascontiguousarray(out)) if is_t else out


def _as_bool(x, threshold: float, shape) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        a = np.asarray(x)
        x = torch.as_tensor(a if a.flags.writeable else a.copy())  # e.g. a memoised ray cast
    t = x
    t = t.detach()
    if t.shape != shape:
        raise ValueError(f"expected an image of shape {tuple(shape)}, got {tuple(t.shape)}")
    return t if t.dtype == torch.bool else t.to(torch.float64) >= threshold


def visible_domain(depth: torch.Tensor, silhouette: torch.Tensor | None, mask, camera: Camera,
                   gate: bool = True, cap: int = 5000, valid=None,
                   min_silhouette: float = 0.0) -> torch.Tensor:
    """Back-project the rendered visible surface: V_v, (P, 3) camera frame, mm, P <= cap.

    depth: (H, W) rendered depth D, mm, 0 = nothing rendered (:func:`front_depth`).
    silhouette: (H, W) soft silhouette S, or None. With ``min_silhouette`` > 0, pixels
        with S <= min_silhouette are left out too (trims the splat rim); the default 0
        keeps the paper's set exactly (S > 0 wherever D > 0).
    mask: (H, W) liver mask M at the same size: bool, uint8 (non-zero = set), or float
        coverage (>= 0.5 counts as set, e.g. from :func:`downsample_mask`).
    gate: True: U_v = {D > 0 and M = 1} (the paper). False: U_v = {D > 0}, the paper's
        "without gate" ablation; ``mask`` is then unused and may be None.
    cap: at most this many points, taken at evenly spaced positions of the row-major
        pixel order (deterministic, as :func:`v2r.metrics.visible_points`).
    valid: (H, W) bool or float (>= 0.5 counts as valid), or None: pixels where it is
        False are excluded (the case's ignore mask).

    Pixel (u, v) with depth z goes to ((u - cx) z / fx, (v - cy) z / fy, z): differentiable
    through ``depth`` only; the pixel set itself carries no gradient.
    """
    shape = depth.shape
    if depth.ndim != 2 or shape != (camera.height, camera.width):
        raise ValueError(f"depth must be (H, W) = {(camera.height, camera.width)}, got {tuple(shape)}")
    keep = depth.detach() > 0
    if silhouette is not None and min_silhouette > 0:
        keep &= silhouette.detach().reshape(shape) > min_silhouette
    if gate:
        if mask is None:
            raise ValueError("gate=True needs the mask")
        keep &= _as_bool(mask, 0.5, shape).to(keep.device)
    if valid is not None:
        keep &= _as_bool(valid, 0.5, shape).to(keep.device)
    flat = torch.nonzero(keep.reshape(-1)).squeeze(1)
    if len(flat) > cap:
        sel = np.linspace(0, len(flat) - 1, int(cap)).astype(np.int64)
        flat = flat[torch.from_numpy(sel).to(flat.device)]
    z = depth.reshape(-1)[flat]
    uu = (flat % camera.width).to(depth.dtype)
    vv = (flat // camera.width).to(depth.dtype)
    return torch.stack([(uu - camera.cx) * z / camera.fx, (vv - camera.cy) * z / camera.fy, z], -1)
