"""A primal-dual interior-point method for small dense QPs, written for vmap.

Solves ``min 1/2 x'Qx + q'x  s.t.  G x <= h`` with Q symmetric positive definite, x of a
small fixed size m and p inequality constraints, by the predictor-corrector loop of
:mod:`jaxplatoon.qp.mehrotra` on a dense structure (:func:`_structure`): each Newton step
reduces to ``(Q + G' diag(z/s) G) dx = r``, an m x m SPD system solved by an unrolled
Cholesky factorisation (:mod:`jaxplatoon.qp.linalg`). The variable is a Python list of
scalars, so under ``vmap`` all arithmetic runs on per-entry (B,) vectors: no batched small
matmuls, no LAPACK call. It is the independent second opinion on the safety layer's
structured solver (:mod:`jaxplatoon.qp.arrow`) in the tests.

Gradients: a ``jax.custom_vjp`` differentiates the KKT conditions at the solution
(paper eq. "derivative of KKT"): with ``H = Q + G' diag(z/s) G`` and ``a = H^{-1} g``,
``dL/dq = -a``, ``dL/dh = y`` with ``y = (z/s) * (G a)``, ``dL/dG = -(z a' + y x')`` and
``dL/dQ = -(a x' + x a')/2``.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxplatoon.qp import mehrotra
from jaxplatoon.qp.linalg import cho_solve, cholesky, matvec, normal_matrix, rmatvec, rows


class IPMInfo(NamedTuple):
    """Solver status of one QP (batched under vmap)."""

    converged: jax.Array  # bool
    iterations: jax.Array  # int32
    residual: jax.Array  # max of the scaled KKT residuals at exit
    z: jax.Array  # (p,) multipliers
    s: jax.Array  # (p,) slacks h - G x


def _cholesky(H):
    """The Newton matrices' factor: pivots held at the smallest normal number."""
    return cholesky(H, floor=True)


def _structure(Q, q, G, h) -> mehrotra.Structure:
    """The dense QP as the KKT structure of :mod:`jaxplatoon.qp.mehrotra`: the variable a
    list of m scalars, the Newton step an unrolled Cholesky solve."""
    m, p = q.shape[-1], h.shape[-1]
    Qe, Ge = rows(Q, m, m), rows(G, p, m)
    qe = [q[i] for i in range(m)]

    def split(v):  # a (p,) row vector as p scalars
        return [v[i] for i in range(p)]

    return mehrotra.Structure(
        h=h,
        gx=lambda x: jnp.stack(matvec(Ge, x)),
        gt=lambda v: rmatvec(Ge, split(v)),
        grad=lambda x: [a + b for a, b in zip(matvec(Qe, x), qe, strict=True)],
        factor=lambda w: _cholesky(normal_matrix(Qe, Ge, split(w))),
        solve=cho_solve,
        start_rhs=[-a + b for a, b in zip(qe, rmatvec(Ge, split(h)), strict=True)],
        scale=1.0 + jnp.maximum(jnp.max(jnp.abs(q)), jnp.max(jnp.abs(h))),
    )


def _solve(Q, q, G, h, max_iter: int, tol: float, unroll: int):
    best, k, _ = mehrotra.solve(_structure(Q, q, G, h), max_iter, tol, unroll)
    bx, bs, bz, bres = best  # the iterate with the lowest residual, usually the last
    return jnp.stack(bx), IPMInfo(bres <= tol, k, bres, bz, bs)


# ---- the active-set polish ----------------------------------------------------------------


def _range_space(Qe, Ge, active, eps):
    """Factors for equality-constrained solves on the active rows: the Cholesky factor of
    Q, the columns Q^-1 G_r', M = G Q^-1 G', and the factor of M on the active rows
    (regularised, identity on the inactive ones)."""
    m, p = len(Qe), len(Ge)
    Lq = _cholesky(Qe)
    qinv_gt = [cho_solve(Lq, Ge[r]) for r in range(p)]  # Q^-1 G_r'
    M = [[sum(Ge[i][k] * qinv_gt[j][k] for k in range(m)) for j in range(p)] for i in range(p)]
    A = [[jnp.where(active[i] & active[j], M[i][j], 0.0) for j in range(p)] for i in range(p)]
    # Regularised factor (duplicate active rows make A singular); solves refine against the
    # unregularised A, a proximal-point iteration that removes the bias.
    reg = [jnp.where(active[i], 10 * eps * (1.0 + M[i][i]), 1.0) for i in range(p)]
    La = _cholesky([[A[i][j] + (reg[i] if i == j else 0.0) for j in range(p)] for i in range(p)])
    return Lq, qinv_gt, A, La


def _active_solve(A, La, active, rhs, sweeps=3):
    """Solve A_AA y = rhs_A (y = 0 off the active set) with iterative refinement.

    The first solve and the ``sweeps`` refinements are one ``fori_loop`` body from y = 0
    (the first trip is the plain solve), so the factor is traced once, not ``sweeps + 1``
    times: the graph, and its compile time, stay small."""
    p = len(rhs)
    rhs = [jnp.where(active[i], rhs[i], 0.0) for i in range(p)]

    def sweep(_, y):
        r = [
            jnp.where(active[i], rhs[i] - sum(A[i][j] * y[j] for j in range(p)), 0.0)
            for i in range(p)
        ]
        return [a + b for a, b in zip(y, cho_solve(La, r), strict=True)]

    return jax.lax.fori_loop(0, sweeps + 1, sweep, [jnp.zeros_like(r) for r in rhs])


def _equality_qp(Qe, qe, Ge, he, active, eps, refinements=2):
    """Solve ``min 1/2 x'Qx + q'x s.t. G_i x = h_i (i active)`` by the range-space method
    ``(G_A Q^-1 G_A') lam = -h_A - G_A Q^-1 q``, ``x = -Q^-1 (q + G_A' lam)``, then
    ``refinements`` rounds of iterative refinement on the KKT residuals
    ``(Q x + q + G_A' lam, G_A x - h_A)`` with the same factors (the range-space matrix
    squares the conditioning of the active rows; refinement recovers the lost digits)."""
    m, p = len(qe), len(he)
    Lq, qinv_gt, A, La = _range_space(Qe, Ge, active, eps)

    def solve(r_x, r_h):
        """``[Q G_A'; G_A 0] [x; lam] = [-r_x; r_h]`` (lam = 0 off the active set)."""
        qinv_r = cho_solve(Lq, r_x)
        rhs = [-r_h[i] - sum(Ge[i][k] * qinv_r[k] for k in range(m)) for i in range(p)]
        lam = _active_solve(A, La, active, rhs)
        return [-(qinv_r[k] + sum(qinv_gt[r][k] * lam[r] for r in range(p))) for k in range(m)], lam

    def refine(_, carry):
        # from x = 0, lam = 0 the first trip is the plain solve of (q, h)
        x, lam = carry
        lam_a = [jnp.where(active[i], lam[i], 0.0) for i in range(p)]
        r_x = [a + b + c for a, b, c in zip(matvec(Qe, x), qe, rmatvec(Ge, lam_a), strict=True)]
        r_h = [
            jnp.where(active[i], hh - g, 0.0)
            for i, (g, hh) in enumerate(zip(matvec(Ge, x), he, strict=True))
        ]
        dx, dlam = solve(r_x, r_h)
        return [a + b for a, b in zip(x, dx, strict=True)], [
            a + b for a, b in zip(lam, dlam, strict=True)
        ]

    zeros = jnp.zeros_like(qe[0])
    return jax.lax.fori_loop(0, refinements + 1, refine, ([zeros] * m, [zeros] * p))


def _top(score, keep, k):
    """``keep`` restricted to its (at most) k rows of largest ``score`` (ties: lower index)."""
    p = len(score)
    rank = [
        sum(
            (keep[j] & ((score[j] > score[i]) | ((score[j] == score[i]) & (j < i)))).astype(
                jnp.int32
            )
            for j in range(p)
            if j != i
        )
        for i in range(p)
    ]
    return [keep[i] & (rank[i] < k) for i in range(p)]


def _polish(Q, q, G, h, z, s, refinements):
    """The active-set search behind :func:`polish`.

    At most m rows are held active. At a degenerate vertex more than m rows are tight; in
    float32 their planes no longer meet in one point, and the equality-constrained QP on
    all of them has no exact solution. So the start keeps the m rows of largest ``z / s``
    among those with ``z > s`` (a weakly active row has z and s vanishing together), and a
    refinement adds the violated rows, drops those with a negative multiplier, and then
    keeps the violated rows first and the largest multipliers after them. A result counts
    as valid only if it also meets its active rows as equalities to round-off: the
    range-space solve squares the conditioning of an ill-conditioned vertex, and then the
    interior-point iterate is the better answer.

    The attempts, the refinements of each equality solve and the sweeps of each active
    solve are ``fori_loop`` bodies, so each is traced once: the graph compiles in about a
    third of the time of the unrolled one (3.0 s against 7.5 s for a vmapped float64
    3 x 6 QP), with the same results.
    """
    m, p = q.shape[-1], h.shape[-1]
    eps = jnp.finfo(q.dtype).eps
    Qe, Ge = rows(Q, m, m), rows(G, p, m)
    qe, he = [q[i] for i in range(m)], [h[i] for i in range(p)]
    scale = 1.0 + jnp.maximum(jnp.max(jnp.abs(q)), jnp.max(jnp.abs(h)))
    tol = 32 * eps * scale
    ratio = [z[i] / jnp.maximum(s[i], jnp.finfo(s.dtype).tiny) for i in range(p)]
    big = jnp.finfo(q.dtype).max

    def attempt(_, carry):
        # one trip: the equality QP on the current set, its checks, and the next set (kept
        # when the result is valid, so the set returned is the one x was solved on)
        active = carry[3]
        x, lam = _equality_qp(Qe, qe, Ge, he, active, eps)
        gx = matvec(Ge, x)
        violated = [gx[i] > he[i] + tol for i in range(p)]
        negative = [lam[i] < -tol for i in range(p)]
        off_plane = [active[i] & (jnp.abs(gx[i] - he[i]) > tol) for i in range(p)]
        ok = functools.reduce(
            jnp.logical_and,
            [~v for v in violated] + [~n for n in negative] + [~o for o in off_plane],
        ) & functools.reduce(jnp.logical_and, [jnp.isfinite(v) for v in x])
        score = [jnp.where(v, big, lam[i]) for i, v in enumerate(violated)]
        keep = [(a & ~n) | v for a, n, v in zip(active, negative, violated, strict=True)]
        new = _top(score, keep, m)
        return x, ok, lam, [jnp.where(ok, a, b) for a, b in zip(active, new, strict=True)]

    zeros = jnp.zeros_like(qe[0])
    start = _top(ratio, [z[i] > s[i] for i in range(p)], m)
    init = ([zeros] * m, jnp.zeros_like(zeros, bool), [zeros] * p, start)
    x, ok, lam, active = jax.lax.fori_loop(0, refinements + 1, attempt, init)
    return jnp.stack(x), ok, jnp.stack(lam), jnp.stack(active)


@functools.partial(jax.custom_vjp, nondiff_argnums=(6,))
def polish(Q, q, G, h, z, s, refinements: int = 2):
    """Active-set polish of an interior-point solution.

    Starts from the rows the IPM found active (``z > s``), solves the equality-constrained
    QP on them exactly (range-space method with iterative refinement), and refines the set
    ``refinements`` times (drop rows with a negative multiplier, add violated rows), as a
    few steps of a primal-dual active-set method. Returns ``(x, valid)``; valid when x is
    primal feasible and the multipliers are non-negative to round-off.

    Its VJP is the exact active-set sensitivity: with ``[Q G_A'; G_A 0][a; b] = [g; 0]``,
    ``dL/dq = -a``, ``dL/dh_A = b``, ``dL/dG_A = -(lam_A a' + b x')``,
    ``dL/dQ = -(a x' + x a')/2``; zero for the inactive rows, z and s.
    """
    x, ok, _, _ = _polish(Q, q, G, h, z, s, refinements)
    return x, ok


def _polish_fwd(Q, q, G, h, z, s, refinements):
    x, ok, lam, active = _polish(Q, q, G, h, z, s, refinements)
    return (x, ok), (Q, G, x, lam, active & ok, z, s)


def _polish_bwd(refinements, res, cts):
    del refinements
    Q, G, x, lam, active, z, s = res
    g = cts[0]
    m, p = x.shape[-1], lam.shape[-1]
    eps = jnp.finfo(x.dtype).eps
    Qe, Ge = rows(Q, m, m), rows(G, p, m)
    act = [active[i] for i in range(p)]
    Lq, qinv_gt, A, La = _range_space(Qe, Ge, act, eps)
    qinv_g = cho_solve(Lq, [g[i] for i in range(m)])
    # b = (G_A Q^-1 G_A')^-1 G_A Q^-1 g,  a = Q^-1 (g - G_A' b)
    b = _active_solve(A, La, act, matvec(Ge, qinv_g))
    a = [qinv_g[k] - sum(qinv_gt[r][k] * b[r] for r in range(p)) for k in range(m)]
    a, b = jnp.stack(a), jnp.stack(b)
    lam_a = jnp.where(active, lam, 0.0)
    dQ = -0.5 * (jnp.outer(a, x) + jnp.outer(x, a))
    dG = -(jnp.outer(lam_a, a) + jnp.outer(b, x))
    return dQ, -a, dG, b, jnp.zeros_like(z), jnp.zeros_like(s)


polish.defvjp(_polish_fwd, _polish_bwd)


def default_tol(dtype) -> float:
    """Scaled KKT tolerance: 1e-6 in float32, 1e-12 in float64."""
    return 1e-6 if jnp.dtype(dtype) == jnp.float32 else 1e-12


def default_max_iter(dtype) -> int:
    """Iteration cap of the generic solver: 20 (float32 and float64).

    Under vmap a batch runs until its slowest lane stops, so the cap sets the cost. On
    random strictly convex QPs with tight and degenerate vertices
    (:func:`jaxplatoon.testing.random_dense_qps`) 10 float32 iterations left one problem
    in 1,500 beyond 1e-4 relative error; 20 reach it on all of them, and 1e-8 in float64.
    The safety layer's structured solver has its own cap
    (:func:`jaxplatoon.qp.arrow.default_max_iter`).
    """
    del dtype
    return 20


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6))
def ipm_solve(Q, q, G, h, max_iter=30, tol=1e-7, unroll=1):
    """Solve one QP; returns ``(x, IPMInfo)``. Differentiable in (Q, q, G, h) through x."""
    return _solve(Q, q, G, h, max_iter, tol, unroll)


def _fwd(Q, q, G, h, max_iter, tol, unroll):
    x, info = _solve(Q, q, G, h, max_iter, tol, unroll)
    return (x, info), (Q, q, G, h, x, info.z, info.s)


def _bwd(max_iter, tol, unroll, res, cts):
    del max_iter, tol, unroll
    Q, q, G, h, x, z, s = res
    m = x.shape[-1]
    a, zb = mehrotra.kkt_adjoint(_structure(Q, q, G, h), z, s, [cts[0][i] for i in range(m)])
    a = jnp.stack(a)  # zb = z * b with b = (G a) / s
    dQ = -0.5 * (jnp.outer(a, x) + jnp.outer(x, a))
    dG = -(jnp.outer(z, a) + jnp.outer(zb, x))
    return dQ, -a, dG, zb


ipm_solve.defvjp(_fwd, _bwd)
