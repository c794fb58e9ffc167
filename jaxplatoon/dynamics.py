"""Platoon dynamics: explicit Euler on spacings and speeds (spec section 2).

State: spacings ``s`` (n,) with ``s[i]`` the gap from vehicle i to vehicle i-1 (``s[0]`` is
unused and stays constant) and speeds ``v`` (n,). One step, from all accelerations at t:
``v_i(t+1) = max(0, v_i + dt a_i)``, ``s_i(t+1) = s_i + dt (v_{i-1}(t) - v_i(t))``; the head's
speed is also capped at ``v_max``. With ``semi_implicit`` the spacings move by the new speeds,
``s_i(t+1) = s_i + dt (v_{i-1}(t+1) - v_i(t+1))``: SUMO's default ("Euler") update, which
:mod:`jaxplatoon.sumo` checks against (``PlatoonConfig.position_update``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon.car_following import car_following


def hdv_accelerations(model: str, s: jax.Array, v: jax.Array, cf_params) -> jax.Array:
    """Car-following acceleration of every vehicle from its own gap and its leader, (n,).

    Entry 0 (the head, which has no leader) is 0.
    """
    v_prev = jnp.concatenate([v[:1], v[:-1]])
    a = car_following(model, s, v, v_prev, cf_params)
    return a.at[0].set(0.0)


def euler_step(s: jax.Array, v: jax.Array, a: jax.Array, dt, v_max_head, semi_implicit=False):
    """One Euler step from accelerations ``a`` (n,) at time t; returns (s, v) at t+1.

    Positions move by the speeds at t (explicit), or with ``semi_implicit`` (a Python bool)
    by those at t + 1."""
    v_next = jnp.maximum(0.0, v + dt * a)
    v_next = v_next.at[0].set(jnp.minimum(v_next[0], v_max_head))
    w = v_next if semi_implicit else v
    ds = jnp.concatenate([jnp.zeros_like(w[:1]), w[:-1] - w[1:]])
    return s + dt * ds, v_next


def assemble_accelerations(
    model: str,
    s: jax.Array,
    v: jax.Array,
    u_cav: jax.Array,
    a_head: jax.Array,
    override_mask: jax.Array,
    override_accel: jax.Array,
    cf_params,
    cav,
    a_min,
    a_max,
) -> jax.Array:
    """All vehicles' accelerations (n,): HDVs by their model and the CAV by ``u_cav``, both
    saturated to [a_min, a_max]; the head by ``a_head``; then the scenario overrides.
    Several CAVs: ``cav`` a tuple of their indices and ``u_cav`` their commands, (k,).

    An override is applied as given, unclipped: it is what that driver does (a safety-region
    cell brakes at up to 6 m/s^2, beyond a_min). Only the car-following model's own output
    and the CAV's command are saturated.
    """
    a = hdv_accelerations(model, s, v, cf_params)
    at = cav if isinstance(cav, int) else np.asarray(cav)
    a = jnp.clip(a.at[at].set(u_cav), a_min, a_max).at[0].set(a_head)
    return jnp.where(override_mask, override_accel, a)
