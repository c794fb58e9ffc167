"""Human car-following models: pure functions of (s, v, v_prev, params) that broadcast.

``s`` is the spacing to the preceding vehicle (m), ``v`` the own speed and ``v_prev`` the
preceding vehicle's speed (m/s). Parameters are pytrees of arrays, so a platoon may hold
one value per vehicle (heterogeneous drivers) and a batch of platoons may be vmapped.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxplatoon.config import (
    CAR_FOLLOWING,
    HeterogeneityConfig,
    IDMConfig,
    OVMConfig,
    PlatoonConfig,
)


@struct.dataclass
class OVMParams:
    """OVM parameters; each field a scalar or one value per vehicle, shape (n,)."""

    alpha: jax.Array
    beta: jax.Array
    s_st: jax.Array  # m
    s_go: jax.Array  # m
    v_max: jax.Array  # m/s


@struct.dataclass
class IDMParams:
    """IDM parameters; each field a scalar or one value per vehicle, shape (n,)."""

    v0: jax.Array  # m/s
    time_gap: jax.Array  # s
    s0: jax.Array  # m
    a: jax.Array  # m/s^2
    b: jax.Array  # m/s^2
    delta: jax.Array


def ovm_params(cfg: OVMConfig, n: int | None = None) -> OVMParams:
    """OVM parameters from the config, broadcast to ``n`` vehicles when ``n`` is given."""
    shape = () if n is None else (n,)
    return OVMParams(
        *(
            jnp.full(shape, getattr(cfg, f), jnp.float32)
            for f in ("alpha", "beta", "s_st", "s_go", "v_max")
        )
    )


def idm_params(cfg: IDMConfig, n: int | None = None) -> IDMParams:
    """IDM parameters from the config, broadcast to ``n`` vehicles when ``n`` is given."""
    shape = () if n is None else (n,)
    return IDMParams(
        *(
            jnp.full(shape, getattr(cfg, f), jnp.float32)
            for f in ("v0", "time_gap", "s0", "a", "b", "delta")
        )
    )


def ovm_desired_speed(s: jax.Array, p: OVMParams) -> jax.Array:
    """V(s): 0 below s_st, v_max above s_go, a raised cosine in between (m/s)."""
    frac = jnp.clip((s - p.s_st) / (p.s_go - p.s_st), 0.0, 1.0)
    return 0.5 * p.v_max * (1.0 - jnp.cos(jnp.pi * frac))


def ovm(s: jax.Array, v: jax.Array, v_prev: jax.Array, p: OVMParams) -> jax.Array:
    """OVM acceleration ``alpha (V(s) - v) + beta (v_prev - v)`` (m/s^2), unsaturated."""
    return p.alpha * (ovm_desired_speed(s, p) - v) + p.beta * (v_prev - v)


def idm(s: jax.Array, v: jax.Array, v_prev: jax.Array, p: IDMParams) -> jax.Array:
    """IDM acceleration ``a (1 - (v/v0)^delta - (s_des/s)^2)`` (m/s^2), unsaturated.

    The spacing is floored at 0.1 m so the value stays finite at and past a collision.
    """
    dv = v - v_prev
    s_des = p.s0 + jnp.maximum(0.0, v * p.time_gap + v * dv / (2.0 * jnp.sqrt(p.a * p.b)))
    return p.a * (
        1.0 - (jnp.maximum(v, 0.0) / p.v0) ** p.delta - (s_des / jnp.maximum(s, 0.1)) ** 2
    )


def sample_ovm_params(
    key: jax.Array, n: int, base: OVMConfig, ranges: HeterogeneityConfig
) -> OVMParams:
    """Per-vehicle OVM parameters with alpha, beta and s_go uniform in ``ranges``.

    Returns fields of shape (n,); vmap over keys for one draw per platoon.
    """
    k_a, k_b, k_s = jax.random.split(key, 3)

    def uniform(k, lo_hi):
        return jax.random.uniform(k, (n,), jnp.float32, lo_hi[0], lo_hi[1])

    return OVMParams(
        alpha=uniform(k_a, ranges.alpha),
        beta=uniform(k_b, ranges.beta),
        s_st=jnp.full((n,), base.s_st, jnp.float32),
        s_go=uniform(k_s, ranges.s_go),
        v_max=jnp.full((n,), base.v_max, jnp.float32),
    )


class CarFollowingModel(NamedTuple):
    """A human driver model behind one interface: register it once in :data:`MODELS`.

    - ``accel(s, v, v_prev, cf_params) -> a``: the unsaturated acceleration, broadcasting;
    - ``from_config(platoon_config, n) -> cf_params``: identical drivers from the config;
    - ``sample(key, platoon_config, n) -> cf_params``: per-vehicle heterogeneous drivers,
      or None when the model has no heterogeneity ranges (then
      ``PlatoonConfig(heterogeneous=True)`` is rejected for it).
    """

    accel: Callable
    from_config: Callable
    sample: Callable | None


MODELS: dict[str, CarFollowingModel] = {
    "ovm": CarFollowingModel(
        accel=ovm,
        from_config=lambda config, n: ovm_params(config.ovm, n),
        sample=lambda key, config, n: sample_ovm_params(key, n, config.ovm, config.heterogeneity),
    ),
    "idm": CarFollowingModel(
        accel=idm, from_config=lambda config, n: idm_params(config.idm, n), sample=None
    ),
}
if {n: m.sample is not None for n, m in MODELS.items()} != CAR_FOLLOWING:
    raise ImportError("car_following.MODELS disagrees with config.CAR_FOLLOWING")


def car_following(model: str, s, v, v_prev, params) -> jax.Array:
    """The acceleration of the car-following model named ``model`` (a key of :data:`MODELS`)."""
    try:
        fn = MODELS[model].accel
    except KeyError:
        raise ValueError(f"model must be one of {tuple(MODELS)}, got {model!r}") from None
    return fn(s, v, v_prev, params)


def driver_params(config: PlatoonConfig, key=None):
    """The car-following parameters of one platoon's drivers, fields of shape (n,): from the
    config, or with ``config.heterogeneous`` drawn per vehicle with ``key``."""
    spec = MODELS[config.model]
    if not config.heterogeneous:
        return spec.from_config(config, config.n)
    if key is None:
        raise ValueError("heterogeneous drivers need a key to sample their parameters")
    return spec.sample(key, config, config.n)
