"""The guarantee at scale: the safety layer against a million adversarial episodes."""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import env as env_lib
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.falsify.search import (
    Problem,
    _es_sample,
    _es_update,
    _es_weights,
    objectives,
    problem,
)
from jaxplatoon.falsify.space import SearchSpace, series
from jaxplatoon.rollout import H_TOL


def oracle_layer(base):
    """The safety layer with the oracle estimate (the true HDV accelerations) around
    ``base``: the default layer of :func:`guarantee`."""
    from jaxplatoon.safety import safe_policy

    return safe_policy(base)


def _episode_stats(traj, p, tol):
    """Per episode: the CAV-CBF bookkeeping of :func:`guarantee`."""
    c = p.cav
    h = traj.s[:, c] - p.tau * traj.v[:, c]  # (T+1,)
    infeasible = traj.extras["infeasible"]  # (T,)
    checked = ~infeasible & (h[:-1] >= -tol)
    violated = checked & (h[1:] < -tol)
    leader_beyond = infeasible & (traj.a[:, c - 1] < p.a_min)
    first = jnp.argmax(infeasible)
    bad = jnp.argmax(violated)
    h_alive, _ = series(traj, p)
    return {
        "checked": jnp.sum(checked),
        "violations": jnp.sum(violated),
        "infeasible": jnp.sum(infeasible),
        "infeasible_leader_beyond_a_min": jnp.sum(leader_beyond),
        "collided": jnp.any(traj.s[1:, 1:] <= 0.0),
        "min_h": jnp.min(h_alive),  # the adversary's objective: up to the first collision
        "min_h_all": jnp.min(h[1:]),
        "min_h_checked": jnp.min(jnp.where(checked, h[1:], jnp.inf)),
        "first_infeasible": jnp.where(jnp.any(infeasible), first, -1),
        "infeasible_state": (traj.s[first], traj.v[first], traj.a[first]),
        "first_violation": jnp.where(jnp.any(violated), bad, -1),
        "violation_state": (traj.s[bad], traj.v[bad], traj.a[bad]),
    }


@functools.lru_cache(maxsize=8)
def _generation(prob: Problem, batch: int, tol: float, devices: int):
    """One ES generation of ``batch`` adversarial episodes on h_c, with their statistics;
    with ``devices > 1`` the episodes split over that many devices."""
    t = objectives(prob)["h_cav"]
    place = None
    if devices > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.asarray(jax.devices()[:devices]), ("episodes",))
        place = NamedSharding(mesh, PartitionSpec("episodes"))
    w = _es_weights(batch)

    def one(y):
        z = prob.to_z(y, t)
        traj, p = prob.episode(z, t)
        return _episode_stats(traj, p, tol)

    @jax.jit
    def generation(mean, sigma, key):
        ys = _es_sample(prob, t, mean, sigma, key, batch, place)
        stats = jax.vmap(one)(ys)
        mean, sigma, _ = _es_update(mean, sigma, ys, stats["min_h"], w)
        return mean, sigma, stats

    return generation


def guarantee(
    params: env_lib.EnvParams,
    key,
    *,
    layer=oracle_layer,
    platoon: PlatoonConfig = PlatoonConfig(),
    space: SearchSpace = SearchSpace(cav_command=True),
    episodes: int = 10**6,
    batch: int = 4096,
    generations: int = 25,
    steps: int | None = None,
    keep: int = 256,
    split: bool | None = None,
    report=None,
) -> dict:
    """The CAV-CBF guarantee against ``episodes`` adversarial episodes.

    The adversary is an evolution strategy minimising the episode's minimum ``h_c`` over
    ``space`` (default: every override, initial perturbation and driver, and the CAV's
    command ``u_rl`` as a profile), restarted from a random point every ``generations``
    generations of ``batch`` episodes; ``layer`` (default :func:`oracle_layer`) filters
    the command. Every step is checked: a step is *checked* when its QP is feasible and
    ``h_c >= -H_TOL`` before it (1e-4 m), and a *violation* when ``h_c < -H_TOL`` after it.

    Every step is checked, those after a collision too (the episode runs on: the layer's
    algebra holds on any state). The adversary ranks episodes by their minimum ``h_c`` up
    to the first collision (:func:`series`).

    Returns counts (episodes, steps, checked steps, violations, infeasible steps and how
    many of them follow a leader braking beyond a_min, episodes that collide), the worst
    ``h_c`` up to the first collision, over every step, and after checked steps, the
    episodes per second, and up to ``keep`` infeasible (and every violating) episodes'
    first such step with its state ``s``, ``v`` and accelerations.

    ``split`` (default: where there are several devices and they divide ``batch``) splits
    each generation's episodes over every device.
    """
    if episodes < 1 or batch < 1 or generations < 1:
        raise ValueError("guarantee: episodes, batch and generations must be >= 1")
    devices = jax.device_count()
    if split is None:
        split = devices > 1 and batch % devices == 0
    if split and batch % devices:
        raise ValueError(f"guarantee: batch {batch} does not split over {devices} devices")
    space = space.replace(cav_command=True)
    prob = problem(layer, params, platoon, space, steps)
    generation = _generation(prob, int(batch), H_TOL, devices if split else 1)
    D = prob.lay.lo.size
    t_h = objectives(prob)["h_cav"]
    totals = dict.fromkeys(
        ("checked", "violations", "infeasible", "infeasible_leader_beyond_a_min", "collided"), 0
    )
    min_h, min_h_all, min_h_checked = np.inf, np.inf, np.inf
    infeasible_records, violation_records = [], []
    done, g, t_start, compile_s = 0, 0, time.perf_counter(), None
    episodes_with_infeasible = 0
    while done < episodes:
        if g % generations == 0:
            key, k0 = jax.random.split(key)
            mean, sigma = prob.sample(k0, t_h), jnp.full((D,), 0.3)
        key, k = jax.random.split(key)
        t0 = time.perf_counter()
        mean, sigma, stats = generation(mean, sigma, k)
        stats = jax.device_get(stats)
        if compile_s is None:
            compile_s = time.perf_counter() - t0
        for name in totals:
            totals[name] += int(np.sum(stats[name]))
        min_h = min(min_h, float(np.min(stats["min_h"])))
        min_h_all = min(min_h_all, float(np.min(stats["min_h_all"])))
        min_h_checked = min(min_h_checked, float(np.min(stats["min_h_checked"])))
        with_inf = np.flatnonzero(stats["first_infeasible"] >= 0)
        episodes_with_infeasible += with_inf.size
        for name, idx, records, state in (
            ("first_infeasible", with_inf, infeasible_records, "infeasible_state"),
            ("first_violation", np.flatnonzero(stats["first_violation"] >= 0),
             violation_records, "violation_state"),
        ):  # fmt: skip
            for i in idx[np.argsort(stats["min_h"][idx])][:keep]:
                s, v, a = (x[i] for x in stats[state])
                records.append(
                    {
                        "episode": done + int(i),
                        "step": int(stats[name][i]),
                        "min_h_cav": float(stats["min_h"][i]),
                        "s": np.round(s, 4).tolist(),
                        "v": np.round(v, 4).tolist(),
                        "a": np.round(a, 4).tolist(),
                    }
                )
        infeasible_records = sorted(infeasible_records, key=lambda r: r["min_h_cav"])[:keep]
        done += batch
        g += 1
        if report is not None and (g % generations == 0 or done >= episodes):
            rate = done / (time.perf_counter() - t_start)
            report(
                f"guarantee: {done:,} episodes, {totals['violations']} violations on "
                f"{totals['checked']:,} checked steps, {totals['infeasible']:,} infeasible "
                f"steps, worst h_c {min_h:.4g} m; {rate:,.0f} episodes/s"
            )
    wall = time.perf_counter() - t_start
    return {
        "episodes": done,
        "steps_per_episode": prob.steps,
        "batch": batch,
        "devices": devices if split else 1,
        "generations_per_restart": generations,
        **totals,
        "episodes_with_infeasible": episodes_with_infeasible,
        "min_h_cav": min_h,
        "min_h_cav_after_collisions": min_h_all,
        "min_h_cav_checked": min_h_checked,
        "seconds": wall,
        "first_generation_seconds": compile_s,
        "episodes_per_s": done / wall,
        # after the first generation (which compiles): the rate a longer run approaches
        "steady_episodes_per_s": (done - batch) / max(wall - compile_s, 1e-9)
        if done > batch
        else None,
        "infeasible_examples": infeasible_records,
        "violation_examples": violation_records,
    }
