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

Conventions are those of :mod:`v2r.geometry.camera`: pixel (u, v) = (column, row), the centre
of pixel index (u, v) is at image coordinates (u, v); camera frame x right, y down,
z forward; lengths in mm. Images are (H, W) = (camera.height, camera.width): render at
a working resolution by passing ``camera.resized(w, h)`` and compare against masks
brought to the same size with :func:`downsample_mask`.

Speed (CPU): the discrete part of the rasterizer (which point lands in which slot) has
no gradient and runs in numpy, where nonzero, sorting and small integer ops are several
times faster than torch's: each fragment is one integer key (pixel, z rank), so one sort
orders them all. The soft silhouette of :func:`render_points` is one autograd Function
from the projections to the pixels with a hand-written backward (numpy, plus torch's
products and index_add_, so that it rounds as the dense path does); ``dists`` and the other
(P, K') buffers are built only when read. ``benchmarks/render.py`` times it (``--base REV``
against an older revision); the figures are in the README (``## Rendering``).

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

from ..geometry.camera import Camera, project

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
    fragment, mm. ``idx``, ``zbuf``, ``dists`` and ``r2`` are built when first read:
    :func:`soft_silhouette` and :func:`front_depth` need none of them.

    The compositing functions (:func:`soft_silhouette`, :func:`front_depth`,
    :func:`alpha_depth`, :func:`splat_alpha`) work on the last axis, so they take these
    too and give (P,) values; :meth:`image` puts them into the (H, W) image. On a liver
    that covers half the image this is less than half the work of the dense (H, W, K)
    layout, with the same values bit for bit: each pixel's slots are the same numbers in
    the same order, and the slots left out are transparent.
    """

    def __init__(self, slots: "_Slots", uv: torch.Tensor, z: torch.Tensor, radius, size, front):
        self.radius, self.size, self.front = radius, size, front
        self._s, self._uv, self._z = slots, uv, z
        device = uv.device
        self.pixels = torch.from_numpy(slots.pixels).to(device)
        self._pt = torch.from_numpy(slots.pt).to(device)
        self._idx = self._zbuf = self._dists = self._r2 = self._slot_t = None

    @property
    def _slot(self) -> torch.Tensor:
        """(M,) int64 flat (P, K') slot of each kept fragment."""
        if self._slot_t is None:
            self._slot_t = torch.from_numpy(self._s.slot).to(self._uv.device)
        return self._slot_t

    def _spread(self, values, fill):
        shape = (len(self._s.pixels), self._s.k)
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

    @property
    def dists(self) -> torch.Tensor:
        if self._dists is None:
            # Recomputed exactly as the rasterizer's test did (same operations, same dtype),
            # differentiable; index_select / index_copy_ rather than advanced indexing: same
            # values, several times faster on CPU, both ways.
            uv, device = self._uv, self._uv.device
            centre = np.take(_pixel_centres(*self.size, uv.dtype), self._s.pix, axis=0)
            du = torch.index_select(uv[:, 0], 0, self._pt) - torch.from_numpy(centre[:, 0]).to(device)
            dv = torch.index_select(uv[:, 1], 0, self._pt) - torch.from_numpy(centre[:, 1]).to(device)
            self._dists = self._spread(du * du + dv * dv, -1.0)
        return self._dists

    @property
    def r2(self) -> torch.Tensor | None:
        if self._r2 is None and isinstance(self.radius, torch.Tensor):
            self._r2 = self._spread(torch.from_numpy(self._s.r2).to(self._uv.device), -1.0)
        return self._r2

    def image(self, rows: torch.Tensor) -> torch.Tensor:
        """(H, W) image with per-pixel values ``rows`` (P,) at the covered pixels, 0 elsewhere."""
        h, w = self.size
        return torch.zeros(h * w, dtype=rows.dtype, device=rows.device).index_copy(0, self.pixels, rows).view(h, w)

    def dense(self, k: int | None = None) -> PointFragments:
        """The (H, W, K) :class:`PointFragments` (K = ``k``, at least the columns held)."""
        (h, w), kk = self.size, self._s.k
        k = max(kk, k or kk)

        def spread(x, fill):
            if kk < k:
                x = torch.cat([x, torch.full((len(x), k - kk), fill, dtype=x.dtype, device=x.device)], 1)
            return torch.full((h * w, k), fill, dtype=x.dtype, device=x.device).index_copy_(0, self.pixels, x)

        return PointFragments(spread(self.idx, -1).view(h, w, k), spread(self.zbuf, -1.0).view(h, w, k),
                              spread(self.dists, -1.0).view(h, w, k), self.radius)


class _Slots(NamedTuple):
    """The discrete part of the rasterizer's output (numpy, no gradient): the kept fragments
    in (pixel, z, point index) order, and what the soft silhouette needs of them.

    pixels: (P,) int64 covered pixels, increasing. k: K', the slots per pixel (the fullest
    pixel's count, at most K). pix, pt, slot: (M,) int64 flat pixel index, point index and
    flat (P, K') slot ``row K' + rank`` of each kept fragment (rank: in the pixel's z order).
    duv: (2, M) the points' dtype: the fragment's projection minus its pixel centre, u and v
    (rows, so that numpy's loops run along the fragments). r2: (M,) the squared splat
    radius the silhouette divides by.
    """

    pixels: np.ndarray
    k: int
    pix: np.ndarray
    pt: np.ndarray
    slot: np.ndarray
    duv: np.ndarray
    r2: np.ndarray


def _compact(points: torch.Tensor, camera: Camera, radius, k: int) -> CompactFragments:
    """The fragments of :func:`rasterize_points` (its checks done) at the covered pixels."""
    h, w = camera.height, camera.width
    dtype, device = points.dtype, points.device
    if isinstance(radius, torch.Tensor):
        rad = radius.cpu().numpy()
    else:
        rad = np.full(len(points), radius, dtype=torch.empty(0, dtype=dtype).numpy().dtype)
    uv, z = project(points, camera)
    uv_np = uv.detach().cpu().numpy()
    pixels, kk, pix, pt, slot, front_pt = _fragment_slots(uv_np, z.detach().cpu().numpy(), rad, h, w, k)
    # The silhouette's inputs, as the dense path computes them (same operations, same dtype):
    # d² = du² + dv² is the number the membership test compared, r² that of the radius.
    # (np.take of rows: one gather for u and v, several times faster than fancy indexing.)
    duv = np.take(uv_np, pt, axis=0)
    duv -= np.take(_pixel_centres(h, w, uv.dtype), pix, axis=0)
    duv = np.ascontiguousarray(duv.T)
    # Per-point radii: r * r in the points' dtype (as the test); one radius: the Python
    # float r * r, rounded once to the points' dtype (as torch divides by a float).
    r2 = np.take(rad * rad, pt) if isinstance(radius, torch.Tensor) else np.full(len(pt), radius * radius, uv_np.dtype)
    front = torch.index_select(z, 0, torch.from_numpy(front_pt).to(device))
    return CompactFragments(_Slots(pixels, kk, pix, pt, slot, duv, r2), uv, z, radius, (h, w), front)


@functools.lru_cache(maxsize=16)
def _pixel_centres(h: int, w: int, dtype: torch.dtype) -> np.ndarray:
    """(h w, 2) column u and row v of each flat pixel index, in the points' dtype (exact:
    small integers)."""
    np_dtype = torch.empty(0, dtype=dtype).numpy().dtype
    flat = np.arange(h * w)
    return np.stack([flat % w, flat // w], 1).astype(np_dtype)


# Above this many window sizes the z-ordered points are cut into this many equal chunks
# instead (radii that do not follow depth); each chunk is padded to its largest window.
_MAX_CHUNKS = 16


def _z_order(z: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """``cand`` (C,) int64 sorted by (z, index); z > 0 and finite there.

    float32: one unstable sort of (z bits, index) packed in 64 bits — positive floats
    order as their bit patterns, and the packed keys are unique — 5x faster than numpy's
    stable argsort of the floats."""
    if z.dtype == np.float32:
        key = (z[cand].view(np.uint32).astype(np.uint64) << np.uint64(32)) | cand.astype(np.uint64)
        key.sort()
        return (key & np.uint64(0xFFFFFFFF)).astype(np.int64)
    return cand[np.argsort(z[cand], kind="stable")]


def _fragment_slots(uv: np.ndarray, z: np.ndarray, rad: np.ndarray, h: int, w: int, k: int):
    """The kept fragments, ordered by (pixel, z, point index).

    uv: (N, 2) projections, z: (N,), rad: (N,) radii in pixels, all of the points' dtype.
    Returns (P,) int64 the covered pixels, increasing; K' the slots per pixel (the fullest
    pixel's count, at most k); three (M,) int64: each kept fragment's flat pixel index
    v w + u, point index and flat slot ``row K' + rank`` (row: of its pixel in the covered
    pixels; rank < K': in the pixel's z order); and (P,) int64 each pixel's front-most point.

    numpy, not torch: this part has no gradient, and numpy's nonzero, its sorts and its
    small-array ops are several times faster here; it runs on one thread, so it is
    deterministic.
    """
    dtype = uv.dtype
    u, v = uv[:, 0], uv[:, 1]
    empty = np.zeros(0, np.int64)
    if h * w >= 2**31:
        raise ValueError("image too large for the rasterizer's int32 pixel indices")
    # Square windows of side S = ceil(2 r') from floor(u - r') + 1, r' = r (1 + slack): the
    # integers in the open interval (u - r', u + r'), so they hold every pixel centre within
    # r' of the projection and float rounding never drops a pixel the exact d² < r² test
    # accepts. (floor(u - r') itself lies r' or more away: it never passes the test.)
    with np.errstate(invalid="ignore", over="ignore"):
        rs = rad.astype(np.float64) * (1.0 + _WINDOW_SLACK)
        u0 = np.floor(u.astype(np.float64) - rs) + 1.0
        v0 = np.floor(v.astype(np.float64) - rs) + 1.0
        side = np.ceil(2.0 * rs)
        ok = (z > 0) & np.isfinite(u) & np.isfinite(v) & np.isfinite(z)
        ok &= (u0 + side > 0) & (u0 < w) & (v0 + side > 0) & (v0 < h)
    cand = np.flatnonzero(ok)
    if len(cand) == 0:
        return empty, 1, empty, empty, empty, empty
    # z order, ties by index. Radii from splat_radius fall with z, so runs of equal window
    # size are long and few: each run is one dense (S, S, P) block.
    order = _z_order(z, cand)
    n = len(order)
    side_o = side[order].astype(np.int64)
    cuts = np.flatnonzero(np.diff(side_o)) + 1
    if len(cuts) >= _MAX_CHUNKS:
        cuts = np.linspace(0, n, _MAX_CHUNKS + 1).astype(np.int64)[1:-1]
    bounds = np.concatenate([[0], cuts, [n]]).tolist()
    # Each fragment is one integer key (pixel << b) | z-rank: sorting the keys orders the
    # fragments by (pixel, z, index) at once, and a key is one add per window cell (the
    # point's base key plus the cell's offset; a window that starts off the image wraps
    # modulo 2^bits, harmless: the cells kept are in the image). 32 bits when they fit.
    b = max(int(n - 1).bit_length(), 1)
    kt = np.uint32 if b + int(h * w - 1).bit_length() <= 32 else np.uint64
    s_max = int(side_o.max())
    ar = np.arange(s_max, dtype=np.int32)[:, None]
    # The (S, P) factors of every block at once, the points in z order and innermost: numpy
    # then runs every op as long vector loops over the points (the window cells innermost
    # would make loops of 4-10 elements, about 10x slower). int32: half the traffic of int64
    # (h w < 2^31 is checked above). Out-of-image cells get an infinite distance on these
    # thin factors rather than a mask over the whole block.
    u0o, v0o = u0[order].astype(np.int32), v0[order].astype(np.int32)
    cu, cv = u0o + ar, v0o + ar
    du, dv = u[order] - cu.astype(dtype), v[order] - cv.astype(dtype)
    inf = np.array(np.inf, dtype)
    du2 = np.where((cu >= 0) & (cu < w), du * du, inf)
    dv2 = np.where((cv >= 0) & (cv < h), dv * dv, inf)
    r2o = (rad * rad)[order]
    base = (((v0o.astype(np.int64) * w + u0o) << b) + np.arange(n)).astype(kt)
    off = ((ar.astype(np.int64) * w + ar.T) << b).astype(kt)[:, :, None]
    parts = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if hi <= lo:
            continue
        s = int(side_o[lo:hi].max())
        inside = np.flatnonzero(dv2[:s, None, lo:hi] + du2[None, :s, lo:hi] < r2o[lo:hi])
        parts.append((off[:s, :s] + base[lo:hi]).reshape(-1)[inside])
    keys = np.concatenate(parts)
    if len(keys) == 0:
        return empty, 1, empty, empty, empty, empty
    # Unique keys: numpy's (vectorised, unstable) sort suffices and beats every stable sort.
    keys.sort()
    n_pix = h * w
    pix = (keys >> kt(b)).astype(np.int64)
    counts = np.bincount(pix, minlength=n_pix)
    start = np.cumsum(counts) - counts
    pixels = np.flatnonzero(counts)
    front = order[(keys[start[pixels]] & kt((1 << b) - 1)).astype(np.int64)]
    if counts.max() > k:
        keep = np.arange(len(keys)) < (start + k)[pix]
        keys, pix = keys[keep], pix[keep]
        counts = np.minimum(counts, k)
        start = np.cumsum(counts) - counts
    kk = int(counts.max())
    # slot = row K' + rank, rank = position - start of the pixel's run: one gather.
    row_base = np.zeros(n_pix, np.int64)
    row_base[pixels] = np.arange(len(pixels)) * kk
    slot = (row_base - start)[pix]
    slot += np.arange(len(keys))
    keys &= kt((1 << b) - 1)
    pt = order[keys.astype(np.int64)]
    return pixels, kk, pix, pt, slot, front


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
    """:class:`_SoftSilhouette` on the rasterizer's own fragments (:class:`_Slots`), straight
    from the projections: uv (N, 2) -> S (P,), with the same values and gradients bit for bit.

    Through the (P, K') ``dists`` buffer, autograd would run back through the buffer, the d²
    arithmetic and two gathers per view; here the discrete part stays in numpy and the
    backward is written out: dS/du_n = sum over n's fragments of dS/dd_k * 2 du_k, summed in
    the same order (index_add_ over the fragments in (pixel, z) order, as index_select's
    backward does). The products are torch's own ops on the same (P, K') numbers as the
    dense path's, so they round alike; only the fragments' values are gathered back.
    """

    @staticmethod
    def forward(ctx, uv, slots):
        grid = torch.from_numpy(_scatter(_one_minus_alpha(slots), slots.slot, len(slots.pixels), slots.k))
        ctx.slots, ctx.grid, ctx.n = slots, grid, len(uv)
        return (1.0 - torch.prod(grid, dim=-1)).to(uv.device)

    @staticmethod
    def backward(ctx, grad):
        s = ctx.slots
        # prod_{j != k} (1 - alpha_j) = exclusive prefix x exclusive suffix product (exact
        # even when some 1 - alpha_j is 0, a point exactly on the pixel centre), from
        # cumprods of each pixel's row between two 1s, [1, om_0, ..., om_K'-1, 1]: the same
        # products in the same order as the dense path's, so they round alike.
        padded = torch.nn.functional.pad(ctx.grid, (1, 1), value=1.0)
        before = torch.cumprod(padded, 1)[:, :-2]
        after = torch.cumprod(padded.flip(1), 1).flip(1)[:, 2:]
        g = np.take((before * after).mul_(grad.detach().cpu()[:, None]).numpy(), s.slot)
        g /= s.r2
        np.negative(g, out=g)
        # d(du * du)/d(du) as autograd has it: g du + g du (= 2 g du exactly).
        gduv = s.duv * g
        gduv *= 2
        device, dtype = grad.device, grad.dtype
        pt = torch.from_numpy(s.pt).to(device)
        out = torch.zeros((ctx.n, 2), dtype=dtype, device=device)
        for c in range(2):
            out[:, c].index_add_(0, pt, torch.from_numpy(gduv[c]).to(device))
        return out, None


def _scatter(values: np.ndarray, at: np.ndarray, p: int, k: int) -> np.ndarray:
    """(p, k) array of ones with ``values`` (M,) at the flat positions ``at`` (M,)."""
    out = np.ones(p * k, values.dtype)
    out[at] = values
    return out.reshape(p, k)


def _one_minus_alpha(s: "_Slots") -> np.ndarray:
    """(M,) 1 - alpha of each kept fragment, ``1 - (1 - d²/r²)`` as the dense path computes it
    (its clamp to [0, 1] never binds: kept fragments have 0 <= d² < r²)."""
    du, dv = s.duv
    # In place: the same operations in the same order, fewer (M,) temporaries.
    om = du * du
    om += dv * dv
    om /= s.r2
    one = om.dtype.type(1.0)
    np.subtract(one, om, out=om)
    return np.subtract(one, om, out=om)


def soft_silhouette(fragments: PointFragments) -> torch.Tensor:
    """(H, W) soft silhouette ``S = 1 - prod_k (1 - alpha_k)`` in [0, 1]; 0 on empty pixels
    ((P,) at the covered pixels for :class:`CompactFragments`).

    Gradient to ``fragments.dists`` (hence to the points' projections), none to the radius.
    """
    if isinstance(fragments, CompactFragments) and fragments._dists is None:
        return _CompactSilhouette.apply(fragments._uv, fragments._s)
    # (Compact fragments whose dists buffer already carries gradients, as alpha_depth built
    # it, go through it too: the two terms' gradients then add up per slot in one sum, as
    # on the dense path.)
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
        pixel order (deterministic, as :func:`v2r.evaluation.metrics.visible_points`).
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
