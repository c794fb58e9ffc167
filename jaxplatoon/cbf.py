"""CBF constraints of the safety layer in closed form (spec section 4, paper Sec. IV-C).

Reduced-order candidates with minimum time headway tau:
``h_c = s_c - tau v_c`` (CAV) and ``h_j = s_j - s_c - tau (v_j - v_c)`` (followers j > c).
Lie derivatives with the estimated HDV accelerations ``F_hat``:
``Lf h_c = v_{c-1} - v_c``, ``Lg h_c = -tau``,
``Lf h_j = v_{j-1} - v_j - v_{c-1} + v_c - tau F_hat_j``, ``Lg h_j = tau``.

The QP in ``w = (u_safe, sigma_{c+1..n-1})`` (paper eq. "safe QL"):
``min u_safe^2 + sum_j b_j sigma_j^2`` subject to
  CAV CBF (hard)      ``Lf h_c + Lg h_c (u_rl + u_safe) + k_c h_c >= 0``,
  follower CBFs       ``Lf h_j + Lg h_j (u_rl + u_safe) + k_j h_j + sigma_j >= 0``,
  feasibility (hard)  ``u_rl + u_safe <= F_hat_{c-1} + k_f (v_{c-1} - v_c - tau a_min)``,
  actuator (hard)     ``a_min <= u_rl + u_safe <= a_max``,
assembled as ``min 1/2 w'Qw + q'w s.t. G w <= h`` with rows in that order
(CAV, followers..., feasibility, upper actuator, lower actuator).

In the total action ``u = u_rl + u_safe`` the QP is one-dimensional: the optimal slacks are
``sigma_j = max(0, -(c_j + tau u))`` with ``c_j = Lf h_j + k_j h_j``, leaving the convex
piecewise quadratic ``(u - u_rl)^2 + sum_j b_j max(0, -(c_j + tau u))^2`` on the interval
``[a_min, min(ub_cbf, ub_feas, a_max)]``; :func:`solve_exact` minimises it exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxplatoon.qp.arrow import ArrowQP


@struct.dataclass
class CBFGains:
    """Positive CBF gains: ``k_cav`` (), ``k_followers`` (n_f,), ``k_feas`` ()."""

    k_cav: jax.Array
    k_followers: jax.Array
    k_feas: jax.Array


@struct.dataclass
class CBFParams:
    """Trainable raw parameters theta_cbf; :func:`gains` maps them to :class:`CBFGains`.

    CBF gains ``k = (1/dt) sigmoid(raw)`` lie in (0, 1/dt], so ``k dt <= 1`` and the
    discrete-time invariance ``h(t+1) >= (1 - k dt) h(t) >= 0`` holds; ``k_f = softplus(raw)``.
    """

    raw_cav: jax.Array
    raw_followers: jax.Array
    raw_feas: jax.Array


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


def _raw_gain(k, dt, name):
    """The sigmoid parameter of a CBF gain ``k`` in (0, 1/dt] (checked where concrete)."""
    if all(isinstance(x, int | float) for x in (dt, k)) and not 0 < k * dt <= 1:
        raise ValueError(f"{name} must be in (0, 1/dt] = (0, {1 / dt}], got {k}")
    return _logit(jnp.clip(jnp.float32(k) * dt, 1e-6, 1 - 1e-6))


def init_cbf_params(
    n_followers: int, dt: float = 0.1, k_cbf=1.0, k_feas=10.0, k_cav=None
) -> CBFParams:
    """theta_cbf at the initial gains ``k_cbf`` (the followers, and the CAV where ``k_cav``
    is None), ``k_cav`` and ``k_feas``, by default the paper's {1, 1, ..., 10}. Any
    argument may be traced; concrete ones are checked."""
    raw = _raw_gain(k_cbf, dt, "k_cbf")
    if isinstance(k_feas, int | float) and k_feas <= 0:
        raise ValueError(f"k_feas must be > 0, got {k_feas}")
    return CBFParams(
        raw_cav=raw if k_cav is None else _raw_gain(k_cav, dt, "k_cav"),
        raw_followers=jnp.full((n_followers,), raw),
        raw_feas=jnp.log(jnp.expm1(jnp.float32(k_feas))),
    )


def gains(theta: CBFParams, dt) -> CBFGains:
    """The smooth reparameterisation theta_cbf -> positive gains."""
    return CBFGains(
        k_cav=jax.nn.sigmoid(theta.raw_cav) / dt,
        k_followers=jax.nn.sigmoid(theta.raw_followers) / dt,
        k_feas=jax.nn.softplus(theta.raw_feas),
    )


class CBFTerms(NamedTuple):
    """Everything the QP needs, in the 1-D form (units m/s^2 unless noted)."""

    h_cav: jax.Array  # m
    h_followers: jax.Array  # (n_f,) m
    ub_cbf: jax.Array  # CAV CBF upper bound on u
    ub_feas: jax.Array  # feasibility upper bound on u
    c_followers: jax.Array  # (n_f,) Lf h_j + k_j h_j, m/s
    tau: jax.Array  # s
    a_min: jax.Array
    a_max: jax.Array


def cbf_values(s, v, cav: int, tau):
    """The CBF candidates at one state: ``(h_c, h_followers (n_f,))`` in m, with
    ``h_c = s_c - tau v_c`` and ``h_j = s_j - s_c - tau (v_j - v_c)``."""
    c = cav
    return s[c] - tau * v[c], s[c + 1 :] - s[c] - tau * (v[c + 1 :] - v[c])


def cbf_terms(
    s, v, f_hat, k: CBFGains, cav: int, tau, a_min, a_max, followers: bool = True
) -> CBFTerms:
    """CBF values, Lie derivatives and bounds from one platoon state.

    Args:
      s, v: spacings and speeds, (n,). f_hat: estimated accelerations, (n,); entries
        ``cav - 1`` (feasibility) and ``cav + 1 ..`` (followers) are read. k: gains.
      followers: False drops the follower CBFs (the CAV-only filter, n_f = 0).
    """
    c = cav
    if not followers:
        s, v, f_hat = s[: c + 1], v[: c + 1], f_hat[: c + 1]
        k = k.replace(k_followers=k.k_followers[:0])
    h_cav, h_f = cbf_values(s, v, c, tau)
    lf_cav = v[c - 1] - v[c]
    lf_f = v[c:-1] - v[c + 1 :] - v[c - 1] + v[c] - tau * f_hat[c + 1 :]
    ub_cbf = (lf_cav + k.k_cav * h_cav) / tau
    ub_feas = f_hat[c - 1] + k.k_feas * (v[c - 1] - v[c] - tau * a_min)
    return CBFTerms(
        h_cav=h_cav,
        h_followers=h_f,
        ub_cbf=ub_cbf,
        ub_feas=ub_feas,
        c_followers=lf_f + k.k_followers * h_f,
        tau=jnp.asarray(tau, h_cav.dtype),
        a_min=jnp.asarray(a_min, h_cav.dtype),
        a_max=jnp.asarray(a_max, h_cav.dtype),
    )


def upper_bound(t: CBFTerms) -> jax.Array:
    """The tightest hard upper bound on the total action u."""
    return jnp.minimum(jnp.minimum(t.ub_cbf, t.ub_feas), t.a_max)


def is_infeasible(t: CBFTerms) -> jax.Array:
    """True when the hard upper bounds fall below a_min."""
    return upper_bound(t) < t.a_min


def feasible_surrogate(t: CBFTerms) -> tuple[CBFTerms, jax.Array]:
    """The infeasible-QP fallback, part one: ``(terms, infeasible)`` where infeasible lanes'
    hard upper bounds are relaxed to a_max, a well-posed QP that keeps solvers and their
    gradients finite. Its answer is discarded there: :func:`fallback_action`."""
    infeasible = is_infeasible(t)
    relaxed = t._replace(
        ub_cbf=jnp.where(infeasible, t.a_max, t.ub_cbf),
        ub_feas=jnp.where(infeasible, t.a_max, t.ub_feas),
    )
    return relaxed, infeasible


def fallback_action(t: CBFTerms, infeasible, u) -> jax.Array:
    """The infeasible-QP fallback, part two: full braking ``a_min`` (the best effort for
    h_c) where the QP is infeasible, with zero gradient; ``u`` elsewhere."""
    return jnp.where(infeasible, t.a_min, u)


def arrow_form(t: CBFTerms, u_rl, b=None):
    """The QP in ``w = (u_safe, sigma)`` as an arrowhead QP (:class:`jaxplatoon.qp.arrow.ArrowQP`):
    ``min 1/2 q0 u_safe^2 + 1/2 sum_r d_r y_r^2 s.t. a_r u_safe + e_r y_r <= h_r``, one row
    per constraint (CAV, followers..., feasibility, upper actuator, lower actuator), p =
    n_f + 4. ``y_r`` is sigma_j on follower row j; the other rows touch only u_safe
    (``e_r = 0``, a placeholder ``y_r`` with ``d_r = 1`` that stays 0)."""
    nf = t.c_followers.shape[-1]
    dtype = t.h_cav.dtype
    b = jnp.ones((nf,), dtype) if b is None else jnp.asarray(b, dtype)
    tau = t.tau
    one, zero = jnp.ones((1,), dtype), jnp.zeros((1,), dtype)
    tau1 = tau * one
    return ArrowQP(
        q0=jnp.asarray(2.0, dtype),
        d=jnp.concatenate([one, 2.0 * b, one, one, one]),
        # tau u_safe <= tau (ub_cbf - u_rl);  -tau u_safe - sigma_j <= c_j + tau u_rl
        a=jnp.concatenate([tau1, -tau * jnp.ones((nf,), dtype), one, one, -one]),
        e=jnp.concatenate([zero, -jnp.ones((nf,), dtype), zero, zero, zero]),
        h=jnp.concatenate(
            [
                (tau * (t.ub_cbf - u_rl))[None],
                t.c_followers + tau * u_rl,
                jnp.stack([t.ub_feas - u_rl, t.a_max - u_rl, u_rl - t.a_min]),
            ]
        ),
    )


def qp_matrices(t: CBFTerms, u_rl, b=None):
    """The generic QP ``(Q, q, G, h)`` in ``w = (u_safe, sigma)``, with m = 1 + n_f and
    p = n_f + 4 rows (CAV, followers, feasibility, upper actuator, lower actuator): the
    dense form of :func:`arrow_form`."""
    aq = arrow_form(t, u_rl, b)
    nf = t.c_followers.shape[-1]
    Q = jnp.diag(jnp.concatenate([aq.q0[None], aq.d[1 : 1 + nf]]))
    rows = jnp.arange(aq.h.shape[-1])[:, None] == jnp.arange(1, 1 + nf)[None, :]
    G = jnp.concatenate([aq.a[:, None], jnp.where(rows, aq.e[:, None], 0.0)], axis=1)
    return Q, jnp.zeros((1 + nf,), Q.dtype), G, aq.h


def slacks(t: CBFTerms, u) -> jax.Array:
    """Optimal follower slacks for total action u: ``max(0, -(c_j + tau u))``, (n_f,)."""
    return jnp.maximum(0.0, -(t.c_followers + t.tau * u))


def objective(t: CBFTerms, u_rl, u, b=None) -> jax.Array:
    """The QP objective with the slacks eliminated."""
    sig = slacks(t, u)
    b = jnp.ones_like(sig) if b is None else b
    return (u - u_rl) ** 2 + jnp.sum(b * sig**2)


def solve_exact(t: CBFTerms, u_rl, b=None) -> jax.Array:
    """Exact minimiser u of the 1-D convex piecewise quadratic on [a_min, upper_bound].

    For each set A of followers whose slack is active the stationary point is
    ``u_A = (u_rl - tau sum_A b_j c_j) / (1 + tau^2 sum_A b_j)``. The unconstrained
    minimiser is the candidate whose own active set is A (``c_j + tau u_A < 0`` exactly
    for j in A): the objective's derivative is increasing, so that candidate is its root.
    By convexity the constrained minimiser is its clip to the interval. The candidate is
    chosen by that consistency test rather than by comparing objective values, which tie
    in float32 (costs of order 10^2 carry errors of order 10^-5) and picked a wrong
    candidate; where round-off leaves no candidate consistent (u at a breakpoint, where
    neighbouring candidates agree) the one with the fewest inconsistent followers is
    taken. 2^n_f candidates, differentiable through the selected one. Assumes a feasible
    interval (see :func:`is_infeasible`).
    """
    nf = t.c_followers.shape[-1]
    dtype = t.h_cav.dtype
    b = jnp.ones((nf,), dtype) if b is None else b
    lo, hi = t.a_min, jnp.maximum(upper_bound(t), t.a_min)
    masks = jnp.array([[(a >> j) & 1 for j in range(nf)] for a in range(2**nf)], dtype)
    if nf == 0:
        masks = jnp.zeros((1, 0), dtype)
    num = u_rl - t.tau * (masks @ (b * t.c_followers))
    den = 1.0 + t.tau**2 * (masks @ b)
    stationary = num / den
    active = (t.c_followers + t.tau * stationary[:, None]) < 0  # (2^n_f, n_f)
    mismatches = jnp.sum(active != (masks > 0), axis=-1)
    best = jnp.argmin(jax.lax.stop_gradient(mismatches))
    return jnp.clip(stationary[best], lo, hi)
