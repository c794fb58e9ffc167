"""Scenario disturbances: acceleration overrides of one vehicle (paper Sec. "Testing Results").

A :class:`Disturbance` overrides vehicle ``vehicle``'s acceleration with ``accel`` for the
first ``t_active`` seconds, with 0 for the next ``t_hold`` seconds, and then lets it
recover: an HDV returns to its car-following model, the head accelerates (or brakes) at
``|accel|`` back to v* and cruises there. ``vehicle = -1`` means no disturbance. All fields
are arrays, so a grid of disturbances is one vmapped call.

A :class:`Profile` is the falsifier's disturbance (:mod:`jaxplatoon.falsify`): any set of
vehicles overridden at once, each by a piecewise-constant profile. Either kind is the
``disturbance`` of :class:`~jaxplatoon.env.EnvParams`; :func:`override` reads both.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Disturbance:
    """One vehicle's acceleration override profile."""

    vehicle: jax.Array  # int32 index, -1 for none
    accel: jax.Array  # m/s^2, signed
    t_active: jax.Array  # s
    t_hold: jax.Array  # s


def no_disturbance() -> Disturbance:
    """No override: the head follows its random walk, HDVs their model."""
    return Disturbance(jnp.int32(-1), jnp.float32(0.0), jnp.float32(0.0), jnp.float32(0.0))


def brake_ahead(vehicle=1, decel=4.0, t_brake=2.5, t_hold=2.5) -> Disturbance:
    """S1: preceding vehicle ``vehicle`` (0 or 1) brakes at ``-|decel|``, then holds its speed."""
    return Disturbance(
        jnp.int32(vehicle), -jnp.abs(jnp.float32(decel)), jnp.float32(t_brake), jnp.float32(t_hold)
    )


def surge_behind(vehicle=3, accel=1.0, t_accel=4.0, t_hold=4.0) -> Disturbance:
    """S2: following HDV ``vehicle`` accelerates at ``+|accel|``, then holds its speed."""
    return Disturbance(
        jnp.int32(vehicle), jnp.abs(jnp.float32(accel)), jnp.float32(t_accel), jnp.float32(t_hold)
    )


def case_studies() -> dict[str, Disturbance]:
    """The paper's four case studies (Sec. "Testing Results") by key, the one definition
    that the evaluation, the analyses and the reproduction read: S1, HDV 1 or the head
    brakes at -4 m/s^2; S2, HDV 3 or HDV 4 surges at +1 m/s^2. Built when called, so that
    importing the package makes no array (``jax.distributed.initialize`` must come first)."""
    return {
        "S1_hdv1_brakes": brake_ahead(vehicle=1, decel=4.0),
        "S1_head_brakes": brake_ahead(vehicle=0, decel=4.0),
        "S2_hdv3_surges": surge_behind(vehicle=3, accel=1.0),
        "S2_hdv4_surges": surge_behind(vehicle=4, accel=1.0),
    }


def describe(d: Disturbance) -> str:
    """A case study's title from its own fields, e.g. ``S1 brake ahead (HDV 1, -4 m/s^2,
    2.5 s + 2.5 s)``: braking is S1 (brake ahead), accelerating S2 (surge behind)."""
    v, a = int(d.vehicle), float(d.accel)
    who = "head" if v == 0 else f"HDV {v}"
    kind = "S1 brake ahead" if a < 0 else "S2 surge behind"
    return f"{kind} ({who}, {a:+g} m/s^2, {float(d.t_active):g} s + {float(d.t_hold):g} s)"


def grid_cell(vehicle, magnitude, duration, sign, dt=0.1) -> Disturbance:
    """A safety-region cell: ``sign * magnitude`` for the first half of a ``duration``-second
    window, then 0 for the rest.

    The window is defined in whole steps, ``k = round(duration / dt)``: ``ceil(k / 2)``
    active steps, then ``k - ceil(k / 2)`` holding steps. Rounding each half on its own
    would split odd windows unevenly (0.3 s as 2 + 1 steps but 0.5 s as 2 + 3 under
    round-half-even); this rule always gives the odd step to the active phase.
    """
    k = jnp.round(jnp.asarray(duration, jnp.float32) / dt)
    k_active = jnp.ceil(0.5 * k)
    return Disturbance(
        jnp.asarray(vehicle, jnp.int32),
        sign * jnp.abs(jnp.asarray(magnitude, jnp.float32)),
        k_active * dt,
        (k - k_active) * dt,
    )


@struct.dataclass
class Profile:
    """Piecewise-constant acceleration overrides of several vehicles at once.

    Vehicle ``i`` with ``vehicles[i]`` does ``values[i, k]`` (m/s^2, as given: unclipped)
    during steps ``k * segment_steps .. (k + 1) * segment_steps - 1`` of the window of
    ``K * segment_steps`` steps (``values`` is (n, K)). After the window an HDV returns to
    its car-following model and the head to v* at ``max_k |values[0, k]|`` (its profile's
    L-infinity norm, the :class:`Disturbance` rule), then cruises there.
    """

    vehicles: jax.Array  # (n,) bool, which vehicles are overridden
    values: jax.Array  # (n, K) m/s^2
    segment_steps: int = struct.field(pytree_node=False, default=10)


def _profile_override(d: Profile, t, v_head, v_star, dt, n: int):
    K = d.values.shape[-1]
    k = t // d.segment_steps
    in_window = k < K
    value = d.values[:, jnp.minimum(k, K - 1)]
    rate = jnp.max(jnp.abs(d.values[0]))
    recover_head = jnp.clip((v_star - v_head) / dt, -rate, rate)
    value = jnp.where(in_window, value, value.at[0].set(recover_head))
    mask = d.vehicles & (in_window | (jnp.arange(n) == 0))
    return mask, jnp.where(mask, value, 0.0)


def override(d, t: jax.Array, v_head: jax.Array, v_star, dt, n: int):
    """Override at step ``t``: a mask of shape (n,) and the override accelerations (n,),
    of a :class:`Disturbance` or a :class:`Profile`.

    Phase lengths are rounded to whole steps, so ``t_active = 2.5`` s is exactly 25 steps.
    """
    if isinstance(d, Profile):
        return _profile_override(d, t, v_head, v_star, dt, n)
    k_active = jnp.round(d.t_active / dt)
    k_hold = jnp.round(d.t_active / dt + d.t_hold / dt)
    on = jnp.arange(n) == d.vehicle
    in_active = t < k_active
    in_hold = (t >= k_active) & (t < k_hold)
    recover_head = jnp.clip((v_star - v_head) / dt, -jnp.abs(d.accel), jnp.abs(d.accel))
    value = jnp.where(in_active, d.accel, jnp.where(in_hold, 0.0, recover_head))
    # After the window only the head stays overridden (it has no car-following model).
    mask = on & (in_active | in_hold | (d.vehicle == 0))
    return mask, jnp.where(mask, value, 0.0)
