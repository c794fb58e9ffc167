"""The nominal estimator: the linear physics part with fixed coefficients and no bias, the
paper's "safe RL without SI". The coefficients are a choice that matters (it decides
whether safe RL without SI collides when a follower surges): (1, 1, 1) by default, the
untrained initial values of the learned model; the authors' test script uses (3, 3, 3)."""

from __future__ import annotations

import jax.numpy as jnp

from jaxplatoon.si.base import Estimator, features, positions, scatter, stateless


def physics(alpha, x):
    """``alpha1 ds - alpha2 dv + alpha3 dv_prev`` (m/s^2) for deviation features x (..., 3)."""
    return alpha[0] * x[..., 0] - alpha[1] * x[..., 1] + alpha[2] * x[..., 2]


def make(
    n: int, cav: int, s_star: float, v_star: float, alphas=(1.0, 1.0, 1.0), per_platoon=False
) -> Estimator:
    """F_hat from :func:`physics` with the fixed ``alphas``."""

    def f_hat(env_state, params):
        del params
        x = features(env_state.s, env_state.v, n, cav, s_star, v_star)
        return scatter(physics(jnp.asarray(alphas, x.dtype), x), n, cav)

    return stateless(f_hat, len(positions(n, cav)), per_platoon)
