"""The robust barrier's guarantee with several CAVs, on random adversarial episodes.

Every episode starts from a random state around the equilibrium; every human driver (the
head too) follows its own random piecewise-constant acceleration in [-b_lead, a_max +
5] (any acceleration, braking within the bound the barrier assumes), and every CAV's
RL command is a random piecewise-constant profile in [a_min, a_max], passed through its
own robust layer (:func:`jaxplatoon.multi.layer.cav_actions`, the IPM, no estimate of
its leader: F_hat = 0). The drivers' own collisions do not end an episode. The claim
checked: a CAV that starts inside its safe set (h_r >= 0) stays inside (h_r >= -TOL at
every step) and its own gap never closes, and braking is always feasible. A CAV ahead
is a leader too: it brakes at most at a_min, within b_lead when b_lead >= -a_min.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import barriers, env, safety, subplatoons
from jaxplatoon.collisions import first_collision
from jaxplatoon.multi import layer
from jaxplatoon.scenarios import Profile

TOL = 1e-3  # m, float32 round-off of h_r (terms of ~100 m)
COUNTS = ("cavs_inside", "left_safe_set", "cav_at_fault_inside", "infeasible", "collided")


def _episode(key, params, steps: int, segment_steps: int):
    """One adversarial episode's counts, each over the platoon's CAVs."""
    n, cavs = params.n, params.cavs
    k_s, k_v, k_a, k_u = jax.random.split(key, 4)
    segments = -(-steps // segment_steps)
    s = params.s_star * jax.random.uniform(k_s, (n,), minval=0.4, maxval=1.6)
    v = jnp.clip(params.v_star + jax.random.uniform(k_v, (n,), minval=-8.0, maxval=8.0), 0.0)
    hdv = ~np.isin(np.arange(n), cavs)
    accel = jax.random.uniform(k_a, (n, segments), minval=-params.b_lead,
                               maxval=params.a_max + 5.0)  # fmt: skip
    u_rl = jax.random.uniform(k_u, (segments, len(cavs)), minval=params.a_min,
                              maxval=params.a_max)  # fmt: skip
    p = params.replace(disturbance=Profile(jnp.asarray(hdv), accel, segment_steps))
    act, theta = safety.make_safe_action("ipm"), layer.initial_theta(params)
    lay = subplatoons.layout(n, cavs)
    one = subplatoons.view_params(params, lay.size)

    def h_of(state):
        s_v, v_v, _ = subplatoons.view(state.s, state.v, state.v, lay)
        return jax.vmap(lambda s, v: barriers.robust_h(s, v, one))(s_v, v_v)

    def body(state, t):
        u, info = layer.cav_actions(act, theta, u_rl[t // segment_steps], state,
                                    jnp.zeros(n), p)  # fmt: skip
        nxt, _ = env.transition(state, u, 0.0, p)
        return nxt, (h_of(nxt), info.infeasible, nxt.s)

    start = env.EnvState(s=s, v=v, t=jnp.int32(0))
    _, (h, infeasible, s_t) = jax.lax.scan(body, start, jnp.arange(steps))
    inside = h_of(start) >= 0.0  # (k,)
    _, by = first_collision(jnp.concatenate([start.s[None], s_t]))
    # a CAV's own gap closing at any step (the drivers' collisions do not end the episode)
    ran_in = jnp.any(s_t[:, np.asarray(cavs)] <= 0.0, axis=0)
    return {
        "cavs_inside": jnp.sum(inside),
        "left_safe_set": jnp.sum(inside & jnp.any(h < -TOL, axis=0)),
        "cav_at_fault_inside": jnp.sum(inside & ran_in),
        "infeasible": jnp.sum(infeasible),
        "collided": jnp.any(by).astype(jnp.int32),
    }


@functools.lru_cache(maxsize=8)
def _batch(params_static, steps: int, segment_steps: int):
    del params_static  # the cache key: the platoon's static fields
    return jax.jit(
        lambda keys, p: jax.tree.map(
            jnp.sum, jax.vmap(lambda k: _episode(k, p, steps, segment_steps))(keys)
        )
    )


def guarantee(platoon, key, episodes: int = 1_000_000, batch: int = 4096, steps: int = 100,
              segment_steps: int = 10) -> dict:  # fmt: skip
    """The counts of :data:`COUNTS` summed over ``episodes`` adversarial episodes of
    ``platoon`` (its layer's barrier and b_lead), ``batch`` at a time, with the episodes'
    CAVs that started inside the robust barrier's safe set; ``left_safe_set`` and
    ``cav_at_fault_inside`` are what the guarantee says are 0 for the robust barrier (the
    paper's layer, measured on the same h_r, shows what it misses)."""
    if not platoon.cavs:
        raise ValueError("the multi-CAV guarantee takes a platoon of several CAVs")
    p = env.make_params(platoon.replace(heterogeneous=False))
    run = _batch((platoon.n, platoon.cavs, platoon.barrier), steps, segment_steps)
    totals = dict.fromkeys(COUNTS, 0)
    done = 0
    while done < episodes:
        size = min(batch, episodes - done)
        keys = jax.random.split(jax.random.fold_in(key, done), size)
        out = run(keys, p)
        totals = {k: totals[k] + int(out[k]) for k in COUNTS}
        done += size
    return {"episodes": done, "steps": steps, **totals}
