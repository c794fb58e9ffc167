"""CAV controllers behind one interface.

A controller is ``policy(key, obs, state, params) -> (u, extras)``: the CAV's commanded
acceleration (m/s^2, scalar) and a dict of scalar diagnostics (possibly empty). A plain
JAX callable ``obs -> u`` is wrapped into that form by :func:`as_policy`.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxplatoon.car_following import car_following as _cf_accel

Policy = Callable[..., tuple[jax.Array, dict]]


def car_following(key, obs, state, params):
    """The CAV drives by the platoon's car-following model (its own parameters)."""
    del key, obs
    c = params.cav
    cf_c = jax.tree.map(lambda x: x[c] if jnp.ndim(x) else x, params.cf)
    u = _cf_accel(params.model, state.s[c], state.v[c], state.v[c - 1], cf_c)
    return u, {}


def zero_accel(key, obs, state, params):
    """The CAV cruises (u = 0): a trivial reference controller."""
    del key, obs, state, params
    return jnp.float32(0.0), {}


BUILTIN: dict[str, Policy] = {"car_following": car_following, "zero": zero_accel}

# The controllers PPO trains (paper Sec. "Simulation Results"): without a safety layer,
# with it and the nominal HDV model ("without SI"), and with it and online learned SI.
LEARNING_CONTROLLERS = ("ppo", "safe_rl", "safe_rl_si")
# The paper's four controllers.
CONTROLLERS = ("car_following", *LEARNING_CONTROLLERS)


def as_policy(controller) -> Policy:
    """A policy from a built-in name, a full policy, or a plain callable ``obs -> u``.

    Plain callables are recognised by having a single positional parameter.
    """
    if isinstance(controller, str):
        try:
            return BUILTIN[controller]
        except KeyError:
            raise ValueError(
                f"controller must be one of {tuple(BUILTIN)} or a callable, got {controller!r}"
            ) from None
    if not callable(controller):
        raise ValueError(f"controller must be a name or a callable, got {type(controller)}")
    import inspect

    try:
        n_args = len(inspect.signature(controller).parameters)
    except (TypeError, ValueError):
        n_args = 4
    if n_args == 1:
        return lambda key, obs, state, params: (jnp.asarray(controller(obs)).reshape(()), {})
    return controller
