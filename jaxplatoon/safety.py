"""The differentiable safety filter: u_rl in, a safe CAV action out (spec section 4)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxplatoon import barriers, cbf
from jaxplatoon.qp import arrow, solve_qp


def _solve_exact(terms, u_rl, b, dtype, options):
    """The structured closed form (:func:`jaxplatoon.cbf.solve_exact`)."""
    if options:
        raise ValueError(f"the exact solution takes no options, got {sorted(options)}")
    u_qp = cbf.solve_exact(terms, u_rl, b)
    w = jnp.concatenate([(u_qp - u_rl)[None], cbf.slacks(terms, u_qp)])
    return u_qp, w, jnp.bool_(True), jnp.int32(0)


def _solve_ipm(terms, u_rl, b, dtype, options):
    """The structured interior-point method (:func:`jaxplatoon.qp.arrow.solve`)."""
    nf = b.shape[-1]
    (du, y), status = arrow.solve(cbf.arrow_form(terms, u_rl, b), **_ipm_options(dtype, options))
    w = jnp.concatenate([du[None], y[1 : 1 + nf]])
    return u_rl + du, w, status.converged, status.iterations


def _solve_qpax(terms, u_rl, b, dtype, options):
    """The dense QP through ``qpax`` (:func:`jaxplatoon.qp.solve_qp`; LAPACK inside)."""
    Q, q, G, h = cbf.qp_matrices(terms, u_rl, b)
    w, status = solve_qp(Q, q, G, h, method="qpax", return_info=True, **options)
    if status is None:
        return u_rl + w[0], w, jnp.bool_(True), jnp.int32(0)
    return u_rl + w[0], w, status.converged, status.iterations


# The safety layer's QP solvers: ``solve(terms, u_rl, b, dtype, options) -> (u_qp, w,
# converged, iterations)``, chosen once by name (:func:`layer_solver`).
LAYER_SOLVERS = {"ipm": _solve_ipm, "qpax": _solve_qpax, "exact": _solve_exact}
FILTER_METHODS = tuple(LAYER_SOLVERS)


def layer_solver(method):
    """The solver of :data:`LAYER_SOLVERS` called ``method`` (or ``method`` itself, a solver
    already chosen); the one place a method name is checked."""
    if callable(method):
        return method
    try:
        return LAYER_SOLVERS[method]
    except (KeyError, TypeError):
        raise ValueError(f"method must be one of {FILTER_METHODS}, got {method!r}") from None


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
    invalid: jax.Array  # bool: a non-finite input (u_rl, state, f_hat); u = a_min was executed


def safety_filter(
    u_rl,
    state,
    f_hat,
    k: cbf.CBFGains,
    params,
    *,
    method: str = "ipm",
    followers: bool = True,
    slack_weight=1.0,
    **solver_options,
):
    """Project ``u_rl`` onto the CBF-QP's safe set: returns ``(u, SafetyInfo)``.

    Args:
      u_rl: the RL (or any) commanded CAV acceleration, scalar, m/s^2.
      state: :class:`~jaxplatoon.env.EnvState` (only ``s`` and ``v`` are read).
      f_hat: estimated accelerations of the HDVs, (n,) (entries cav-1 and cav+1.. read).
      k: :class:`~jaxplatoon.cbf.CBFGains` (use :func:`jaxplatoon.cbf.gains` on theta_cbf).
      params: :class:`~jaxplatoon.env.EnvParams` (cav, tau, a_min, a_max, and the CAV
        barrier of :data:`jaxplatoon.barriers.BARRIERS` it names, with its b_lead).
      method: "ipm" (default: the structured interior-point method of
        :mod:`jaxplatoon.qp.arrow` on the arrowhead form of the QP), "qpax" (the dense QP
        through ``qpax``) or "exact" (the structured closed form): a name of
        :data:`LAYER_SOLVERS`, or the solver :func:`layer_solver` chose.
      **solver_options: for "ipm", ``max_iter``, ``tol``, ``unroll``, ``polish`` and
        ``finish_early`` (see :func:`jaxplatoon.qp.arrow.solve`); for "qpax", the keywords
        of :func:`jaxplatoon.qp.solve_qp`.
      followers: False keeps only the CAV's own constraints (no follower CBFs).
      slack_weight: the penalty b_j on every follower slack (the paper's 1; may be traced).
        Since Lg h_j = tau, the QP corrects only ``b tau^2 / (1 + b tau^2)`` of a violated
        follower CBF through u (8.3 % at b = 1, tau = 0.3 s) and leaves the rest in the
        slack; a larger b protects the followers more firmly.

    When the hard upper bounds (CAV CBF, feasibility, a_max) fall below ``a_min`` the QP is
    infeasible: the filter returns ``u = a_min`` (full braking, the best effort for h_c),
    sets ``info.infeasible`` and passes a zero gradient. A non-finite input (NaN or inf in
    ``u_rl``, the state's spacings or speeds, or ``f_hat``) gets the same fallback, with
    ``info.invalid`` and ``info.infeasible`` set, every other field finite (computed on
    the input with its non-finite entries replaced by 0) and a zero gradient. Finite
    extreme states (spacings at or below 0, speeds of 0 or above any limit) are solved as
    they are. It never raises inside jit and never returns a NaN.

    Example:
      >>> import jax, jaxplatoon as jp
      >>> from jaxplatoon import cbf, safety
      >>> p = jp.make_params(jp.PlatoonConfig(barrier="paper")); st = jp.equilibrium(p)
      >>> st = st.replace(s=st.s.at[2].set(5.0))          # CAV close behind its leader
      >>> k = cbf.gains(cbf.init_cbf_params(2), p.dt)
      >>> u, info = safety.safety_filter(3.0, st, jax.numpy.zeros(5), k, p)
      >>> round(float(u), 3)      # u <= (v_{c-1} - v_c + k_c h_c) / tau = (5 - 4.5) / 0.3
      1.667
    """
    solve = layer_solver(method)
    dtype = jnp.result_type(state.s.dtype, jnp.float32)
    u_rl = jnp.asarray(u_rl, dtype).reshape(())
    inputs = (u_rl, *(jnp.asarray(x, dtype) for x in (state.s, state.v, f_hat)))
    invalid = ~jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in inputs]))
    u_rl, s, v, f_hat = (jnp.where(jnp.isfinite(x), x, 0.0) for x in inputs)
    terms = barriers.barrier(params).terms(s, v, f_hat, k, params, followers)
    safe_terms, infeasible = cbf.feasible_surrogate(terms)
    infeasible = infeasible | invalid
    nf = safe_terms.c_followers.shape[-1]
    b = jnp.full((nf,), _positive(slack_weight), dtype)
    u_qp, w, converged, iterations = solve(safe_terms, u_rl, b, dtype, solver_options)
    u = cbf.fallback_action(terms, infeasible, u_qp)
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
        invalid=invalid,
    )
    return u, info


def _positive(slack_weight):
    """``slack_weight``, checked where it is a Python number (a traced one is data)."""
    if isinstance(slack_weight, int | float) and not slack_weight > 0:
        raise ValueError(f"slack_weight must be > 0, got {slack_weight}")
    return slack_weight


def _ipm_options(dtype, options):
    """The safety layer's IPM settings (:func:`jaxplatoon.qp.arrow.solve`): ``max_iter``
    and ``tol`` (the CBF-QP's own defaults, :func:`jaxplatoon.qp.arrow.default_max_iter`),
    ``unroll`` (1), ``polish`` (True) and ``finish_early`` (True)."""
    options = dict(options)
    out = {
        "max_iter": int(options.pop("max_iter", arrow.default_max_iter(dtype))),
        "tol": float(options.pop("tol", arrow.default_tol(dtype))),
        "unroll": int(options.pop("unroll", 1)),
        "polished": bool(options.pop("polish", True)),
        "finish_early": bool(options.pop("finish_early", True)),
    }
    if options:
        raise ValueError(f"unknown ipm options {sorted(options)}")
    return out


def init_theta(n_followers: int, dt=0.1, k_cbf=1.0, k_feas=10.0, k_cav=None) -> cbf.CBFParams:
    """The layer's trainable theta_cbf at the initial gains ``k_cbf`` (the followers, and
    the CAV where ``k_cav`` is None), ``k_cav`` and ``k_feas``: by default the paper's
    {1, ..., 1, 10}. The gains may be traced."""
    return cbf.init_cbf_params(n_followers, dt, k_cbf, k_feas, k_cav)


def initial_theta(params) -> cbf.CBFParams:
    """theta_cbf before training for a layer on ``params``: the paper's initial gains, the
    CAV row's the barrier's own (:data:`jaxplatoon.barriers.BARRIERS`; the robust one's
    1/dt), as ``train`` initialises it."""
    k_cav = barriers.barrier(params).init_k_cav(params.dt)
    return init_theta(params.n - 1 - params.cav, params.dt, k_cav=k_cav)


def gain_summary(theta_cbf: cbf.CBFParams, dt, cav: int | None = None) -> dict:
    """Every gain theta_cbf stands for, as scalars to log: ``k_cav``, ``k_feas`` and, when
    the CAV's index ``cav`` is given, each follower's ``k_<vehicle>`` (e.g. ``k_3``)."""
    k = cbf.gains(theta_cbf, dt)
    out = {"k_cav": k.k_cav, "k_feas": k.k_feas}
    if cav is not None:
        for i in range(k.k_followers.shape[-1]):
            out[f"k_{cav + 1 + i}"] = k.k_followers[..., i]
    return out


ACTIVE_TOL = 1e-3  # a row counts as active when its margin h - G w is at most this


def row_names(n: int, cav: int) -> tuple[str, ...]:
    """Names of the QP's rows in :attr:`SafetyInfo.margins` order: ``cav`` (the CAV CBF),
    ``follower_<j>`` for each follower j, ``feasibility``, ``upper`` and ``lower`` (the
    actuator bounds)."""
    return ("cav", *(f"follower_{j}" for j in range(cav + 1, n)), "feasibility", "upper", "lower")


def active_rows(info: SafetyInfo, tol: float = ACTIVE_TOL) -> jax.Array:
    """Which rows bind at the filter's solution, (..., n_f + 4) bool in :func:`row_names`
    order: margin ``h - G w <= tol``. A follower row with a positive slack binds (the
    slack absorbs its violation). :func:`no_safety_layer` reports only its actuator rows
    (where it clipped)."""
    return info.margins <= tol


def safe_action(theta_cbf: cbf.CBFParams, u, state, f_hat, params, method: str = "ipm", **options):
    """An action through the safety layer: ``(u_executed, SafetyInfo)``.

    The one path every caller takes (:func:`safe_policy`, the trainer's safe mean and
    executed action, a trained policy): theta_cbf mapped to its gains
    (:func:`jaxplatoon.cbf.gains`), then :func:`safety_filter` with ``method``.
    Differentiable in ``theta_cbf``, ``u``, ``state`` and ``f_hat``.
    """
    k = cbf.gains(theta_cbf, params.dt)
    return safety_filter(u, state, f_hat, k, params, method=method, **options)


def mean_then_sample(action, theta_cbf, mu, sample, state, f_hat, params, **options):
    """The layer ``action`` at the actor's mean ``mu``, then at the action ``sample(mu_s)``
    drawn around its safe mean: ``(mu_s, info_mean, a, u, info)``, ``u`` the layer's
    answer at ``a = sample(mu_s)``.

    Both solves run as the two trips of one ``lax.scan``, so a compiled program holds the
    layer's graph once instead of twice (the rollout's and a trained policy's two passes
    were the largest part of their programs). The values are those of two calls to float
    round-off: XLA fuses, and so rounds, the loop's kernels differently."""
    dtype = jnp.result_type(state.s.dtype, jnp.float32)  # the filter's own (safety_filter)

    def trip(u_in, first):
        u_out, info = action(theta_cbf, u_in, state, f_hat, params, **options)
        return jnp.where(first, sample(u_out), u_in).astype(dtype), (u_in, u_out, info)

    u0 = jnp.asarray(mu, dtype).reshape(())
    _, (u_in, u_out, info) = jax.lax.scan(trip, u0, jnp.array([True, False]))
    first, second = (jax.tree.map(lambda x, i=i: x[i], info) for i in (0, 1))
    return u_out[0], first, u_in[1], u_out[1], second


def no_safety_layer(theta_cbf, u, state, f_hat, params, method=None, slack_weight=None):
    """The identity filter (PPO without a safety layer): ``u`` saturated to the actuator box,
    with the same :class:`SafetyInfo` fields (nothing infeasible, no slack). A non-finite
    ``u`` executes ``a_min`` and sets ``info.invalid``, as the layer does."""
    del theta_cbf, f_hat, method, slack_weight
    u = jnp.asarray(u, jnp.result_type(state.s.dtype, jnp.float32)).reshape(())
    invalid = ~jnp.isfinite(u)
    u = jnp.where(invalid, params.a_min, u)
    u_exec = jnp.clip(u, params.a_min, params.a_max)
    nf = params.n - 1 - params.cav
    h_cav, h_f = barriers.barrier_values(state.s, state.v, params)
    # no CBF or feasibility rows; the actuator rows' margins are how far u lies inside
    box = jnp.stack([params.a_max - u, u - params.a_min]).astype(u.dtype)
    info = SafetyInfo(
        u_safe=u_exec - u,
        slack=jnp.zeros((nf,), u.dtype),
        h_cav=h_cav,
        h_followers=h_f,
        margins=jnp.concatenate([jnp.full((nf + 2,), jnp.inf, u.dtype), box]),
        infeasible=jnp.bool_(False),
        converged=jnp.bool_(True),
        iterations=jnp.int32(0),
        invalid=invalid,
    )
    return u_exec, info


def make_safe_action(method: str | None, slack_weight: float = 1.0):
    """``safe_action`` with its method (and, as a default the caller may override, the
    follower slack weight) bound, or :func:`no_safety_layer` for None: chosen once, so
    callers never test for the missing layer again."""
    if method is None:
        return no_safety_layer
    solver, bound = layer_solver(method), slack_weight  # the name is checked here, once

    def action(theta_cbf, u, state, f_hat, params, slack_weight=bound):
        return safe_action(theta_cbf, u, state, f_hat, params, solver, slack_weight=slack_weight)

    return action


def safe_policy(
    base,
    theta_cbf=None,
    *,
    estimator=None,
    si_state=None,
    method="ipm",
    followers=True,
    slack_weight=1.0,
):
    """Wrap a controller so its action passes through the safety layer.

    Args:
      base: anything :func:`jaxplatoon.controllers.as_policy` accepts.
      theta_cbf: :class:`~jaxplatoon.cbf.CBFParams` (default: :func:`initial_theta`, the
        paper's initial gains with the barrier's own CAV gain).
      estimator: a :class:`jaxplatoon.si.Estimator` (default: the oracle, the true HDV
        accelerations) and ``si_state``, its state for this platoon.
      method, followers, slack_weight: as :func:`safety_filter`.

    Returns a policy whose extras hold ``u_rl``, ``u_safe``, ``infeasible``, ``h_cav``.
    """
    from jaxplatoon.controllers import as_policy

    base_policy = as_policy(base)
    if estimator is None:
        from jaxplatoon.env import true_accelerations

        def predict(si_state, state, params):
            del si_state
            return true_accelerations(state, params)
    elif hasattr(estimator, "predict"):
        predict = estimator.predict
    else:
        raise ValueError(f"estimator must be a jaxplatoon.si.Estimator, got {estimator!r}")

    def policy(key, obs, state, params):
        u_rl, extras = base_policy(key, obs, state, params)
        theta = initial_theta(params) if theta_cbf is None else theta_cbf
        f_hat = predict(si_state, state, params)
        u, info = safe_action(
            theta,
            u_rl,
            state,
            f_hat,
            params,
            method,
            followers=followers,
            slack_weight=slack_weight,
        )
        return u, dict(
            extras, u_rl=u_rl, u_safe=info.u_safe, infeasible=info.infeasible, h_cav=info.h_cav
        )

    return policy
