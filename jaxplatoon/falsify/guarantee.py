"""The guarantee at scale: the safety layer against a million adversarial episodes."""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import env as env_lib
from jaxplatoon.barriers import barrier
from jaxplatoon.collisions import KINDS, first_collision, kinds
from jaxplatoon.config import PlatoonConfig, require_one_cav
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


# the per-episode counts :func:`guarantee` sums (the rest of _episode_stats are records)
COUNTS = (
    "checked",
    "violations",
    "infeasible",
    "infeasible_leader_beyond_a_min",
    "started_outside",
    "infeasible_inside",
    "collided",
    *(f"collided_{k}" for k in KINDS),
    "collided_cav_at_fault_inside",
)


def _episode_stats(traj, p, tol):
    """Per episode: the CAV-barrier bookkeeping of :func:`guarantee` (the barrier
    ``p.barrier`` names), and who ran into whom at the first collision."""
    c = p.cav
    h = jax.vmap(barrier(p).h_cav, in_axes=(0, 0, None))(traj.s, traj.v, p)  # (T+1,)
    infeasible = traj.extras["infeasible"]  # (T,)
    inside = h[0] >= 0.0  # the episode starts in the barrier's safe set
    _, by = first_collision(traj.s)
    kind = kinds(by, c)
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
        "started_outside": ~inside,
        "infeasible_inside": jnp.where(inside, jnp.sum(infeasible), 0),
        "collided": jnp.any(by),
        **{f"collided_{k}": x for k, x in kind.items()},
        "collided_cav_at_fault_inside": kind["cav_at_fault"] & inside,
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


def bounded_lead_space(platoon: PlatoonConfig, space: SearchSpace | None = None) -> SearchSpace:
    """The guarantee's adversary (default :class:`SearchSpace` with the CAV's command) with
    the car ahead of the CAV kept within ``[-b_lead, a_max]``: the robust barrier's one
    assumption (:mod:`jaxplatoon.barriers`); everything else as it was."""
    space = SearchSpace(cav_command=True) if space is None else space
    return space.replace(lead_accel=(-platoon.b_lead, platoon.a_max))


class _Tally:
    """What :func:`guarantee` keeps across generations: the counts, the worst values and
    up to ``keep`` examples of infeasible (every violating) episode's first such step."""

    def __init__(self, keep: int):
        self.keep, self.done = keep, 0
        self.totals = dict.fromkeys(COUNTS, 0)
        self.worst = {"min_h": np.inf, "min_h_all": np.inf, "min_h_checked": np.inf}
        self.records = {"first_infeasible": [], "first_violation": []}
        self.episodes_with_infeasible = 0

    def add(self, stats: dict) -> None:
        for name in self.totals:
            self.totals[name] += int(np.sum(stats[name]))
        for name in self.worst:
            self.worst[name] = min(self.worst[name], float(np.min(stats[name])))
        self.episodes_with_infeasible += int(np.sum(stats["first_infeasible"] >= 0))
        for name, state in (
            ("first_infeasible", "infeasible_state"),
            ("first_violation", "violation_state"),
        ):
            idx = np.flatnonzero(stats[name] >= 0)
            for i in idx[np.argsort(stats["min_h"][idx])][: self.keep]:
                s, v, a = (np.round(x[i], 4).tolist() for x in stats[state])
                self.records[name].append(
                    {"episode": self.done + int(i), "step": int(stats[name][i]),
                     "min_h_cav": float(stats["min_h"][i]), "s": s, "v": v, "a": a}
                )  # fmt: skip
        worst_first = sorted(self.records["first_infeasible"], key=lambda r: r["min_h_cav"])
        self.records["first_infeasible"] = worst_first[: self.keep]
        self.done += stats["min_h"].shape[0]

    def result(self, run: dict, params, wall: float, compile_s: float) -> dict:
        """:func:`guarantee`'s result: ``run`` (its settings), the counts, the worst values,
        the rates and the examples."""
        done, batch = self.done, run["batch"]
        return {
            "episodes": done,
            **run,
            "barrier": params.barrier,
            "b_lead": float(params.b_lead),
            **self.totals,
            "episodes_with_infeasible": self.episodes_with_infeasible,
            "min_h_cav": self.worst["min_h"],
            "min_h_cav_after_collisions": self.worst["min_h_all"],
            "min_h_cav_checked": self.worst["min_h_checked"],
            "seconds": wall,
            "first_generation_seconds": compile_s,
            "episodes_per_s": done / wall,
            # after the first generation (which compiles): the rate a longer run approaches
            "steady_episodes_per_s": (done - batch) / max(wall - compile_s, 1e-9)
            if done > batch
            else None,
            "infeasible_examples": self.records["first_infeasible"],
            "violation_examples": self.records["first_violation"],
        }

    def line(self, rate: float) -> str:
        t = self.totals
        return (
            f"guarantee: {self.done:,} episodes, {t['violations']} violations on "
            f"{t['checked']:,} checked steps, {t['infeasible']:,} infeasible steps, "
            f"{t['collided_cav_at_fault']:,} CAV-at-fault collisions, worst h_c "
            f"{self.worst['min_h']:.4g} m; {rate:,.0f} episodes/s"
        )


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
    """The CAV-barrier guarantee against ``episodes`` adversarial episodes.

    The adversary is an evolution strategy minimising the episode's minimum ``h_c`` (of
    the barrier ``params.barrier`` names) over ``space`` (default: every override,
    initial perturbation and driver, and the CAV's command ``u_rl`` as a profile;
    :func:`bounded_lead_space` keeps the car ahead within the robust barrier's bound),
    restarted from a random point every ``generations`` generations of ``batch``
    episodes; ``layer`` (default :func:`oracle_layer`) filters the command. Every step is
    checked: a step is *checked* when its QP is feasible and ``h_c >= -H_TOL`` before it
    (1e-4 m), and a *violation* when ``h_c < -H_TOL`` after it.

    Every step is checked, those after a collision too (the episode runs on: the layer's
    algebra holds on any state). The adversary ranks episodes by their minimum ``h_c`` up
    to the first collision (:func:`series`).

    Returns counts (:data:`COUNTS`: checked steps, violations, infeasible steps and how
    many of them follow a leader braking beyond a_min, episodes that start outside the
    safe set (``h_c < 0``), infeasible steps of those that start inside, episodes that
    collide, by who ran into whom (:mod:`jaxplatoon.collisions`), and CAV-at-fault
    collisions of those that start inside), the worst ``h_c`` up to the first collision,
    over every step, and after checked steps, the episodes per second, and up to ``keep``
    infeasible (and every violating) episodes' first such step with its state ``s``,
    ``v`` and accelerations.

    ``split`` (default: where there are several devices and they divide ``batch``) splits
    each generation's episodes over every device.
    """
    require_one_cav(platoon, "falsify.guarantee (several CAVs: jaxplatoon.multi.guarantee)")
    if episodes < 1 or batch < 1 or generations < 1:
        raise ValueError("guarantee: episodes, batch and generations must be >= 1")
    devices = jax.device_count()
    if split is None:
        split = devices > 1 and batch % devices == 0
    if split and batch % devices:
        raise ValueError(f"guarantee: batch {batch} does not split over {devices} devices")
    prob = problem(layer, params, platoon, space.replace(cav_command=True), steps)
    generation = _generation(prob, int(batch), H_TOL, devices if split else 1)
    D, t_h = prob.lay.lo.size, objectives(prob)["h_cav"]
    tally, g, t_start, compile_s = _Tally(keep), 0, time.perf_counter(), None
    while tally.done < episodes:
        if g % generations == 0:
            key, k0 = jax.random.split(key)
            mean, sigma = prob.sample(k0, t_h), jnp.full((D,), 0.3)
        key, k = jax.random.split(key)
        t0 = time.perf_counter()
        mean, sigma, stats = generation(mean, sigma, k)
        tally.add(jax.device_get(stats))
        compile_s = time.perf_counter() - t0 if compile_s is None else compile_s
        g += 1
        if report is not None and (g % generations == 0 or tally.done >= episodes):
            report(tally.line(tally.done / (time.perf_counter() - t_start)))
    run = {"steps_per_episode": prob.steps, "batch": batch, "devices": devices if split else 1,
           "generations_per_restart": generations, "lead_accel": prob.space.lead_accel}  # fmt: skip
    return tally.result(run, params, time.perf_counter() - t_start, compile_s)
