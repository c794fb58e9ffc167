"""The safety cost of constrained RL: the barriers the safety layer protects, as a cost.

PPO-Lagrangian (``ppo_lagrangian``, :mod:`jaxplatoon.ppo.lagrangian`) is judged against
the same barriers as the safety layer: the cost of a step is

    c = 1[h_c(x') < -H_TOL or some h_j(x') < -H_TOL] + collision_penalty 1[collision],

at the state ``x'`` the step reached, with ``h_c`` the CAV barrier ``PlatoonConfig.barrier``
names and ``h_j`` the followers' reduced-order CBFs (:func:`jaxplatoon.barriers.
barrier_values`, the layer's own rows). A collision costs what the reward's collision
term charges (``RewardConfig.collision_penalty``: 100 in the paper's reward, 0 in the
authors', where an episode runs on after a collision). ``H_TOL`` (1e-4 m) is float32
round-off on a barrier held at its boundary, not a violation.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxplatoon.barriers import barrier_values

H_TOL = 1e-4  # m, the tolerance below zero before h counts as negative


def violated(s, v, params):
    """Whether some barrier of the layer is below ``-H_TOL`` at spacings ``s``, speeds ``v``
    (n,): the CAV's, or a follower's (of any CAV, with several)."""
    h_c, h_f = barrier_values(s, v, params)
    return jnp.any(h_c < -H_TOL) | jnp.any(h_f < -H_TOL)


def step_cost(s, v, collided, params):
    """The cost (float32) of a step that reached ``(s, v)``: 1 for a violated barrier, plus
    the reward's collision penalty where a collision began."""
    hit = jnp.where(collided, params.reward.collision_penalty, 0.0)
    return violated(s, v, params).astype(jnp.float32) + hit
