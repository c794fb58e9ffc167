"""CAV controllers: one table of the paper's controllers, and one policy interface.

:data:`CONTROLLERS` is the table every part reads (the trainer, the CLI, the reproduction
and the figures): per name, its label, whether PPO trains it, whether its actions pass the
safety layer and with which HDV model by default. A new controller is a row here.

A policy is ``policy(key, obs, state, params) -> (u, extras)``: the CAV's commanded
acceleration (m/s^2, scalar) and a dict of scalar diagnostics (possibly empty). A plain
JAX callable ``obs -> u`` is wrapped into that form by :func:`as_policy`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxplatoon.car_following import car_following as _cf_accel

Policy = Callable[..., tuple[jax.Array, dict]]


def car_following(key, obs, state, params):
    """The CAV drives by the platoon's car-following model (its own parameters); several
    CAVs (``params.cavs``) each by its own, (k,)."""
    del key, obs
    c = params.cav if not params.cavs else jnp.asarray(params.cavs)
    cf_c = jax.tree.map(lambda x: x[c] if jnp.ndim(x) else x, params.cf)
    u = _cf_accel(params.model, state.s[c], state.v[c], state.v[c - 1], cf_c)
    return u, {}


def zero_accel(key, obs, state, params):
    """The CAV cruises (u = 0; every CAV, with several): a trivial reference controller."""
    del key, obs, state
    return jnp.zeros((len(params.cavs),) if params.cavs else (), jnp.float32), {}


class Controller(NamedTuple):
    """A row of :data:`CONTROLLERS`."""

    label: str  # in figures and tables
    trained: bool  # PPO trains it (else ``policy`` drives)
    layer: bool = False  # its actions pass the CBF-QP safety layer
    estimator: str = "nominal"  # the HDV model in the layer's CBFs by default
    policy: Policy | None = None  # the fixed policy of an untrained controller
    lagrangian: bool = False  # PPO with a cost and a learned multiplier (jaxplatoon.cost)
    shields: str | None = None  # the trained controller whose actor it shields at test time


# The paper's four controllers (Sec. "Simulation Results"): the car-following CAV, PPO
# without a safety layer, with it and the nominal HDV model ("without SI"), and with it and
# online learned SI; then a trivial reference. Then the baselines beside the paper's:
# PPO-Lagrangian (a cost on the layer's barriers, jaxplatoon.cost, and a learned
# multiplier), and the shields: a PPO actor trained without the layer, the layer (with
# the run's SI, where it identified) applied at evaluation only (Alshiekh et al. 2018).
CONTROLLERS: dict[str, Controller] = {
    "car_following": Controller("car-following", False, policy=car_following),
    "ppo": Controller("PPO (no safety layer)", True),
    "safe_rl": Controller("safe RL without SI", True, layer=True),
    "safe_rl_si": Controller("safe RL with SI", True, layer=True, estimator="learned"),
    "zero": Controller("u = 0", False, policy=zero_accel),
    "ppo_lagrangian": Controller("PPO-Lagrangian", True, lagrangian=True),
    "ppo_shielded": Controller(
        "PPO shielded at test time", False, layer=True, estimator="learned", shields="ppo"
    ),
    "ppo_lagrangian_shielded": Controller(
        "PPO-Lagrangian shielded at test time",
        False,
        layer=True,
        estimator="learned",
        shields="ppo_lagrangian",
    ),  # fmt: skip
}
PAPER_CONTROLLERS = ("car_following", "ppo", "safe_rl", "safe_rl_si")
LEARNING_CONTROLLERS = tuple(n for n, c in CONTROLLERS.items() if c.trained)
SHIELDS = {n: c.shields for n, c in CONTROLLERS.items() if c.shields is not None}
BUILTIN: dict[str, Policy] = {n: c.policy for n, c in CONTROLLERS.items() if c.policy}


def make(name: str) -> Controller:
    """The row of :data:`CONTROLLERS` called ``name``."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"controller must be one of {tuple(CONTROLLERS)}, got {name!r}") from None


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
