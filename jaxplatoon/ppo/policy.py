"""A trained controller from a runner: the actor's mean through the safety layer, with
the identification state the layer's HDV model reads (fixed, or an argument to go on
identifying online, :mod:`jaxplatoon.sumo`)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax

from jaxplatoon import safety
from jaxplatoon.config import require_one_cav
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.networks import Actor
from jaxplatoon.ppo.train import components


class PolicyParts(NamedTuple):
    """What :func:`trained_policy` reads from a runner: the agent and the SI state (e.g.
    one member's, sliced out of a stacked runner under ``vmap``)."""

    agent: dict
    si_state: object


def trained_policy(runner, config: TrainConfig):
    """The trained controller for :func:`jaxplatoon.simulate`: the mean action through the
    safety layer (for the safe controllers) with the final identification state.

    The layer's HDV model is ``config``'s estimator: evaluating a ``safe_rl_si`` runner
    with ``config.replace(estimator="nominal", nominal_alphas=(3.0, 3.0, 3.0))`` is the
    authors' "safe RL without SI" (their SI-trained actor with the nominal model).
    Its extras hold ``u_safe`` (u - mu), ``infeasible``, ``h_cav`` and ``active`` (the
    rows binding at the mean, :func:`jaxplatoon.safety.row_names` order)."""
    act = identifying_policy(runner, config)
    si_state = runner.si_state
    if act.estimator.platoon_axis is not None and si_state is not None:
        si_state = jax.tree.map(lambda x: x[0], si_state)  # platoon 0's drivers' models

    def policy(key, obs, state, env_params):
        return act(si_state, key, obs, state, env_params)

    return policy


@functools.lru_cache(maxsize=32)
def policy_of_parts(config: TrainConfig):
    """``parts -> trained_policy(parts, config)``, one object per config: with
    :class:`jaxplatoon.evaluation.WithParts` every run of the config is evaluated by one
    compiled program, its arrays arguments rather than constants."""
    return functools.partial(trained_policy, config=config)


def identifying_policy(runner, config: TrainConfig):
    """:func:`trained_policy` with the identification state an argument:
    ``policy(si_state, key, obs, state, env_params) -> (u, extras)``, ``si_state`` one
    platoon's (for per-platoon models, a slice of the runner's). ``policy.estimator`` is
    the config's :class:`jaxplatoon.si.Estimator`, to go on identifying online."""
    require_one_cav(
        config.platoon, "trained_policy (jaxplatoon.multi.evaluate has the multi-CAV one)"
    )
    agent = jax.lax.stop_gradient(runner.agent)
    c = components(config)

    def policy(si_state, key, obs, state, env_params):
        del key
        f_hat = c.estimator.predict(si_state, state, env_params)
        mu = Actor().apply(agent["actor"], obs, env_params.a_min, env_params.a_max)
        _, info_mean, _, u, info = safety.mean_then_sample(
            c.safe_action, agent["cbf"], mu, lambda mu_s: mu_s, state, f_hat, env_params
        )  # the safe mean, passed through the layer again
        return u, {
            "infeasible": info.infeasible,
            "u_safe": u - mu,  # the layer's correction of the actor's mean
            "h_cav": info.h_cav,
            "active": safety.active_rows(info_mean),  # rows binding at the mean
        }

    policy.estimator = c.estimator
    return policy
