"""Collisions by responsibility: who ran into whom.

Vehicle ``i >= 1`` *runs into* its leader ``i - 1`` when its own spacing ``s_i`` reaches 0.
An episode's collision is its first step with some spacing at or below 0 (the episode ends
there, :func:`jaxplatoon.env.step`); the vehicles whose gaps closed at that step are the
ones that ran into their leaders. Three kinds (:data:`KINDS`) sort them by what the CAV
could have prevented:

- ``cav_at_fault``: the CAV ran into its leader;
- ``cav_rear_ended``: the first follower ran into the CAV;
- ``other``: HDV 1 into the head, or a follower into a follower (vehicles ahead of the
  CAV or behind its first follower).

A collision may be of several kinds at once (two gaps closing in the same step). Works on
JAX and NumPy arrays alike, with any leading axes.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

KINDS = {
    "cav_at_fault": "the CAV ran into its leader",
    "cav_rear_ended": "the first follower ran into the CAV",
    "other": "HDV 1 into the head or a follower into a follower",
}


def first_collision(s):
    """From spacings ``s`` (T+1, n) including the initial state: ``(step, by)``, the first
    step whose transition leaves a spacing <= 0 (0-based; -1 for none; step t moves state
    t to state t + 1) and ``by`` (n,) bool, whose own gaps closed at that step (all False
    for none; entry 0, the head, always False)."""
    hit = s[1:, 1:] <= 0.0  # (T, n-1)
    any_hit = jnp.any(hit, axis=-1)
    step = jnp.where(jnp.any(any_hit), jnp.argmax(any_hit), -1)
    by = jnp.where(step >= 0, hit[jnp.maximum(step, 0)], False)
    return step, jnp.concatenate([jnp.zeros((1,), bool), by])


def kinds(by, cav: int) -> dict:
    """The kinds of :data:`KINDS` of collisions ``by`` (..., n) bool, each (...,) bool."""
    xp = np if isinstance(by, np.ndarray) else jnp
    n = by.shape[-1]
    others = [i for i in range(1, n) if i not in (cav, cav + 1)]
    zero = xp.zeros(by.shape[:-1], bool)
    return {
        "cav_at_fault": by[..., cav],
        "cav_rear_ended": by[..., cav + 1] if cav + 1 < n else zero,
        "other": xp.any(by[..., others], axis=-1) if others else zero,
    }


def vehicle_name(i: int, cav) -> str:
    """``head``, ``CAV`` or ``HDV i``; with several CAVs (``cav`` a tuple) ``CAV i``."""
    if not isinstance(cav, int):
        return "head" if i == 0 else f"CAV {i}" if i in cav else f"HDV {i}"
    return "head" if i == 0 else "CAV" if i == cav else f"HDV {i}"


def describe(by, cav) -> str | None:
    """Who ran into whom, e.g. ``"CAV into HDV 1"`` (several joined by ``"; "``), or None
    for no collision."""
    by = np.asarray(by, bool)
    parts = [f"{vehicle_name(i, cav)} into {vehicle_name(i - 1, cav)}" for i in np.flatnonzero(by)]
    return "; ".join(parts) or None
