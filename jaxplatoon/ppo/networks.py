"""Actor and critic: 64x64 tanh MLPs with orthogonal initialisation (PureJaxRL style).

The orthogonal initialiser is written here without QR: LAPACK's QR (``geqrf``/``orgqr``),
batched when seeds are vmapped, can deadlock XLA's CPU thread pool on 2 cores.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax.linen.initializers import constant


def orthonormal_columns(a: jax.Array) -> jax.Array:
    """The Q of ``a = QR`` (a (rows, cols), rows >= cols) with R's diagonal positive.

    Classical Gram-Schmidt with one reorthogonalisation pass per column ("twice is
    enough"): orthogonal to float round-off, and equal (to round-off) to LAPACK's QR with
    the sign of R's diagonal folded into Q, as ``jax.random.orthogonal`` does. Matrix-
    vector products only, in a ``fori_loop`` over columns.
    """
    cols = a.shape[-1]
    idx = jnp.arange(cols)

    def body(j, q):
        v = a[:, j]
        live = (idx < j).astype(a.dtype)  # columns already orthonormalised
        for _ in range(2):
            v = v - q @ (live * (q.T @ v))
        return q.at[:, j].set(v / jnp.sqrt(jnp.sum(v * v)))

    return jax.lax.fori_loop(0, cols, body, jnp.zeros_like(a))


def orthogonal(scale: float = 1.0):
    """A Dense kernel initialiser: ``scale`` times a uniformly (Haar) distributed matrix
    with orthonormal rows or columns, whichever are fewer. Same distribution, and for the
    same key the same matrix to round-off, as ``flax.linen.initializers.orthogonal``."""

    def init(key, shape, dtype=jnp.float32):
        n_rows, n_cols = int(np.prod(shape[:-1])), shape[-1]
        z = jax.random.normal(key, (max(n_rows, n_cols), min(n_rows, n_cols)), dtype)
        q = orthonormal_columns(z)
        q = q.T if n_rows < n_cols else q
        return jnp.asarray(scale, dtype) * q.reshape(shape)

    return init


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
