"""The differentiable safety filter: u_rl in, a safe CAV action out (spec section 4)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxplatoon import cbf
from jaxplatoon.qp import solve_qp

FILTER_METHODS = ("ipm", "qpax", "exact")


@struct.dataclass
class SafetyInfo:
    """What the filter did at one state (batched under vmap)."""

    u_safe: jax.Array  # m/s^2, executed u minus u_rl
    slack: jax.Array  # (n_f,) follower slacks sigma_j
    h_cav: jax.Array  # m, s_c - tau v_c
    h_followers: jax.Array  # (n_f,) m, reduced-order follower CBFs
    margins: jax.Array  # (n_f + 4,) h - G w of each constraint (>= 0 when satisfied)
    infeasible: jax.Array  # bool: hard upper bounds below a_min; u = a_min was executed
    converged: jax.Array  # bool: solver status (True for "exact")
    iterations: jax.Array  # int32 solver iterations (0 for "exact" and "qpax")


def safety_filter(
    u_rl,
    state,
    f_hat,
    k: cbf.CBFGains,
    params,
    *,
    method: str = "ipm",
    followers: bool = True,
    **solver_options,
):
    """Project ``u_rl`` onto the CBF-QP's safe set: returns ``(u, SafetyInfo)``.

    Args:
      u_rl: the RL (or any) commanded CAV acceleration, scalar, m/s^2.
      state: :class:`~jaxplatoon.env.EnvState` (only ``s`` and ``v`` are read).
      f_hat: estimated accelerations of the HDVs, (n,) (entries cav-1 and cav+1.. read).
      k: :class:`~jaxplatoon.cbf.CBFGains` (use :func:`jaxplatoon.cbf.gains` on theta_cbf).
      params: :class:`~jaxplatoon.env.EnvParams` (cav, tau, a_min, a_max).
      method: "ipm" (default), "qpax" or "exact" (the structured closed form).
      followers: False keeps only the CAV's own constraints (no follower CBFs).

    When the hard upper bounds (CAV CBF, feasibility, a_max) fall below ``a_min`` the QP is
    infeasible: the filter returns ``u = a_min`` (full braking, the best effort for h_c),
    sets ``info.infeasible`` and passes a zero gradient. It never raises inside jit.

    Example:
      >>> import jax, jaxplatoon as jp
      >>> from jaxplatoon import cbf, safety
      >>> p = jp.make_params(); st = jp.equilibrium(p)
      >>> st = st.replace(s=st.s.at[2].set(5.0))          # CAV close behind its leader
      >>> k = cbf.gains(cbf.init_cbf_params(2), p.dt)
      >>> u, info = safety.safety_filter(3.0, st, jax.numpy.zeros(5), k, p)
      >>> round(float(u), 3)      # u <= (v_{c-1} - v_c + k_c h_c) / tau = (5 - 4.5) / 0.3
      1.667
    """
    if method not in FILTER_METHODS:
        raise ValueError(f"method must be one of {FILTER_METHODS}, got {method!r}")
    dtype = jnp.result_type(state.s.dtype, jnp.float32)
    u_rl = jnp.asarray(u_rl, dtype).reshape(())
    terms = cbf.cbf_terms(
        state.s,
        state.v,
        jnp.asarray(f_hat, dtype),
        k,
        params.cav,
        params.tau,
        params.a_min,
        params.a_max,
        followers,
    )
    infeasible = cbf.is_infeasible(terms)
    # A well-posed surrogate in infeasible lanes keeps the solver and its gradient finite;
    # its answer is discarded below.
    safe_terms = terms._replace(
        ub_cbf=jnp.where(infeasible, terms.a_max, terms.ub_cbf),
        ub_feas=jnp.where(infeasible, terms.a_max, terms.ub_feas),
    )
    converged, iterations = jnp.bool_(True), jnp.int32(0)
    if method == "exact":
        u_qp = cbf.solve_exact(safe_terms, u_rl)
        w = jnp.concatenate([(u_qp - u_rl)[None], cbf.slacks(safe_terms, u_qp)])
    else:
        Q, q, G, h = cbf.qp_matrices(safe_terms, u_rl)
        w, status = solve_qp(Q, q, G, h, method=method, return_info=True, **solver_options)
        u_qp = u_rl + w[0]
        if status is not None:
            converged, iterations = status.converged, status.iterations
    u = jnp.where(infeasible, terms.a_min, u_qp)
    w = jnp.where(infeasible, jnp.concatenate([(terms.a_min - u_rl)[None], w[1:]]), w)
    _, _, G, h = cbf.qp_matrices(terms, u_rl)  # margins against the true constraints
    info = SafetyInfo(
        u_safe=u - u_rl,
        slack=w[1:],
        h_cav=terms.h_cav,
        h_followers=terms.h_followers,
        margins=jax.lax.stop_gradient(h - G @ w),
        infeasible=infeasible,
        converged=converged,
        iterations=iterations,
    )
    return u, info


def safe_policy(base, theta_cbf=None, *, estimator="oracle", method="ipm", followers=True):
    """Wrap a controller so its action passes through the safety filter.

    Args:
      base: anything :func:`jaxplatoon.controllers.as_policy` accepts.
      theta_cbf: :class:`~jaxplatoon.cbf.CBFParams` (default: the paper's initial gains).
      estimator: "oracle" (the true HDV accelerations, :func:`jaxplatoon.env.true_accelerations`)
        or a callable ``(state, params) -> f_hat (n,)``.

    Returns a policy whose extras hold ``u_rl``, ``u_safe``, ``infeasible``, ``h_cav``.
    """
    from jaxplatoon.controllers import as_policy
    from jaxplatoon.env import true_accelerations

    base_policy = as_policy(base)
    if estimator == "oracle":
        estimate = true_accelerations
    elif callable(estimator):
        estimate = estimator
    else:
        raise ValueError(f"estimator must be 'oracle' or a callable, got {estimator!r}")

    def policy(key, obs, state, params):
        u_rl, extras = base_policy(key, obs, state, params)
        theta = theta_cbf
        if theta is None:
            theta = cbf.init_cbf_params(params.n - 1 - params.cav, params.dt)
        k = cbf.gains(theta, params.dt)
        u, info = safety_filter(
            u_rl, state, estimate(state, params), k, params, method=method, followers=followers
        )
        return u, dict(
            extras, u_rl=u_rl, u_safe=info.u_safe, infeasible=info.infeasible, h_cav=info.h_cav
        )

    return policy
