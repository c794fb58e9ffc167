"""Batched rollouts for analysis: :func:`simulate` and the per-rollout metrics (spec section 7)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxplatoon import env as env_lib
from jaxplatoon.barriers import barrier
from jaxplatoon.collisions import first_collision, kinds
from jaxplatoon.controllers import as_policy
from jaxplatoon.cost import H_TOL, step_cost

LAYER_ACTS = 1e-3  # m/s^2: a correction |u - mu| above it is the layer acting


class Trajectory(NamedTuple):
    """A rollout of T steps (leading batch axis B when batched). Vehicle axis last."""

    s: jax.Array  # (T+1, n) spacings, m, including the initial state
    v: jax.Array  # (T+1, n) speeds, m/s
    a: jax.Array  # (T, n) executed accelerations, m/s^2
    u: jax.Array  # (T,) CAV acceleration executed
    reward: jax.Array  # (T,)
    terms: dict  # reward terms, each (T,)
    extras: dict  # controller diagnostics, each (T,)


def metrics(traj: Trajectory, params: env_lib.EnvParams) -> dict:
    """Per-rollout safety, efficiency and stability metrics of one (unbatched) trajectory.

    - ``collision``: any spacing <= 0; ``collision_by`` (n,): whose own gaps closed at the
      first collision, and ``collision_cav_at_fault``, ``collision_cav_rear_ended``,
      ``collision_other`` its kinds (:mod:`jaxplatoon.collisions`);
    - ``min_spacing``: per vehicle 1..n-1, (n-1,);
    - ``min_h_cav``: min of the CAV's barrier ``h_c`` (the paper's ``s_c - tau v_c``, or
      the one ``params.barrier`` names: :mod:`jaxplatoon.barriers`); ``min_h_followers``:
      min of ``s_j - tau v_j``;
    - ``steps_h_negative``: steps with ``h_c < -H_TOL`` (``H_TOL`` = 1e-4 m: float32
      round-off on a CBF held at its boundary, about 1e-6 m, is not a violation);
    - ``cost``: the episode's safety cost (:mod:`jaxplatoon.cost`: steps with a barrier of
      the layer violated, plus the collision penalty), up to and with its first collision;
    - ``mean_headway``: mean of ``s_c / v_c`` over steps with ``v_c > 0.1`` m/s;
    - ``string_stability``: head-to-tail ratio of velocity-deviation energy,
      ``sum_t (v_last - v*)^2`` over the largest ``sum_t (v_i - v*)^2`` among the vehicles
      ahead of the CAV (the head, or the preceding HDV when it carries the disturbance);
    - ``infeasible`` and ``mean_abs_u_safe`` when the controller reports them (and with
      the latter ``layer_acts``, the share of steps it moves the action by more than
      ``LAYER_ACTS`` = 1e-3 m/s^2, above the interior-point solver's tolerance), and
      ``active`` (the share of steps each QP row binds, (rows,)) when it reports
      ``active`` rows (:func:`jaxplatoon.ppo.trained_policy` does).
    """
    c, tau = params.cav, params.tau
    s, v = traj.s[1:], traj.v[1:]
    h_c = jax.vmap(barrier(params).h_cav, in_axes=(0, 0, None))(s, v, params)
    h_f = s[:, c + 1 :] - tau * v[:, c + 1 :]
    step, by = first_collision(traj.s)
    until = (step < 0) | (jnp.arange(s.shape[0]) <= step)  # the steps up to the collision
    costs = jax.vmap(step_cost, in_axes=(0, 0, 0, None))(
        s, v, jnp.arange(s.shape[0]) == step, params
    )
    cost = jnp.sum(jnp.where(until, costs, 0.0))
    moving = v[:, c] > 0.1
    headway = jnp.where(moving, s[:, c] / jnp.where(moving, v[:, c], 1.0), 0.0)
    dev_tail = jnp.sum((traj.v[:, -1] - params.v_star) ** 2)
    dev_head = jnp.max(jnp.sum((traj.v[:, :c] - params.v_star) ** 2, axis=0))
    out = {
        "collision": jnp.any(by),  # some gap closed at the first collision
        "collision_by": by,
        **{f"collision_{k}": x for k, x in kinds(by, c).items()},
        "min_spacing": jnp.min(traj.s[:, 1:], axis=0),
        "min_h_cav": jnp.min(h_c),
        "min_h_followers": jnp.min(h_f, axis=0),
        "steps_h_negative": jnp.sum(h_c < -H_TOL),
        "mean_headway": jnp.sum(headway) / jnp.maximum(jnp.sum(moving), 1),
        "string_stability": dev_tail / jnp.maximum(dev_head, 1e-9),
        "return": jnp.sum(traj.reward),
        "cost": cost,
    }
    if "infeasible" in traj.extras:
        out["infeasible"] = jnp.sum(traj.extras["infeasible"])
    if "u_safe" in traj.extras:
        out["mean_abs_u_safe"] = jnp.mean(jnp.abs(traj.extras["u_safe"]))
        out["layer_acts"] = jnp.mean(jnp.abs(traj.extras["u_safe"]) > LAYER_ACTS)
    if "active" in traj.extras:  # (T, rows): the share of steps each QP row binds
        out["active"] = jnp.mean(traj.extras["active"].astype(jnp.float32), axis=0)
    return out


def rollout(policy, key: jax.Array, params: env_lib.EnvParams, steps: int, state=None):
    """One rollout of ``steps`` steps from ``state`` (default: ``env.reset``), no auto-reset."""
    k_reset, k_run = jax.random.split(key)
    if state is None:
        _, state = env_lib.reset(k_reset, params)

    def body(state, k):
        k_pol, k_env = jax.random.split(k)
        obs = env_lib.observation(state, params)
        u_cmd, extras = policy(k_pol, obs, state, params)
        _, nxt, reward, _, _, info = env_lib.step_env(k_env, state, u_cmd, params)
        out = (
            nxt.s,
            nxt.v,
            info["accel"],
            info["u"],
            reward,
            {k: info[k] for k in ("stability", "efficiency", "safety", "collision")},
            extras,
        )
        return nxt, out

    _, (s, v, a, u, r, terms, extras) = jax.lax.scan(body, state, jax.random.split(k_run, steps))
    traj = Trajectory(
        s=jnp.concatenate([state.s[None], s]),
        v=jnp.concatenate([state.v[None], v]),
        a=a,
        u=u,
        reward=r,
        terms=terms,
        extras=extras,
    )
    return traj


def simulate(
    controller,
    params: env_lib.EnvParams,
    key: jax.Array,
    *,
    num_platoons: int | None = None,
    steps: int | None = None,
    batched_params: bool = False,
):
    """Roll out ``controller`` on a batch of platoons; returns ``(Trajectory, metrics)``.

    Args:
      controller: a built-in name (``"car_following"``, ``"zero"``), a policy
        ``(key, obs, state, params) -> (u, extras)``, or a plain JAX callable ``obs -> u``.
      params: :class:`~jaxplatoon.env.EnvParams`. With ``batched_params=True`` every array
        leaf carries a leading axis of size ``num_platoons`` (e.g. a grid of disturbances
        or heterogeneous drivers).
      key: PRNG key; each platoon gets its own split. Or a batch of keys (shape (B,)),
        one per platoon.
      num_platoons: batch size B (default: 1, or the number of keys given).
      steps: rollout length T (default: ``params.episode_steps``).

    Returns:
      A :class:`Trajectory` and a metrics dict, each with a leading axis B.

    Example:
      >>> import jax, jaxplatoon as jp
      >>> p = jp.scenario_params(jp.make_params(), jp.brake_ahead(vehicle=1, decel=4.0))
      >>> traj, m = jp.simulate("car_following", p, jax.random.key(0), num_platoons=2)
      >>> bool(m["collision"].any())
      False
    """
    T = params.episode_steps if steps is None else int(steps)
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    if key.ndim == (1 if typed else 2):  # a batch of keys
        if num_platoons not in (None, key.shape[0]):
            raise ValueError(f"simulate: {key.shape[0]} keys given for num_platoons={num_platoons}")
        keys = key
    else:
        keys = jax.random.split(key, 1 if num_platoons is None else num_platoons)
    return compiled_simulation(controller, T, batched_params)(keys, params)


@functools.lru_cache(maxsize=128)
def _cached(controller, T: int, batched_params: bool):
    return _build(controller, T, batched_params)


def _build(controller, T: int, batched_params: bool):
    policy = as_policy(controller)

    def one(k, p):
        traj = rollout(policy, k, p, T)
        return traj, metrics(traj, p)

    return jax.jit(jax.vmap(one, in_axes=(0, 0 if batched_params else None)))


def compiled_simulation(controller, T: int, batched_params: bool):
    """The jitted batched rollout of ``controller``, built once per (controller, T, batched)
    so that calling :func:`simulate` again with the same controller does not retrace."""
    try:
        return _cached(controller, T, batched_params)
    except TypeError:  # an unhashable controller: build afresh
        return _build(controller, T, batched_params)
