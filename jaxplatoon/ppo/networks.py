"""Actor and critic: 64x64 tanh MLPs with orthogonal initialisation (PureJaxRL style).

The orthogonal initialiser (:mod:`jaxplatoon.initializers`) is written without QR, which
can deadlock XLA's CPU thread pool on 2 cores, and draws its numbers flat, which compiles
faster.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant

from jaxplatoon.initializers import orthogonal


class Actor(nn.Module):
    """Mean acceleration squashed into [a_min, a_max]; the log std is a separate parameter."""

    hidden: tuple[int, ...] = (64, 64)

    @nn.compact
    def __call__(self, obs, a_min, a_max):
        x = obs
        for h in self.hidden:
            x = nn.tanh(nn.Dense(h, kernel_init=orthogonal(np.sqrt(2)), bias_init=constant(0.0))(x))
        raw = nn.Dense(1, kernel_init=orthogonal(0.01), bias_init=constant(0.0))(x)[..., 0]
        mid, half = 0.5 * (a_max + a_min), 0.5 * (a_max - a_min)
        return mid + half * jnp.tanh(raw)


class Critic(nn.Module):
    """State value."""

    hidden: tuple[int, ...] = (64, 64)

    @nn.compact
    def __call__(self, obs):
        x = obs
        for h in self.hidden:
            x = nn.tanh(nn.Dense(h, kernel_init=orthogonal(np.sqrt(2)), bias_init=constant(0.0))(x))
        return nn.Dense(1, kernel_init=orthogonal(1.0), bias_init=constant(0.0))(x)[..., 0]
