"""Small dense linear algebra on lists of scalars, unrolled: every entry a (batch,) array
under ``vmap``, only elementwise arithmetic, no LAPACK call (batched LAPACK calls in a
traced graph can deadlock XLA's CPU thread pool on 2 cores). Used by the dense IPM
(:mod:`jaxplatoon.qp.ipm`) and by RLS (:func:`jaxplatoon.si.rls.spd_inverse`)."""

from __future__ import annotations

import jax.numpy as jnp


def rows(A, m: int, k: int) -> list:
    """The (m, k) matrix ``A`` as a list of rows of scalars."""
    return [[A[..., i, j] for j in range(k)] for i in range(m)]


def matvec(A, x) -> list:
    """``A x`` for a list-of-rows ``A`` and a list ``x``."""
    return [sum(a * xi for a, xi in zip(row, x, strict=True)) for row in A]


def rmatvec(A, y) -> list:
    """``A' y``."""
    k = len(A[0])
    return [sum(A[i][j] * y[i] for i in range(len(A))) for j in range(k)]


def normal_matrix(Q, G, w) -> list:
    """``Q + G' diag(w) G``."""
    m, p = len(Q), len(G)
    return [
        [Q[i][j] + sum(G[r][i] * w[r] * G[r][j] for r in range(p)) for j in range(m)]
        for i in range(m)
    ]


def cholesky(H, floor: bool = False) -> list:
    """Lower-triangular ``L`` with ``L L' = H`` (H symmetric positive definite).

    A matrix that is not positive definite gives non-finite entries, unless ``floor``
    holds each pivot at the smallest normal number (the IPM's Newton matrices, whose
    pivots round-off can drive to zero)."""
    m = len(H)
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        d = H[j][j] - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(jnp.maximum(d, jnp.finfo(d.dtype).tiny) if floor else d)
        for i in range(j + 1, m):
            L[i][j] = (H[i][j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    return L


def cho_solve(L, b) -> list:
    """``x`` with ``L L' x = b``."""
    m = len(L)
    y = [None] * m
    for i in range(m):
        y[i] = (b[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i]
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, m))) / L[i][i]
    return x
