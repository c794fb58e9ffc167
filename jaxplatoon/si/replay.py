"""A fixed-size ring replay buffer as a pure pytree."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Replay(NamedTuple):
    """Rows of observed transitions; the oldest are overwritten first."""

    data: jax.Array  # (capacity, width)
    ptr: jax.Array  # int32 next write position
    count: jax.Array  # int32 valid rows, <= capacity


def replay_init(capacity: int, width: int, dtype=jnp.float32) -> Replay:
    """An empty buffer of ``capacity`` rows."""
    return Replay(jnp.zeros((capacity, width), dtype), jnp.int32(0), jnp.int32(0))


def replay_add(buf: Replay, rows: jax.Array, mask=None) -> Replay:
    """Write ``rows`` (k, width) at the pointer, wrapping around; rows with ``mask`` False
    are skipped. k must not exceed the capacity."""
    k, cap = rows.shape[0], buf.data.shape[0]
    if k > cap:
        raise ValueError(f"cannot add {k} rows at once to a replay buffer of capacity {cap}")
    mask = jnp.ones((k,), bool) if mask is None else mask
    offset = jnp.cumsum(mask) - 1
    idx = jnp.where(mask, (buf.ptr + offset) % cap, cap)  # cap = out of range: dropped
    data = buf.data.at[idx].set(rows, mode="drop")
    n_new = jnp.sum(mask).astype(jnp.int32)
    return Replay(data, (buf.ptr + n_new) % cap, jnp.minimum(buf.count + n_new, cap))


def replay_sample(key, buf: Replay, batch: int) -> jax.Array:
    """``batch`` rows drawn uniformly with replacement from the valid ones."""
    idx = jax.random.randint(key, (batch,), 0, jnp.maximum(buf.count, 1))
    return buf.data[idx]
