"""PPO-Lagrangian (``ppo_lagrangian``): PPO with a safety cost and a learned multiplier.

The constrained problem ``max J_r s.t. J_c <= d`` (``d = TrainConfig.cost_limit``, ``J_c``
the episode cost of :mod:`jaxplatoon.cost`: steps with a barrier of the safety layer
violated, plus the collision penalty) is solved on its Lagrangian
``J_r - lambda (J_c - d)``, as OmniSafe's PPOLag does:

- a cost critic ``V_c`` (``agent["cost_critic"]``, the reward critic's shape) and GAE on the
  cost, scaled as the reward is for learning (``reward_scale``);
- the actor's advantage ``(A_r - lambda A_c) / (1 + lambda)`` (:func:`combined_advantage`,
  then standardised per minibatch as every PPO advantage here), the multiplier held fixed
  within an update;
- before each update's epochs the multiplier learns from ``J_c``, the mean cost of the
  episodes that ended in the rollout (none ended: it stays), by one of
  :data:`MULTIPLIER_RULES`: ``"gradient"``, projected gradient ascent
  ``lambda <- max(0, lambda + lr (J_c - d))``; ``"pid"``, the PID Lagrangian of Stooke,
  Achiam and Abbeel (2020): ``I <- max(0, I + K_i (J_c - d))``, ``lambda = max(0, K_p (J_c
  - d) + I + K_d max(0, J_c - J_c^prev))``.

The runner keeps the multiplier's state in ``RunnerState.lagrange`` (:func:`init_state`;
``{}`` for every other controller, whose runners are unchanged).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.losses import value_loss
from jaxplatoon.ppo.networks import Critic


class Settings(NamedTuple):
    """How the multiplier learns: :data:`MULTIPLIER_RULES`' name and its numbers (a
    :class:`~jaxplatoon.ppo.TrainConfig` has the same fields; the trainer builds this one
    from the runner's ``Hyper``, so a sweep varies ``cost_limit`` and ``multiplier_lr``)."""

    multiplier: str
    cost_limit: object
    multiplier_lr: object
    pid_gains: tuple


def init_state(config: TrainConfig, num_envs: int) -> dict:
    """The multiplier at ``multiplier_init`` (the PID's integral there too), and each
    platoon's running episode cost."""
    lam = jnp.float32(config.multiplier_init)
    return {
        "multiplier": lam,
        "integral": lam,
        "prev_cost": jnp.float32(0.0),
        "ep_cost": jnp.zeros((num_envs,), jnp.float32),
    }


def gradient_rule(state: dict, episode_cost, config: Settings) -> dict:
    """Projected gradient ascent on the multiplier: ``max(0, lambda + lr (J_c - d))``."""
    lam = state["multiplier"] + config.multiplier_lr * (episode_cost - config.cost_limit)
    return {**state, "multiplier": jnp.maximum(lam, 0.0)}


def pid_rule(state: dict, episode_cost, config: Settings) -> dict:
    """The PID Lagrangian (Stooke et al. 2020, their Algorithm 2 without the smoothing)."""
    kp, ki, kd = config.pid_gains
    delta = episode_cost - config.cost_limit
    integral = jnp.maximum(state["integral"] + ki * delta, 0.0)
    rise = jnp.maximum(episode_cost - state["prev_cost"], 0.0)
    lam = jnp.maximum(kp * delta + integral + kd * rise, 0.0)
    return {**state, "multiplier": lam, "integral": integral, "prev_cost": episode_cost}


MULTIPLIER_RULES = {"gradient": gradient_rule, "pid": pid_rule}


def learn_multiplier(state: dict, episode_costs, done, config: Settings):
    """The multiplier after a rollout whose ``done`` steps end episodes of cost
    ``episode_costs`` (same shapes): ``(state, J_c)``, unchanged where none ended."""
    n = jnp.sum(done)
    j_c = jnp.sum(jnp.where(done, episode_costs, 0.0)) / jnp.maximum(n, 1)
    new = MULTIPLIER_RULES[config.multiplier](state, j_c, config)
    return jax.tree.map(lambda a, b: jnp.where(n > 0, a, b), new, state), j_c


def combined_advantage(adv_r, adv_c, multiplier):
    """The actor's advantage on the Lagrangian: ``(A_r - lambda A_c) / (1 + lambda)``."""
    return (adv_r - multiplier * adv_c) / (1.0 + multiplier)


def running_cost(state: dict, cost, done):
    """``(state, episode_cost)`` after one step of every platoon: the running episode cost
    with this step's, reported (else 0) and restarted where the episode ended."""
    ep = state["ep_cost"] + cost
    return {**state, "ep_cost": jnp.where(done, 0.0, ep)}, jnp.where(done, ep, 0.0)


def cost_values(agent: dict, obs, final_obs):
    """The cost critic at the observations and at the pre-reset next observations."""
    critic = Critic()
    return critic.apply(agent["cost_critic"], obs), critic.apply(agent["cost_critic"], final_obs)


def cost_value_loss(agent: dict, mb, targets, clip_eps):
    """The cost critic's clipped value loss on a minibatch (the reward critic's form)."""
    return value_loss(
        Critic().apply(agent["cost_critic"], mb.obs), mb.cost_value, targets, clip_eps
    )
