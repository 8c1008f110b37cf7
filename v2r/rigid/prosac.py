"""PROSAC (Chum & Matas 2005) for a similarity with bounded scale, on ranked matches.

Minimal samples of three correspondences are drawn from the best-ranked matches first,
from a pool that grows on PROSAC's schedule (the partners of each sample's first match
from among the matches pairwise compatible with it); each sample passes cheap
rotation-invariant pre-checks (edge lengths consistent with one scale inside the bounds,
normal angles, handedness) before Umeyama fits a hypothesis, and hypotheses are ranked by a weighted inlier score
over all matches. Everything is vectorised over samples; all randomness comes from the
``numpy.random.Generator`` passed in, so a seed fixes the result. Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.transform import rotation_angle_deg

SAMPLE_SIZE = 3


# ---------------------------------------------------------------- sampling schedule

def prosac_pool_sizes(n_matches: int, n_samples: int, ramp_samples: int, m: int = SAMPLE_SIZE) -> np.ndarray:
    """(n_samples,) int: the size n_t of the pool U_n (top-n matches) sample t is drawn from.

    PROSAC's growth function: T_n = ramp · C(n, m) / C(N, m) is the number of samples a
    uniform RANSAC on U_N would have drawn from U_n after ``ramp`` samples;
    T'_m = 1, T'_{n+1} = T'_n + ⌈T_{n+1} − T_n⌉. Sample t uses pool n_t = min{n : T'_n ≥ t};
    past T'_N it is N (plain RANSAC).
    """
    big_n = int(n_matches)
    if big_n < m:
        raise ValueError(f"need at least {m} matches, got {big_n}")
    n = np.arange(m, big_n + 1, dtype=np.float64)
    # C(n, m) / C(N, m) as a running product, exact enough in float64 for any N here.
    log_c = np.zeros_like(n)
    for i in range(m):
        log_c += np.log(n - i) - np.log(big_n - i)
    t_n = ramp_samples * np.exp(log_c)
    t_prime = 1 + np.concatenate([[0], np.cumsum(np.ceil(np.diff(t_n)))])
    t = np.arange(1, n_samples + 1)
    idx = np.searchsorted(t_prime, t, side="left")
    return np.where(idx >= len(n), big_n, m + np.minimum(idx, len(n) - 1)).astype(np.int64)


def prosac_samples(n_matches: int, n_samples: int, rng: np.random.Generator, ramp_samples: int,
                   m: int = SAMPLE_SIZE) -> np.ndarray:
    """(n_samples, 3) int: PROSAC's minimal samples, indices into matches ranked best first.

    While the pool grows, sample t holds the newest member u_{n_t} (index n_t − 1) and two
    distinct members of U_{n_t − 1} drawn at random; once the pool is complete (t > T'_N)
    samples are uniform over all matches. So early samples use only the best-ranked matches.
    """
    assert m == 3, "the pre-checks and Umeyama below are written for triplets"
    pool = prosac_pool_sizes(n_matches, n_samples, ramp_samples, m)
    grown = np.arange(1, n_samples + 1) <= _t_prime_last(n_matches, ramp_samples, m)
    u = rng.random((n_samples, 3))
    out = np.empty((n_samples, 3), np.int64)
    # Growing phase: u_n plus two distinct from the n - 1 before it.
    k = pool - 1
    a = np.minimum((u[:, 0] * k).astype(np.int64), k - 1)
    b = np.minimum((u[:, 1] * (k - 1)).astype(np.int64), k - 2)
    b = b + (b >= a)
    # Uniform phase: three distinct from all N.
    nn = n_matches
    ua = np.minimum((u[:, 0] * nn).astype(np.int64), nn - 1)
    ub = np.minimum((u[:, 1] * (nn - 1)).astype(np.int64), nn - 2)
    ub = ub + (ub >= ua)
    uc = np.minimum((u[:, 2] * (nn - 2)).astype(np.int64), nn - 3)
    lo, hi = np.minimum(ua, ub), np.maximum(ua, ub)
    uc = uc + (uc >= lo)
    uc = uc + (uc >= hi)
    out[:, 0] = np.where(grown, a, ua)
    out[:, 1] = np.where(grown, b, ub)
    out[:, 2] = np.where(grown, k, uc)
    return out


def _t_prime_last(n_matches: int, ramp_samples: int, m: int) -> int:
    """T'_N: the sample index at which the pool holds every match."""
    n = np.arange(m, n_matches + 1, dtype=np.float64)
    log_c = np.zeros_like(n)
    for i in range(m):
        log_c += np.log(n - i) - np.log(n_matches - i)
    t_n = ramp_samples * np.exp(log_c)
    return int(1 + np.ceil(np.diff(t_n)).sum())


def compatibility(src: np.ndarray, dst: np.ndarray, src_n: np.ndarray, dst_n: np.ndarray,
                  scale_bounds: tuple[float, float], tol: float, min_edge: float, normal_tol_rad: float,
                  chunk: int = 256) -> np.ndarray:
    """(M, M) bool: pairs of matches that could both be right under one similarity in the bounds.

    src, dst: (M, 3) mm; src_n, dst_n: (M, 3) unit normals. A pair is compatible when both
    segments are longer than ``min_edge``, their lengths agree up to a scale in the bounds
    (± ``tol`` mm), and the angles between the two normals and between each normal and the
    segment agree within ``normal_tol_rad`` — the pairwise half of :func:`precheck`.
    """
    m = len(src)
    out = np.zeros((m, m), bool)
    lo, hi = scale_bounds
    for a in range(0, m, chunk):
        es = src[None] - src[a:a + chunk, None]  # (c, M, 3)
        ed = dst[None] - dst[a:a + chunk, None]
        ls = np.sqrt((es**2).sum(2))
        ld = np.sqrt((ed**2).sum(2))
        ok = (ls > min_edge) & (ld > min_edge) & (ld >= lo * ls - tol) & (ld <= hi * ls + tol)
        cs = np.clip(src_n[a:a + chunk] @ src_n.T, -1, 1)
        cd = np.clip(dst_n[a:a + chunk] @ dst_n.T, -1, 1)
        ok &= np.abs(np.arccos(cs) - np.arccos(cd)) <= normal_tol_rad
        us = es / np.maximum(ls[..., None], 1e-9)
        ud = ed / np.maximum(ld[..., None], 1e-9)
        for ns, nd in ((src_n[a:a + chunk, None], dst_n[a:a + chunk, None]), (src_n[None], dst_n[None])):
            a_s = np.arcsin(np.clip((ns * us).sum(2), -1, 1))
            a_d = np.arcsin(np.clip((nd * ud).sum(2), -1, 1))
            ok &= np.abs(a_s - a_d) <= normal_tol_rad
        out[a:a + chunk] = ok
    np.fill_diagonal(out, False)
    return out


def guided_samples(compatible: np.ndarray, n_samples: int, rng: np.random.Generator, ramp_samples: int,
                   m: int = SAMPLE_SIZE) -> np.ndarray:
    """(n_samples, 3) int: PROSAC samples whose two partners are drawn among the pool's
    matches *compatible* with the first (:func:`compatibility`), −1 rows where none is.

    The first member follows PROSAC (the newest pool member u_{n_t} while the pool grows,
    uniform once complete), so the ordering by match quality is kept; drawing the partners
    from its compatible set rather than the whole pool raises the chance of an all-inlier
    sample from ε³ to about ε·ε_c², where ε_c is the inlier ratio among compatible matches.
    """
    assert m == 3
    n_matches = len(compatible)
    pool = prosac_pool_sizes(n_matches, n_samples, ramp_samples, m)
    grown = np.arange(1, n_samples + 1) <= _t_prime_last(n_matches, ramp_samples, m)
    u = rng.random((n_samples, 3))
    first = np.where(grown, pool - 1, np.minimum((u[:, 0] * n_matches).astype(np.int64), n_matches - 1))
    # CSR rows of compatible partners in rank order; cum[a, n] = partners of a ranked below n.
    ptr = np.concatenate([[0], np.cumsum(compatible.sum(1))])
    partners = np.nonzero(compatible)[1]
    if not len(partners):  # no two matches agree (few, or all inconsistent): no sample
        return np.full((n_samples, 3), -1, np.int64)
    cum = np.concatenate([np.zeros((n_matches, 1), np.int64), np.cumsum(compatible, 1)], 1)
    count = cum[first, pool]
    kb = np.minimum((u[:, 1] * count).astype(np.int64), np.maximum(count - 1, 0))
    kc = np.minimum((u[:, 2] * count).astype(np.int64), np.maximum(count - 1, 0))
    have = count > 0
    b = np.where(have, partners[np.minimum(ptr[first] + kb, len(partners) - 1)], -1)
    c = np.where(have, partners[np.minimum(ptr[first] + kc, len(partners) - 1)], -1)
    valid = have & (b != c)
    valid[valid] &= compatible[b[valid], c[valid]]
    out = np.stack([first, b, c], 1)
    out[~valid] = -1
    return out


# ---------------------------------------------------------------- hypotheses

def umeyama_batch(src: np.ndarray, dst: np.ndarray, scale_bounds: tuple[float, float],
                  weights: np.ndarray | None = None):
    """Least-squares similarities ``dst ≈ s R src + t`` for a batch, s clamped to the bounds.

    src, dst: (B, K, 3) mm; weights: (B, K) ≥ 0 or None (unit weights). Returns (s (B,),
    R (B, 3, 3), t (B, 3) mm). Same estimator as :func:`v2r.geometry.transform.umeyama`; when
    s is clamped, t is re-centred. Bounds (1, 1) give rigid fits (the placement search's ICP).
    """
    if weights is None:
        mu_s, mu_d = src.mean(1), dst.mean(1)
    else:
        w = weights / np.maximum(weights.sum(1, keepdims=True), 1e-12)
        mu_s, mu_d = np.einsum("bk,bki->bi", w, src), np.einsum("bk,bki->bi", w, dst)
    xs = src - mu_s[:, None]
    xd = dst - mu_d[:, None]
    if weights is None:
        cov = np.einsum("bki,bkj->bij", xd, xs) / src.shape[1]
        var_s = (xs**2).sum((1, 2)) / src.shape[1]
    else:
        cov = np.einsum("bk,bki,bkj->bij", w, xd, xs)
        var_s = np.einsum("bk,bk->b", w, (xs**2).sum(2))
    u, d, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    sign[sign == 0] = 1.0
    e = np.ones((len(src), 3))
    e[:, 2] = sign
    r = np.einsum("bij,bj,bjk->bik", u, e, vt)
    s = (d * e).sum(1) / np.maximum(var_s, 1e-12)
    s = np.clip(s, scale_bounds[0], scale_bounds[1])
    t = mu_d - s[:, None] * np.einsum("bij,bj->bi", r, mu_s)
    return s, r, t


def precheck(src: np.ndarray, dst: np.ndarray, src_n: np.ndarray, dst_n: np.ndarray,
             scale_bounds: tuple[float, float], tol: float, min_edge: float, normal_tol_rad: float) -> np.ndarray:
    """(B,) bool: triplets worth a Umeyama fit.

    src, dst: (B, 3, 3) mm; src_n, dst_n: (B, 3, 3) unit normals (both outward).
    Rejects samples with an edge shorter than ``min_edge`` (unstable rotation), with
    edge lengths that no single scale in the bounds explains within ``tol`` mm, with a
    mirrored triangle, or whose normal-to-normal and normal-to-edge angles differ by more
    than ``normal_tol_rad`` (all invariant under the similarity sought). The checks run
    cheapest first, each on the survivors of the previous one.
    """
    pairs = ((0, 1), (1, 2), (2, 0))
    ok = np.zeros(len(src), bool)
    es = np.stack([src[:, j] - src[:, i] for i, j in pairs], 1)  # (B, 3 edges, 3)
    ed = np.stack([dst[:, j] - dst[:, i] for i, j in pairs], 1)
    ls = np.sqrt((es**2).sum(2))
    ld = np.sqrt((ed**2).sum(2))
    s = np.clip(ld.sum(1) / np.maximum(ls.sum(1), 1e-9), *scale_bounds)
    live = (ls.min(1) > min_edge) & (ld.min(1) > min_edge) & (np.abs(ld - s[:, None] * ls) <= tol).all(1)
    idx = np.nonzero(live)[0]
    if len(idx) == 0:
        return ok
    es, ed, ls, ld = es[idx], ed[idx], ls[idx], ld[idx]
    sn, dn = src_n[idx], dst_n[idx]
    # A rotation keeps the triangle's handedness relative to the surface normal.
    hs = (np.cross(es[:, 0], es[:, 1]) * sn.sum(1)).sum(1)
    hd = (np.cross(ed[:, 0], ed[:, 1]) * dn.sum(1)).sum(1)
    keep = hs * hd > 0
    for i, j in pairs:
        a_s = np.arccos(np.clip((sn[:, i] * sn[:, j]).sum(1), -1, 1))
        a_d = np.arccos(np.clip((dn[:, i] * dn[:, j]).sum(1), -1, 1))
        keep &= np.abs(a_s - a_d) <= normal_tol_rad
    us = es / np.maximum(ls[..., None], 1e-9)
    ud = ed / np.maximum(ld[..., None], 1e-9)
    for k, (i, j) in enumerate(pairs):
        for v in (i, j):
            a_s = np.arcsin(np.clip((sn[:, v] * us[:, k]).sum(1), -1, 1))
            a_d = np.arcsin(np.clip((dn[:, v] * ud[:, k]).sum(1), -1, 1))
            keep &= np.abs(a_s - a_d) <= normal_tol_rad
    ok[idx[keep]] = True
    return ok


@dataclass(frozen=True)
class Hypothesis:
    """One PROSAC hypothesis ``dst ≈ scale · rotation @ src + translation`` and its score.

    score: weighted inlier score over the matches; inliers: how many matches it explains.
    sample: the (3,) match ranks that generated it; drawn_at: its sample number t (1-based).
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray
    score: float
    inliers: int
    sample: tuple[int, int, int]
    drawn_at: int


@dataclass(frozen=True)
class ProsacResult:
    """Distinct hypotheses, best score first, and how the search went."""

    hypotheses: tuple[Hypothesis, ...]
    samples_drawn: int
    samples_fitted: int
    pool_size: int


def inlier_weights(src: np.ndarray, dst: np.ndarray, src_n: np.ndarray, dst_n: np.ndarray,
                   s: np.ndarray, r: np.ndarray, t: np.ndarray, tol: float, normal_cos: float) -> np.ndarray:
    """(B, M) truncated-quadratic inlier weights (1 − r²/tol²)₊ of M matches under B hypotheses,
    zero where the rotated model normal disagrees with the observed one (cos < ``normal_cos``).

    src, dst: (M, 3) mm; src_n, dst_n: (M, 3) unit; s (B,), r (B, 3, 3), t (B, 3).
    """
    pred = s[:, None, None] * np.einsum("bij,mj->bmi", r, src) + t[:, None]
    res2 = ((pred - dst[None]) ** 2).sum(2)
    w = np.maximum(1.0 - res2 / tol**2, 0.0)
    cos = np.einsum("bij,mj,mi->bm", r, src_n, dst_n)
    return np.where(cos >= normal_cos, w, 0.0)


def prosac(src: np.ndarray, dst: np.ndarray, src_n: np.ndarray, dst_n: np.ndarray, rng: np.random.Generator, *,
           scale_bounds: tuple[float, float], tol: float, min_edge: float, normal_tol_deg: float,
           max_samples: int, ramp_samples: int, confidence: float, keep: int, distinct_deg: float,
           distinct_mm: float, min_samples: int = 0, guided: bool = True, chunk: int = 4096,
           weights: np.ndarray | None = None) -> ProsacResult:
    """Run PROSAC on matches ranked best first.

    src: (M, 3) model points (mm, model frame); dst: (M, 3) observed points (mm, world);
    src_n, dst_n: (M, 3) their unit normals (outward). Returns up to ``keep`` hypotheses
    that differ by more than ``distinct_deg`` or ``distinct_mm`` (the model origin's
    displacement), best weighted inlier score first. Stops at ``max_samples`` or, after
    ``min_samples``, once the best hypothesis' inlier ratio among the top-n matches makes
    finding a better one unlikely (probability < 1 − ``confidence``). With ``guided``, the
    partners of each sample's first match come from its compatible set
    (:func:`guided_samples`); otherwise samples are PROSAC's own (:func:`prosac_samples`).
    weights: (M,) >= 0 confidence of each match multiplying its inlier weight in the
    score (None: all 1), so a hypothesis explaining confident matches ranks higher.
    """
    n = len(src)
    if n < SAMPLE_SIZE:
        return ProsacResult((), 0, 0, n)
    normal_tol = np.radians(normal_tol_deg)
    if guided:
        comp = compatibility(src, dst, src_n, dst_n, scale_bounds, tol, min_edge, normal_tol)
        samples = guided_samples(comp, max_samples, rng, ramp_samples)
    else:
        samples = prosac_samples(n, max_samples, rng, ramp_samples)
    pool = prosac_pool_sizes(n, max_samples, ramp_samples)
    normal_cos = float(np.cos(normal_tol))
    found: list[Hypothesis] = []
    best_w = None
    fitted = 0
    drawn = 0
    for start in range(0, max_samples, chunk):
        idx = samples[start:start + chunk]
        drawn = start + len(idx)
        live = np.nonzero(idx[:, 0] >= 0)[0]
        li = idx[live]
        sel = live[precheck(src[li], dst[li], src_n[li], dst_n[li], scale_bounds, tol, min_edge, normal_tol)]
        if len(sel):
            fitted += len(sel)
            s, r, t = umeyama_batch(src[idx[sel]], dst[idx[sel]], scale_bounds)
            # The sample itself must be explained, normals included.
            own = inlier_weights_own(src[idx[sel]], dst[idx[sel]], src_n[idx[sel]], dst_n[idx[sel]], s, r, t,
                                     tol, normal_cos)
            sel, s, r, t = sel[own], s[own], r[own], t[own]
        for b0 in range(0, len(sel), 512):
            sl = slice(b0, b0 + 512)
            w = inlier_weights(src, dst, src_n, dst_n, s[sl], r[sl], t[sl], tol, normal_cos)
            score = w.sum(1) if weights is None else w @ weights
            for i in np.argsort(-score, kind="stable")[: 4 * keep]:
                j = b0 + i
                h = Hypothesis(float(s[j]), r[j], t[j], float(score[i]), int((w[i] > 0).sum()),
                               tuple(int(x) for x in idx[sel[j]]), int(start + sel[j] + 1))
                found = _insert_distinct(found, h, keep, distinct_deg, distinct_mm)
                if found[0] is h:
                    best_w = w[i] > 0
        if (best_w is not None and drawn >= min_samples
                and drawn >= _samples_needed(best_w, pool[drawn - 1], confidence)):
            break
    return ProsacResult(tuple(found), drawn, fitted, int(pool[drawn - 1]))


def inlier_weights_own(src, dst, src_n, dst_n, s, r, t, tol, normal_cos) -> np.ndarray:
    """(B,) bool: each hypothesis explains its own three correspondences (residual < tol,
    normals agreeing). src, dst, src_n, dst_n: (B, 3, 3)."""
    pred = s[:, None, None] * np.einsum("bij,bkj->bki", r, src) + t[:, None]
    res2 = ((pred - dst) ** 2).sum(2)
    cos = np.einsum("bij,bkj,bki->bk", r, src_n, dst_n)
    return (res2 < tol**2).all(1) & (cos >= normal_cos).all(1)


def _samples_needed(inlier: np.ndarray, pool: int, confidence: float, min_pool: int = 50) -> float:
    """PROSAC's maximality: samples needed so that an all-inlier sample would have been drawn
    from the most inlier-dense prefix U_n (n ≤ pool) with probability ``confidence``."""
    c = np.cumsum(inlier[:pool])
    n = np.arange(1, len(c) + 1)
    ok = n >= min(min_pool, len(c))
    eps = (c[ok] / n[ok]).max()
    p = eps**SAMPLE_SIZE
    if p >= 1.0:
        return 1.0
    if p <= 0.0:
        return np.inf
    return np.log(1.0 - confidence) / np.log(1.0 - p)


def _insert_distinct(found: list[Hypothesis], h: Hypothesis, keep: int, deg: float, mm: float) -> list[Hypothesis]:
    """Keep the ``keep`` best-scoring hypotheses that are pairwise distinct (non-maximum suppression)."""
    if len(found) >= keep and h.score <= found[-1].score:
        return found
    for i, g in enumerate(found):
        if rotation_angle_deg(g.rotation, h.rotation) < deg and np.linalg.norm(g.translation - h.translation) < mm:
            if h.score <= g.score:
                return found
            found = found[:i] + found[i + 1:]
            break
    found = sorted(found + [h], key=lambda x: (-x.score, x.drawn_at))
    return found[:keep]
