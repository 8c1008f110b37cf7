"""Soft assignment by Sinkhorn iterations in the log domain, with a dustbin (SuperGlue).

:func:`log_sinkhorn` balances a score matrix to given marginals; :func:`log_optimal_transport`
adds the dustbin row and column that take the points of P with no partner in Q (the unseen
liver) and the points of Q with none in P (outliers), and returns log-probabilities whose
real rows and columns sum to 1.
"""

from __future__ import annotations

import math

import torch


def log_sinkhorn(scores: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor, iters: int,
                 grad_iters: int | None = None) -> torch.Tensor:
    """(M, N) log transport plan log T with T 1 ≈ μ and Tᵀ 1 = ν.

    scores: (M, N) log-potentials; log_mu: (M,), log_nu: (N,) log marginals (Σμ = Σν).
    Alternating updates of the log potentials u, v (Sinkhorn in the log domain):
    ``u = log μ − LSE_j(S_ij + v_j)``, ``v = log ν − LSE_i(S_ij + u_i)``. After the last
    update the column sums are exact and the row sums converge geometrically with ``iters``.

    Each log-sum-exp is evaluated as ``c_i + m + log Σ_j K_ij e^(v_j − m)`` with the kernel
    ``K = exp(S − c)`` (c the row maxima) computed once and m the potentials' maximum: the
    same numbers as the textbook update, stable for any score range that float64 holds
    (|S| ≲ 300), but one matrix-vector product per half-step instead of an exp over the
    whole matrix: 10-15x faster forward and backward on a CPU.

    grad_iters: differentiate through the last this many iterations only (None: all); the
    earlier ones give the same numbers without a graph (Jacobian-free backpropagation,
    Fung et al. 2022). The unrolled backward writes an (M, N) gradient per iteration; one
    to three differentiated iterations already carry the competition between rows and
    columns that the assignment loss needs.
    """
    dtype = scores.dtype
    s64 = scores.double()
    c = s64.max(dim=1).values.detach()
    k = torch.exp(s64 - c[:, None])
    lmu, lnu = log_mu.double(), log_nu.double()
    u = torch.zeros_like(lmu)
    v = torch.zeros_like(lnu)
    free = 0 if grad_iters is None else max(iters - grad_iters, 0)

    def step(k, u, v):
        vm = v.max().detach()
        u = lmu - c - vm - torch.log(k @ torch.exp(v - vm))
        w = c + u
        wm = w.max().detach()
        return u, lnu - wm - torch.log(k.T @ torch.exp(w - wm))

    if free:
        with torch.no_grad():
            kd = k.detach()
            for _ in range(free):
                u, v = step(kd, u, v)
    for _ in range(iters - free):
        u, v = step(k, u, v)
    return (s64 + u[:, None] + v[None, :]).to(dtype)


def log_optimal_transport(scores: torch.Tensor, dustbin: torch.Tensor, iters: int,
                          grad_iters: int | None = None) -> torch.Tensor:
    """(M + 1, N + 1) log assignment probabilities with a dustbin row and column.

    scores: (M, N) similarities A_ij (already divided by the temperature); dustbin: ()
    score of matching a point to the dustbin. Marginals as in SuperGlue: each real row and
    column carries mass 1, the dustbin row N and the dustbin column M; the result is scaled
    so that exp of each real row (over all N + 1 columns) and each real column sums to 1.
    grad_iters: see :func:`log_sinkhorn`.
    """
    m, n = scores.shape
    bins_c = dustbin.expand(m, 1)
    bins_r = dustbin.expand(1, n)
    corner = dustbin.expand(1, 1)
    couplings = torch.cat([torch.cat([scores, bins_c], 1), torch.cat([bins_r, corner], 1)], 0)
    norm = -math.log(m + n)
    one = scores.new_ones(())
    log_mu = torch.cat([norm * one.expand(m), (math.log(n) + norm) * one[None]])
    log_nu = torch.cat([norm * one.expand(n), (math.log(m) + norm) * one[None]])
    return log_sinkhorn(couplings, log_mu, log_nu, iters, grad_iters) - norm
