"""Mehrotra's predictor-corrector interior-point method, once, over a KKT structure.

Solves ``min 1/2 x'Qx + q'x  s.t.  G x <= h`` on the slack form ``G x + s = h``,
``s, z >= 0``. What is particular to a QP's structure is a :class:`Structure`: ``G x``,
``G' v``, the gradient ``Q x + q``, and the factor and solve of the Newton matrix
``Q + G' diag(w) G``. The variable ``x`` is any pytree (the arrowhead solver's
``(u, sigma)``, the dense solver's list of entries); row quantities (``s``, ``z``, ``h``,
``G x``) are arrays with the rows on axis 0 and any batch axes behind. Its two users:
:mod:`jaxplatoon.qp.arrow` (the CBF-QP's arrowhead structure, the safety layer's solver)
and :mod:`jaxplatoon.qp.ipm` (small dense QPs, the second opinion in the tests).

The method: a CVXOPT-style start (the least-squares point of ``G x = h``, then s and z
shifted into the interior), Mehrotra's predictor and corrector, steps 95 % of the way to
the boundary (at 99 % it was seen to cycle between the two actuator bounds), lanes that
have converged, or whose step would leave the interior, frozen, and the lowest-residual
iterate returned (float32 round-off can make late iterations worse). The loop is a
``lax.while_loop`` whose body runs ``unroll`` iterations and, optionally, a ``search``
that may finish lanes early (the arrowhead solver's active-set polish).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

STEP_FRACTION = 0.95  # fraction of the step to the boundary


class Structure(NamedTuple):
    """The KKT structure of one QP (rows on axis 0 of ``h``)."""

    h: jax.Array  # (p, ...) right-hand sides
    gx: Callable  # x -> G x, (p, ...)
    gt: Callable  # v (p, ...) -> G' v, shaped like x
    grad: Callable  # x -> Q x + q, shaped like x
    factor: Callable  # w (p, ...) -> factors of Q + G' diag(w) G
    solve: Callable  # (factors, r like x) -> (Q + G' diag(w) G)^-1 r
    start_rhs: object  # G' h - q, shaped like x: the start's right-hand side
    scale: jax.Array  # (...) residual scale, 1 + max |data|


def _tree_max_abs(tree):
    """max |leaf entry| per problem: each leaf reduced over its leading axes beyond the
    batch shape of a scalar leaf (a (p, ...) leaf over its rows)."""
    leaves = jax.tree.leaves(tree)
    batch_ndim = min(jnp.ndim(x) for x in leaves)
    out = None
    for x in leaves:
        a = jnp.abs(x)
        if jnp.ndim(a) > batch_ndim:
            a = jnp.max(a, tuple(range(jnp.ndim(a) - batch_ndim)))
        out = a if out is None else jnp.maximum(out, a)
    return out


def _axpy(alpha, dx, x):
    return jax.tree.map(lambda a, b: a + alpha * b, x, dx)


def _step_ratio(v, dv):
    """Per row, the largest alpha keeping v + alpha dv >= 0 (1 where dv >= 0)."""
    return jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), 1.0)


def max_step(s, ds, z, dz):
    """Largest alpha in (0, 1] keeping s + alpha ds >= 0 and z + alpha dz >= 0."""
    ratio = jnp.minimum(_step_ratio(s, ds), _step_ratio(z, dz))
    return jnp.minimum(1.0, jnp.min(ratio, 0))


def residuals(st: Structure, x, s, z):
    """``((rx, rz, mu), scaled residual)``: the KKT residuals and their scaled maximum,
    inf where s or z is not positive (a point outside the interior)."""
    rx = jax.tree.map(jnp.add, st.grad(x), st.gt(z))
    rz = st.gx(x) + s - st.h
    mu = jnp.mean(s * z, 0)
    row = jnp.where((s > 0) & (z > 0), jnp.abs(rz), jnp.inf)
    r_inf = jnp.maximum(_tree_max_abs(rx), jnp.max(row, 0))
    return (rx, rz, mu), jnp.maximum(r_inf, mu) / st.scale


class State(NamedTuple):
    it: tuple  # (x, s, z)
    kkt: tuple  # (rx, rz, mu) at it
    res: jax.Array
    best: tuple  # (x, s, z, res) of the lowest-residual iterate
    k: jax.Array  # iterations taken (frozen lanes stop counting)
    done: jax.Array


def iteration(st: Structure, tol, state: State) -> State:
    """One predictor-corrector step of every lane that is not frozen."""
    x, s, z = state.it
    rx, rz, mu = state.kkt
    inv_s = 1.0 / s
    fac = st.factor(z * inv_s)

    def newton(rc):
        # Z ds + S dz = -rc,  Q dx + G'dz = -rx,  G dx + ds = -rz
        t = st.gt((rc - z * rz) * inv_s)
        dx = st.solve(fac, jax.tree.map(jnp.subtract, t, rx))
        ds = -rz - st.gx(dx)
        dz = (-rc - z * ds) * inv_s
        return dx, ds, dz

    _, ds_a, dz_a = newton(s * z)  # predictor (affine scaling)
    alpha_a = max_step(s, ds_a, z, dz_a)
    mu_aff = jnp.mean((s + alpha_a * ds_a) * (z + alpha_a * dz_a), 0)
    sigma = jnp.clip(mu_aff / mu, 0.0, 1.0) ** 3
    dx, ds, dz = newton(s * z + ds_a * dz_a - sigma * mu)  # corrector
    alpha = STEP_FRACTION * max_step(s, ds, z, dz)
    new = (_axpy(alpha, dx, x), s + alpha * ds, z + alpha * dz)
    kkt_n, res_n = residuals(st, *new)
    ok = jnp.isfinite(res_n)
    keep = state.done | ~ok  # frozen lanes: converged, or the step would leave the interior

    def sel(n, o):
        return jnp.where(keep, o, n)

    it = jax.tree.map(sel, new, state.it)
    kkt = jax.tree.map(sel, kkt_n, state.kkt)
    res = jnp.where(keep, state.res, res_n)
    better = res < state.best[-1]

    def pick(n, o):
        return jnp.where(better, n, o)

    best = (*jax.tree.map(pick, it, state.best[:-1]), jnp.minimum(res, state.best[-1]))
    done = state.done | ~ok | (res <= tol)
    return State(it, kkt, res, best, state.k + (~keep).astype(jnp.int32), done)


def initial_point(st: Structure):
    """CVXOPT-style start: the least-squares point of ``G x = h`` (w = 1), then s and z
    shifted into the interior."""
    x = st.solve(st.factor(jnp.ones_like(st.h)), st.start_rhs)
    s = st.h - st.gx(x)

    def shift(v):
        lo = jnp.min(v, 0, keepdims=True)
        return jnp.where(lo <= 0, v - lo + 1.0, v)

    return x, shift(s), shift(-s)


def solve(st: Structure, max_iter: int, tol: float, unroll: int = 1, search=None, start=None):
    """The IPM on ``st``: ``(best (x, s, z, res), iterations, found)``.

    ``search(best) -> found`` runs after every trip of the loop on the lowest-residual
    iterate (``start(best)`` gives ``found`` before any trip); a lane whose ``found[1]``
    is set stops there. The last trip's ``found`` is returned: it was computed on the
    final best iterate (a frozen lane's best does not move), so it is not run again."""
    it = initial_point(st)
    kkt, res = residuals(st, *it)
    state = State(it, kkt, res, (*it, res), jnp.zeros(res.shape, jnp.int32), res <= tol)
    found0 = () if search is None else start(state.best)

    def body(carry):
        state, trips, _ = carry
        for _ in range(unroll):
            state = iteration(st, tol, state)
        found = ()
        if search is not None:
            found = search(state.best)
            state = state._replace(done=state.done | found[1])
        return state, trips + 1, found

    def cond(carry):
        state, trips, _ = carry
        return jnp.any(~state.done) & (trips * unroll < max_iter)

    state, _, found = jax.lax.while_loop(cond, body, (state, jnp.int32(0), found0))
    return state.best, state.k, found


def kkt_adjoint(st: Structure, z, s, g):
    """The adjoint of the KKT conditions at a solution, for a cotangent ``g`` of x (paper
    eq. "derivative of KKT"): ``(a, v)`` with ``(Q + G' diag(w) G) a = g``, ``w = z / s``
    (capped at 1 / eps^2 where s vanishes) and ``v = w * G a``. A solver's VJP reads its
    parameters' cotangents off them: ``dL/dh = v``, ``dL/dG = -(z a' + v x')``,
    ``dL/dQ = -(a x' + x a')/2``, ``dL/dq = -a``."""
    tiny, eps = jnp.finfo(s.dtype).tiny, jnp.finfo(s.dtype).eps
    w = jnp.minimum(z / jnp.maximum(s, tiny), 1.0 / eps**2)
    a = st.solve(st.factor(w), g)
    return a, w * st.gx(a)
