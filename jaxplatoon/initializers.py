"""Dense kernel initialisers whose random draws compile quickly.

Each draws its numbers as one flat vector and reshapes it. For ``jax.random`` (threefry,
partitionable or not) that gives the same numbers as drawing the shape directly, but XLA
compiles some multi-axis draws several times more slowly: a (64, 9) Gaussian, the actor's
first layer, compiles about 4 times slower than the same 576 numbers drawn flat on 2 CPU
cores, and a (3, 100) draw vmapped over 3 models about 2 times slower. The networks'
initialisation is a large share of a trainer's compile time, so every kernel here is
drawn flat.

``orthogonal`` is written without QR: LAPACK's QR (``geqrf``/``orgqr``), batched when seeds
are vmapped, can deadlock XLA's CPU thread pool on 2 cores.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def _flat(draw, key, shape, dtype):
    """``draw(key, shape, dtype)`` with the numbers drawn as one vector."""
    return draw(key, (math.prod(shape),), dtype).reshape(shape)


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
    """``scale`` times a uniformly (Haar) distributed matrix with orthonormal rows or
    columns, whichever are fewer. Same distribution, and for the same key the same matrix
    to round-off, as ``flax.linen.initializers.orthogonal``."""

    def init(key, shape, dtype=jnp.float32):
        n_rows, n_cols = math.prod(shape[:-1]), shape[-1]
        z = _flat(jax.random.normal, key, (max(n_rows, n_cols), min(n_rows, n_cols)), dtype)
        q = orthonormal_columns(z)
        q = q.T if n_rows < n_cols else q
        return jnp.asarray(scale, dtype) * q.reshape(shape)

    return init


def variance_scaling(scale: float, distribution: str):
    """Fan-in variance scaling of a Dense kernel (fan in = the product of all axes but
    the last): for the same key the same numbers, bit for bit, as
    ``flax.linen.initializers.variance_scaling(scale, "fan_in", distribution)``.
    ``distribution`` is ``"truncated_normal"`` (on (-2, 2), rescaled to the variance) or
    ``"normal"``."""
    if distribution not in ("truncated_normal", "normal"):
        raise ValueError(
            f"variance_scaling: distribution must be 'truncated_normal' or 'normal', "
            f"got {distribution!r}"
        )

    def init(key, shape, dtype=jnp.float32):
        variance = jnp.array(scale / math.prod(shape[:-1]), dtype=dtype)
        if distribution == "normal":
            return _flat(jax.random.normal, key, shape, dtype) * jnp.sqrt(variance)
        stddev = jnp.sqrt(variance) / jnp.array(0.87962566103423978, dtype)
        draw = lambda k, s, d: jax.random.truncated_normal(k, -2, 2, s, d)  # noqa: E731
        return _flat(draw, key, shape, dtype) * stddev

    return init


def lecun_normal():
    """flax's default Dense kernel initialiser (fan-in truncated normal), drawn flat."""
    return variance_scaling(1.0, "truncated_normal")
