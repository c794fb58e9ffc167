"""Several CAVs in one platoon: each CAV's sub-platoon, seen as the paper's platoon.

CAV k at index ``c_k`` depends on its leader ``c_k - 1`` (an HDV, the head or the CAV
ahead) and on its followers, the HDVs behind it up to the next CAV
(:attr:`jaxplatoon.config.PlatoonConfig.sub_platoons`). Its *view* is that stretch of the
platoon, ``s`` and ``v`` of vehicles ``c_k - 1 .. e_k - 1`` with the CAV at index 1: a
platoon of the paper's form, so the safety layer, the reward and the CBFs of one CAV apply
to it unchanged (``params.replace(n=M, cav=1)``). Views of different lengths are padded to
the longest, ``M``, so that one ``vmap`` covers every CAV of every platoon: a padded
follower is a virtual HDV :data:`PAD_GAP` behind its predecessor at the CAV's speed with
no acceleration, so far back that no row of the layer binds on it (its CBF and its slack
row stay slack) and the reward does not count it (its stability weight is 0).
"""

from __future__ import annotations

from functools import cache
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon.config import sub_platoon_spans

PAD_GAP = 1000.0  # m, the gap of a padded follower to the vehicle ahead of it


class Layout(NamedTuple):
    """Where each CAV's view comes from: ``index`` (K, M), the platoon index of each view
    slot (a padded slot repeats the CAV's), and ``valid`` (K, M), which slots are real."""

    index: np.ndarray
    valid: np.ndarray

    @property
    def size(self) -> int:
        """M, the length of every view."""
        return self.index.shape[1]


@cache
def layout(n: int, cavs: tuple[int, ...]) -> Layout:
    """The views of the CAVs ``cavs`` (sorted) in a platoon of ``n``."""
    spans = sub_platoon_spans(n, cavs)
    size = max(e - first for first, e in spans)
    index = np.zeros((len(cavs), size), np.int32)
    valid = np.zeros((len(cavs), size), bool)
    for k, (first, e) in enumerate(spans):
        real = np.arange(first, e)
        index[k] = first + 1
        index[k, : real.size] = real
        valid[k, : real.size] = True
    return Layout(index, valid)


def view(s, v, f_hat, lay: Layout):
    """Every CAV's view, ``(s, v, f_hat)`` each (K, M): spacings with padded followers
    :data:`PAD_GAP` behind, speeds with them at the CAV's, estimates with them at 0."""
    index, valid = jnp.asarray(lay.index), jnp.asarray(lay.valid)
    v_cav = v[index[:, 1:2]]
    return (
        jnp.where(valid, s[index], PAD_GAP),
        jnp.where(valid, v[index], v_cav),
        jnp.where(valid, f_hat[index], 0.0),
    )


def view_params(params, size: int):
    """``params`` for a view of ``size`` vehicles: the CAV at index 1, one CAV."""
    return params.replace(n=size, cav=1, cavs=())


def observations(s_v, v_v, lay: Layout, s_star, v_star) -> jax.Array:
    """Each CAV's own observation, (K, 2M - 1 + K): its view's normalised deviations (as
    :func:`jaxplatoon.env.observation`, padded slots 0) and a one-hot of its index."""
    valid = jnp.asarray(lay.valid)
    ds = jnp.where(valid[:, 1:], (s_v[:, 1:] - s_star) / s_star, 0.0)
    dv = jnp.where(valid, (v_v - v_star) / v_star, 0.0)
    k = lay.index.shape[0]
    return jnp.concatenate([ds, dv, jnp.eye(k, dtype=ds.dtype)], axis=-1)


def own_collisions(collided_by, lay: Layout) -> jax.Array:
    """(K,) bool: a gap closed in the CAV's sub-platoon (the CAV's own or a follower's)."""
    slots = jnp.asarray(lay.valid[:, 1:])
    return jnp.any(collided_by[jnp.asarray(lay.index[:, 1:])] & slots, axis=-1)
