"""What a PPO update logs: :func:`update_metrics`, the per-update scalars of a run
(``metrics.jsonl``, TensorBoard), and :func:`diagnostics`, how much the actor leans on the
safety layer."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from jaxplatoon import env, safety
from jaxplatoon.collisions import kinds
from jaxplatoon.ppo.networks import Actor

if TYPE_CHECKING:
    from jaxplatoon.ppo.train import Components, RunnerState, Transition


def mean_at_equilibrium(agent, params) -> jax.Array:
    """mu_eq: the actor's raw mean (before the layer) at the equilibrium state, where the
    observation is all zeros. An actor that brakes here leans on the layer."""
    obs = env.observation(env.equilibrium(params), params)
    return Actor().apply(agent["actor"], obs, params.a_min, params.a_max)


def diagnostics(c: Components, traj: Transition, agent) -> dict:
    """How much the actor leans on the safety layer, over a (T, B) rollout:

    - ``correction_mean``: mean |mu_s - mu|, the layer's correction of the actor's mean;
    - ``mean_abs_u_safe``: mean |u - a|, its correction of the executed sample;
    - ``active_<row>``: the share of steps on which each row binds (:func:`jaxplatoon.
      safety.row_names`: the CAV CBF, each follower's CBF, feasibility, the actuator
      bounds);
    - ``mu_eq``: the actor's raw mean at the equilibrium state;
    - ``mean_spacing_<j>``: the mean spacing of the CAV and of each follower j;
    - every CBF gain: ``k_cav``, ``k_<j>`` for each follower, ``k_feas``.
    """
    pc = c.config.platoon
    names = safety.row_names(pc.n, pc.cav)
    active = jnp.mean(traj.active.astype(jnp.float32), axis=(0, 1))
    params = env.make_params(pc.replace(heterogeneous=False))
    return {
        "correction_mean": jnp.mean(jnp.abs(traj.mean_correction)),
        "mean_abs_u_safe": jnp.mean(jnp.abs(traj.u_safe)),
        **{f"active_{n}": active[i] for i, n in enumerate(names)},
        "mu_eq": mean_at_equilibrium(agent, params),
        **{f"mean_spacing_{j}": jnp.mean(traj.s[..., j]) for j in range(pc.cav, pc.n)},
        **safety.gain_summary(agent["cbf"], pc.dt, pc.cav),
    }


def update_metrics(c: Components, runner: RunnerState, traj: Transition, aux, agent) -> dict:
    """The per-update scalars the run logs (returns over the episodes finished in it)."""
    T, B = c.config.num_steps, c.config.num_envs
    done = traj.terminated | traj.truncated
    n_done = jnp.sum(done)
    return {
        "update": runner.update + 1,
        "env_steps": (runner.update + 1) * T * B,
        "episodes": n_done,
        "mean_return": jnp.sum(traj.episode_return) / jnp.maximum(n_done, 1),
        "mean_step_reward": jnp.mean(traj.raw_reward),
        "collisions": jnp.sum(traj.collided),
        "cost": jnp.mean(traj.cost),
        **{
            f"collisions_{k}": jnp.sum(x)
            for k, x in kinds(traj.collided_by, c.config.platoon.cav).items()
        },
        "infeasible": jnp.sum(traj.infeasible),
        "min_h_cav": jnp.min(traj.h_cav),
        **diagnostics(c, traj, agent),
        "log_std": agent["log_std"],
        **{k: v.mean() for k, v in aux.items()},
        "ratio_first_max_dev": aux["ratio_max_dev"][0, 0],
    }
