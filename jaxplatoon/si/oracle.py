"""The oracle estimator: the true car-following model and scenario overrides (tests,
analysis, an upper bound on what identification can give the safety layer)."""

from __future__ import annotations

import jax.numpy as jnp

from jaxplatoon.si.base import Estimator, positions


def make(n: int, cav: int, per_platoon: bool = False) -> Estimator:
    """F_hat = what every HDV will do at this step (:func:`jaxplatoon.env.true_accelerations`)."""
    from jaxplatoon.env import true_accelerations

    n_pos = len(positions(n, cav))

    def init(key, num_platoons: int = 1):
        del key, num_platoons

    def observe(key, state, x, y, mask):
        del key, x, y, mask
        return state, jnp.zeros((n_pos,))

    def predict(state, env_state, params):
        del state
        return true_accelerations(env_state, params)

    return Estimator(init, observe, predict, 0 if per_platoon else None)
