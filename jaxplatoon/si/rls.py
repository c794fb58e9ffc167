"""Recursive least squares on the three linear car-following features: the baseline.

Model ``a = theta . phi`` with ``phi = (s - s*, -(v - v*), v_prev - v*)``, so theta is
directly (alpha1, alpha2, alpha3). Exponential forgetting (factor 0.99), initial weights
0.5, initial covariance ``p0 I``. A batch of k observations per step (one per platoon
when the drivers are shared) is absorbed in information form,
``P^-1 <- lam P^-1 + sum phi phi'``, both inverses unrolled in closed form
(:func:`spd_inverse`): no LAPACK call, which, batched inside a jitted graph, can deadlock
XLA's CPU thread pool on 2 cores. The covariance is kept from winding up on
uninformative (e.g. constant) data: forgetting is suspended while ``trace(P)`` exceeds
``p_max``, so P and theta stay finite.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxplatoon.config import require
from jaxplatoon.qp.linalg import cholesky, rows
from jaxplatoon.si.base import Estimator, model_estimator


@dataclass(frozen=True)
class RLSConfig:
    """RLS hyperparameters (the authors' padasip settings where they exist)."""

    forgetting: float = 0.99
    w_init: float = 0.5
    p0: float = 10.0
    p_max: float = 1e4

    def __post_init__(self):
        require(0 < self.forgetting <= 1, self, "forgetting", "in (0, 1]")
        require(self.p0 > 0, self, "p0", "> 0")
        require(self.p_max > self.p0 * 3, self, "p_max", "> 3 p0")


class RLSState(NamedTuple):
    """Weights theta (3,) = (alpha1, alpha2, alpha3) and covariance P (3, 3)."""

    theta: jax.Array
    P: jax.Array


def regressors(x):
    """Features ``(ds, -dv, dv_prev)`` from deviation features ``(ds, dv, dv_prev)``."""
    return x * jnp.array([1.0, -1.0, 1.0], x.dtype)


def spd_inverse(A: jax.Array) -> jax.Array:
    """Inverse of a small symmetric positive definite matrix (..., k, k), unrolled.

    Cholesky ``A = L L'``, then ``A^-1 = L^-T L^-1``, written out entry by entry: only
    elementwise arithmetic, no LAPACK call, and as accurate as ``jnp.linalg.inv`` in
    float32 (the adjugate formula loses about two digits on RLS's information matrices).
    A matrix that is not positive definite gives non-finite entries, which :func:`update`
    rejects.
    """
    k = A.shape[-1]
    L = cholesky(rows(A, k, k))
    M = [[None] * k for _ in range(k)]  # M = L^-1, lower triangular
    for i in range(k):
        M[i][i] = 1.0 / L[i][i]
        for j in range(i):
            M[i][j] = -sum(L[i][m] * M[m][j] for m in range(j, i)) / L[i][i]
    inv = [
        [sum(M[m][i] * M[m][j] for m in range(max(i, j), k)) for j in range(k)] for i in range(k)
    ]
    return jnp.stack([jnp.stack(row, -1) for row in inv], -2)


def init(cfg: RLSConfig = RLSConfig()) -> RLSState:
    """theta = w_init, P = p0 I."""
    return RLSState(jnp.full((3,), cfg.w_init, jnp.float32), cfg.p0 * jnp.eye(3, dtype=jnp.float32))


def predict(state: RLSState, x):
    """Predicted acceleration for deviation features x (..., 3)."""
    return regressors(x) @ state.theta


def update(state: RLSState, x, y, cfg: RLSConfig = RLSConfig(), mask=None) -> RLSState:
    """Absorb k observations (x (k, 3), y (k,)); rows with ``mask`` False are ignored.

    With k = 1 this is the classical RLS recursion.
    """
    phi = regressors(x)
    w = jnp.ones(y.shape, phi.dtype) if mask is None else mask.astype(phi.dtype)
    P = state.P
    lam = jnp.where(jnp.trace(P) > cfg.p_max, 1.0, cfg.forgetting)
    # information form: P_new = (lam P^-1 + Phi' W Phi)^-1
    #                 = P/lam - P Phi'(lam W^-1 + Phi P Phi')^-1 Phi P / lam, via 3x3 algebra
    info = spd_inverse(P) * lam + (phi * w[:, None]).T @ phi
    info = 0.5 * (info + info.T)
    P_new = spd_inverse(info + 1e-9 * jnp.eye(3, dtype=P.dtype))
    P_new = 0.5 * (P_new + P_new.T)
    resid = y - phi @ state.theta
    theta = state.theta + P_new @ ((phi * w[:, None]).T @ resid)
    ok = jnp.all(jnp.isfinite(theta)) & jnp.all(jnp.isfinite(P_new))
    return RLSState(jnp.where(ok, theta, state.theta), jnp.where(ok, P_new, state.P))


def make(
    n: int,
    cav: int,
    s_star: float,
    v_star: float,
    cfg: RLSConfig = RLSConfig(),
    per_platoon=False,
    pooled=False,
) -> Estimator:
    """The RLS :class:`~jaxplatoon.si.base.Estimator`: one model per HDV position the safety
    layer reads (and per platoon with ``per_platoon``)."""

    def update_one(key, model, x, y, mask):
        del key
        return update(model, x, y, cfg, mask), jnp.zeros((), x.dtype)

    return model_estimator(
        lambda key: init(cfg), update_one, predict, n, cav, s_star, v_star, per_platoon, pooled
    )
