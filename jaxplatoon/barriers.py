"""The CAV barriers of the safety layer: the paper's, and one robust to the car ahead.

A barrier turns one platoon state into the QP's :class:`~jaxplatoon.cbf.CBFTerms`; the
layer's rows, solvers and fallback are the same for every barrier. :data:`BARRIERS` is the
table, chosen by ``PlatoonConfig.barrier`` (``EnvParams.barrier``):

- ``"paper"``: ``h_c = s_c - tau v_c`` with the feasibility row driven by the estimated
  acceleration of the car ahead (:func:`jaxplatoon.cbf.cbf_terms`).
- ``"robust"`` (the default, chosen by the reproduction's "Robust to the car ahead"): a
  discrete-time barrier that needs no estimate of the car ahead, only its
  stated braking bound ``b_lead`` (m/s^2). With the exact braking distance of this
  simulator's explicit-Euler update (the speed floor at 0),
  ``D_b(v) = dt sum_{k>=0} max(0, v - k dt b)``, the CAV's braking ``B = min(-a_min,
  b_lead)`` and a standstill gap ``d0``, the safe set is ``h_r >= 0`` with

      h_r = min(s_c, s_c + D_{b_lead}(v_{c-1}) - D_B(v_c)) - d0,

  the smallest gap ahead of the CAV, less ``d0``, if from now on the car ahead brakes at
  ``b_lead`` and the CAV at ``B``. The rows ask that the next state keep
  ``h_r(x') >= T_gamma(h_r(x))`` (:func:`robust_target`: ``(1 - gamma) h + gamma MARGIN``
  above ``MARGIN``, ``h`` below it; CAV row ``gamma = k_cav dt``, feasibility row 1) for
  *every* acceleration of the car ahead in ``[-b_lead, inf)``; both are upper bounds on u
  in closed form (:func:`robust_terms`). From any state braking at ``a_min`` meets both,
  and a state in the safe set stays there: the proof is in ``docs/method.md`` ("A barrier
  robust to the car ahead").

The CAV row's gain starts at ``1/dt`` for the robust barrier (``gamma = 1``, the row is
then the one-step shield ``h_r(x') >= min(h_r, MARGIN)``, as RSS acts only at its safe
distance), not at
the paper's 1/s (``TrainConfig.init_k_cav`` sets it). Its safe set already assumes the car
ahead brakes at ``b_lead`` from now on, so along that worst case ``h_r`` falls by about
``dt v_c (1 + u/B)`` a step, and a row of gain ``gamma`` lets the CAV hold its speed only
where ``h_r >= dt v_c / gamma``: 15 m at 15 m/s for the paper's ``gamma = 0.1``, which
made the CAV brake at the equilibrium (safe RL, 3 seeds: return -253 against -156 at
``gamma = 1`` and -159 with the paper's barrier; ``docs/method.md``). At ``gamma = 1``
the gain's sigmoid is saturated and training leaves it there.

The follower rows are the paper's in both (soft, with slacks, driven by ``F_hat_j``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import cbf
from jaxplatoon.config import BARRIERS as BARRIER_NAMES

# m: float32 round-off of h_r. Its terms are distances of up to a few hundred m (ulp up to
# ~3e-5 m) and a row combines about six of them, so a row that a_min meets exactly in exact
# arithmetic may come out missed by up to ~2e-4 m (1e-4 m was exceeded once in 1.6e8
# adversarial steps): a bound whose row a_min misses by at most ROUND_OFF is a_min. The
# action is the same either way (the infeasible fallback brakes at a_min too); the snap
# only keeps round-off from being counted as an infeasible QP. The rows hold h_r at MARGIN
# above S's boundary once it is there, so that the round-off a state riding the boundary
# gathers over a braking (<= 60 steps of ~1e-5 m) cannot take it below 0.
ROUND_OFF = 1e-3
MARGIN = 1e-2


def braking_distance(v, decel, dt, xp=jnp):
    """The distance a vehicle at speed ``v`` covers while braking at ``decel`` under this
    simulator's update (``x += dt v``, then ``v = max(0, v - dt decel)``) until it stops:
    ``D(v) = dt sum_{k>=0} max(0, v - k dt decel)``, in closed form
    ``dt^2 decel (n + 1)(x - n/2)`` with ``x = v / (dt decel)``, ``n = floor(x)``.

    ``xp`` is the array namespace (NumPy for a config's check, before JAX may start).
    Continuous, piecewise linear and increasing in ``v >= 0`` (slope ``dt (n + 1)``), so
    convex; ``v^2 / (2 decel) + v dt / 2 <= D(v) <= that + dt^2 decel / 8``.
    """
    x = xp.maximum(v, 0.0) / (dt * decel)
    n = xp.floor(x)
    return dt * dt * decel * (n + 1.0) * (x - 0.5 * n)


def max_speed_for(distance, decel, dt):
    """The largest speed ``v >= 0`` with ``braking_distance(v) <= distance`` (for
    ``distance >= 0``): ``D`` is the maximum of its pieces' lines ``L_n``, so its inverse
    is the minimum of theirs, ``x = r / (n + 1) + n / 2`` with ``r = distance / (dt^2
    decel)``. The minimum is taken over the piece the square root points at and its two
    neighbours, so round-off in that piece's index cannot raise the answer."""
    r = jnp.maximum(distance, 0.0) / (dt * dt * decel)
    n0 = jnp.floor(0.5 * (jnp.sqrt(1.0 + 8.0 * r) - 1.0))
    pieces = jnp.maximum(n0 + jnp.arange(-1.0, 2.0), 0.0)
    x = jnp.min(r / (pieces + 1.0) + 0.5 * pieces)
    return x * dt * decel


def cav_braking(a_min, b_lead):
    """``B = min(-a_min, b_lead)``: the CAV's braking the robust barrier plans with (no
    harder than the car ahead's bound, so the gap's minimum is at the start or the end)."""
    return jnp.minimum(-a_min, b_lead)


def robust_h(s, v, params):
    """``h_r`` of the CAV (m) at spacings ``s`` and speeds ``v`` (n,)."""
    c, dt = params.cav, params.dt
    B = cav_braking(params.a_min, params.b_lead)
    end = s[c] + braking_distance(v[c - 1], params.b_lead, dt) - braking_distance(v[c], B, dt)
    return jnp.minimum(s[c], end) - params.standstill_gap


def _speed_bound(budget, v_c, B, params):
    """The bound on u from ``D_B(v_c') <= budget`` with ``v_c' = max(0, v_c + dt u)``;
    below ``a_min`` (infeasible) when ``budget < 0``, where no speed is small enough, and
    ``a_min`` itself where braking at ``a_min`` misses the row by at most ``ROUND_OFF``."""
    dt, a_min = params.dt, params.a_min
    ub = (max_speed_for(budget, B, dt) - v_c) / dt
    ub = jnp.where(budget >= 0.0, ub, a_min + budget / (dt * dt))
    miss = braking_distance(jnp.maximum(v_c + dt * a_min, 0.0), B, dt) - budget
    return jnp.where((ub < a_min) & (miss <= ROUND_OFF), a_min, ub)


def robust_target(h, gamma):
    """``T(h) = h - gamma max(0, h - MARGIN)``: what the row asks of ``h_r(x')``. ``T(h) <=
    h``, which braking at a_min always reaches; above MARGIN it is the discrete-time CBF
    ``(1 - gamma) h + gamma MARGIN``, so ``{h_r >= MARGIN}`` is invariant as well as S."""
    return h - gamma * jnp.maximum(h - MARGIN, 0.0)


def robust_terms(s, v, f_hat, k: cbf.CBFGains, params, followers: bool = True) -> cbf.CBFTerms:
    """The QP terms of the robust barrier: the paper's follower rows
    (:func:`jaxplatoon.cbf.cbf_terms`), with the CAV and feasibility rows

        u <= (V(R_gamma) - v_c) / dt,  R_gamma = s_c' - d0 - T_gamma(h_r) + D_b(v_l^-),

    ``V = max_speed_for(., B)``, ``s_c' = s_c + dt (v_{c-1} - v_c)`` (the next gap, which u
    cannot change), ``v_l^- = max(0, v_{c-1} - dt b_lead)`` (the slowest next speed of the
    car ahead), ``T_gamma`` :func:`robust_target`, ``gamma = k_cav dt`` for the CAV row and
    1 for the feasibility row."""
    t = paper_terms(s, v, f_hat, k, params, followers)
    c, dt, b = params.cav, params.dt, params.b_lead
    B = cav_braking(params.a_min, b)
    h = robust_h(s, v, params)
    v_lead_min = jnp.maximum(v[c - 1] - dt * b, 0.0)
    budget = s[c] + dt * (v[c - 1] - v[c]) - params.standstill_gap
    budget = budget + braking_distance(v_lead_min, b, dt)
    return t._replace(
        h_cav=h,
        ub_cbf=_speed_bound(budget - robust_target(h, k.k_cav * dt), v[c], B, params),
        ub_feas=_speed_bound(budget - robust_target(h, 1.0), v[c], B, params),
    )


def paper_terms(s, v, f_hat, k: cbf.CBFGains, params, followers: bool = True) -> cbf.CBFTerms:
    """The paper's terms (:func:`jaxplatoon.cbf.cbf_terms`) from EnvParams."""
    c = params.cav
    return cbf.cbf_terms(s, v, f_hat, k, c, params.tau, params.a_min, params.a_max, followers)


def paper_h(s, v, params):
    """The paper's ``h_c = s_c - tau v_c`` (m)."""
    return s[params.cav] - params.tau * v[params.cav]


class Barrier(NamedTuple):
    """A row of :data:`BARRIERS`: its QP terms, its CAV barrier value and the CAV row's
    initial gain (``TrainConfig.init_k_cav`` 0 takes it)."""

    terms: object  # (s, v, f_hat, gains, params, followers) -> CBFTerms
    h_cav: object  # (s, v, params) -> h_c (m)
    label: str
    init_k_cav: object  # dt -> 1/s, or None: the followers' init_k_cbf


BARRIERS = {
    "paper": Barrier(paper_terms, paper_h, "paper: h_c = s_c - tau v_c", lambda dt: None),
    # the robust CAV row starts in its one-step shield form, gamma = k dt = 1 (see below)
    "robust": Barrier(
        robust_terms, robust_h, "robust to the car ahead braking at b_lead", lambda dt: 1.0 / dt
    ),
}
if tuple(BARRIERS) != BARRIER_NAMES:  # the config names them; the two must agree
    raise ImportError(f"barriers {tuple(BARRIERS)} differ from config.BARRIERS {BARRIER_NAMES}")


def barrier(params) -> Barrier:
    """The barrier ``params.barrier`` names."""
    return BARRIERS[params.barrier]


def barrier_values(s, v, params):
    """The CBF values at one state: ``(h_c, h_followers (n_f,))`` in m, ``h_c`` the chosen
    barrier's and the followers' the paper's reduced-order ``h_j``. Several CAVs: every
    CAV's ``h_c`` (k,) and every CAV's followers' ``h_j``, front to back (each on the CAV's
    own view, :mod:`jaxplatoon.subplatoons`)."""
    if params.cavs:
        from jaxplatoon import subplatoons

        lay = subplatoons.layout(params.n, params.cavs)
        one = subplatoons.view_params(params, lay.size)
        s_v, v_v, _ = subplatoons.view(s, v, v, lay)
        h_c, h_f = jax.vmap(lambda s, v: barrier_values(s, v, one))(s_v, v_v)
        return h_c, h_f[np.asarray(lay.valid[:, 2:])]
    _, h_f = cbf.cbf_values(s, v, params.cav, params.tau)
    return barrier(params).h_cav(s, v, params), h_f


def equilibrium_margin(platoon) -> float:
    """``h_r`` (m) at the platoon's equilibrium, every spacing ``s_star`` and speed
    ``v_star``: where it is not positive, the robust barrier's safe set leaves out the
    state every episode starts from. In NumPy: a config is checked when it is built, also
    at import time, before JAX may start (``use_host_devices`` must come first)."""
    import numpy as np

    B = min(-platoon.a_min, platoon.b_lead)
    s, v, dt = platoon.s_star, platoon.v_star, platoon.dt
    end = s + braking_distance(v, platoon.b_lead, dt, np) - braking_distance(v, B, dt, np)
    return float(min(s, end) - platoon.standstill_gap)
