"""A controller on a platoon as a search problem, and the searchers (gradient, ES, random),
many searches vmapped into one program."""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxplatoon import env as env_lib
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.falsify.space import (
    Layout,
    SearchSpace,
    Task,
    command_policy,
    decode,
    layout,
    objective,
    project,
    series,
    stack,
    task,
)
from jaxplatoon.rollout import rollout

SEARCHERS = ("gradient", "es", "random")
SOFT_MIN_TEMPERATURE = 0.2  # m: the gradient searcher's soft minimum over steps and vehicles


@dataclass(frozen=True, eq=False)
class Problem:
    """A controller on a platoon, ready to search: ``policy_of(command, args)`` gives the
    policy (``command`` is the CAV's profile or None; ``args`` the controller's
    parameters), ``params`` one scenario's EnvParams. With ``members`` the leaves of
    ``args`` carry a leading axis of that size (e.g. the seeds of a trained controller)
    and every search runs for each member, vmapped."""

    policy_of: Callable
    params: env_lib.EnvParams
    platoon: PlatoonConfig
    space: SearchSpace
    steps: int
    args: object = None
    members: int | None = None

    def member(self, args) -> Problem:
        """The problem of one member with parameters ``args`` (traced under vmap)."""
        return dataclasses.replace(self, args=args, members=None)

    @functools.cached_property
    def lay(self) -> Layout:
        return layout(self.space, self.params, self.platoon)

    @property
    def segment_s(self) -> float:
        return self.lay.segment_steps * float(self.params.dt)

    def setup(self, z, t: Task):
        """``(policy, params, initial state)`` of the point ``z`` under ``t``."""
        p, state, command = decode(self.lay, z, t, self.params, self.platoon)
        return self.policy_of(command, self.args), p, state

    def episode(self, z, t: Task):
        """The trajectory of the point ``z`` under ``t``."""
        policy, p, state = self.setup(z, t)
        return rollout(policy, jax.random.key(0), p, self.steps, state), p

    def value(self, y, t: Task, soft=None):
        """The objective at normalised ``y`` (projected first)."""
        z = self.to_z(y, t)
        traj, p = self.episode(z, t)
        h, s = series(traj, p)
        return objective(h, s, t, soft)

    def to_z(self, y, t: Task):
        lay = self.lay
        return project(lay, lay.lo + (lay.hi - lay.lo) * y, t, self.segment_s)

    def to_y(self, z):
        lay = self.lay
        return (z - lay.lo) / (lay.hi - lay.lo)

    def sample(self, key, t: Task):
        """A uniform point of the box, projected into the task's set (normalised)."""
        return self.to_y(self.to_z(jax.random.uniform(key, (self.lay.lo.size,)), t))


def problem(
    controller,
    params: env_lib.EnvParams,
    platoon: PlatoonConfig = PlatoonConfig(),
    space: SearchSpace = SearchSpace(),
    steps: int | None = None,
    *,
    args=None,
    members: int | None = None,
) -> Problem:
    """A :class:`Problem` of a policy (anything :func:`jaxplatoon.controllers.as_policy`
    takes) on ``params`` (its head noise and initial noise are turned off).

    With ``args`` (a pytree) ``controller(args)`` builds the policy, so that the
    controller's parameters are data rather than constants of the compiled search; with
    ``members`` too, ``args``' leaves carry a leading axis of that many members (e.g.
    ``PolicyParts`` of a trained controller's seeds, with ``lambda parts:
    trained_policy(parts, config)``), searched at once. With ``space.cav_command``
    ``controller`` takes the command profile's policy first: ``controller(base)`` or
    ``controller(base, args)``, e.g. ``lambda base: safe_policy(base)``."""
    from jaxplatoon.controllers import as_policy

    if np.ndim(params.dt) != 0:
        raise ValueError("falsify takes one platoon's EnvParams (no batch axis)")
    if members is not None and args is None:
        raise ValueError("falsify.problem: members needs args with a leading member axis")
    params = env_lib.scenario_params(params, params.disturbance)
    steps = params.episode_steps if steps is None else int(steps)
    if space.cav_command:
        seg = layout(space, params, platoon).segment_steps

        def policy_of(command, a):
            base = command_policy(command, seg)
            return controller(base) if args is None else controller(base, a)
    elif args is not None:

        def policy_of(command, a):
            return as_policy(controller(a))
    else:
        policy = as_policy(controller)

        def policy_of(command, a):
            return policy

    prob = Problem(policy_of, params, platoon, space, steps, args, members)
    prob.lay  # noqa: B018 (lays out and checks the space now, not inside a trace)
    return prob


class Found(NamedTuple):
    """A searcher's result per task: the best point (normalised, projected), its value,
    the share of the searched episodes with a value <= 0 (a collision, or h_c below 0),
    the share of restarts whose best is <= 0 (for random search every sample is one), and
    the best value after each round (rounds,)."""

    y: jax.Array
    value: jax.Array
    episode_share: jax.Array
    restart_share: jax.Array
    curve: jax.Array


def _best(values, ys):
    i = jnp.argmin(values)
    return ys[i], values[i]


def random_search(prob: Problem, key, t: Task, budget: int, batch: int = 256) -> Found:
    """``budget`` uniform samples of the task's set, in rounds of ``batch``."""
    rounds = max(1, budget // batch)
    value = jax.vmap(lambda y: prob.value(y, t))

    def body(carry, k):
        best_y, best_v, hits = carry
        ys = jax.vmap(lambda k: prob.sample(k, t))(jax.random.split(k, batch))
        vs = value(ys)
        y, v = _best(vs, ys)
        better = v < best_v
        carry = (jnp.where(better, y, best_y), jnp.minimum(v, best_v), hits + jnp.sum(vs <= 0))
        return carry, carry[1]

    D = prob.lay.lo.size
    init = (jnp.zeros((D,)), jnp.float32(jnp.inf), jnp.int32(0))
    (y, v, hits), curve = jax.lax.scan(body, init, jax.random.split(key, rounds))
    share = hits / (rounds * batch)
    return Found(y, v, share, share, curve)


def gradient_search(
    prob: Problem, key, t: Task, budget: int, steps: int = 32, lr: float = 0.05
) -> Found:
    """Adam (learning rate ``lr`` in normalised coordinates) on the soft objective from
    ``budget // steps`` uniform starts, ``steps`` steps each, projected after every step;
    the best exact value seen is kept."""
    steps = min(steps, budget)
    restarts = max(1, budget // steps)
    opt = optax.adam(lr)

    def soft_and_exact(y):
        traj, p = prob.episode(prob.to_z(y, t), t)
        h, s = series(traj, p)
        return objective(h, s, t, SOFT_MIN_TEMPERATURE), objective(h, s, t)

    vg = jax.vmap(jax.value_and_grad(soft_and_exact, has_aux=True))
    y0 = jax.vmap(lambda k: prob.sample(k, t))(jax.random.split(key, restarts))

    def body(carry, _):
        y, st, best_y, best_v, hits = carry
        (_, exact), g = vg(y)
        better = exact < best_v
        best_y = jnp.where(better[:, None], y, best_y)
        best_v = jnp.minimum(exact, best_v)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, st = opt.update(g, st)
        y = jax.vmap(lambda y: prob.to_y(prob.to_z(y, t)))(jnp.clip(y + upd, 0.0, 1.0))
        return (y, st, best_y, best_v, hits + jnp.sum(exact <= 0)), jnp.min(best_v)

    init = (y0, opt.init(y0), y0, jnp.full((restarts,), jnp.inf), jnp.int32(0))
    (_, _, best_y, best_v, hits), curve = jax.lax.scan(body, init, None, length=steps)
    y, v = _best(best_v, best_y)
    return Found(y, v, hits / (steps * restarts), jnp.mean(best_v <= 0), curve)


ES_SIGMA_RATE = 0.3  # the ES's rank-mu learning rate of its per-coordinate step sizes


def _es_weights(population: int) -> jax.Array:
    """Recombination weights of the best quarter of ``population``, best first."""
    mu = max(1, population // 4)
    w = jnp.log(mu + 0.5) - jnp.log(jnp.arange(1, mu + 1))
    return w / w.sum()


def _es_sample(prob: Problem, t: Task, mean, sigma, key, population: int, place=None):
    """``population`` points around ``mean`` (normalised), projected into the task's set;
    ``place``, a sharding, splits them over devices."""
    ys = jnp.clip(mean + sigma * jax.random.normal(key, (population, mean.shape[0])), 0.0, 1.0)
    if place is not None:
        ys = jax.lax.with_sharding_constraint(ys, place)
    return jax.vmap(lambda y: prob.to_y(prob.to_z(y, t)))(ys)


def _es_update(mean, sigma, ys, values, w):
    """One ES step: the mean to the weighted recombination of the best, each step size
    towards their spread; returns ``(mean, sigma, index of the best point)``."""
    order = jnp.argsort(values)[: w.shape[0]]
    elite = ys[order]
    var = w @ (elite - mean) ** 2
    sigma = jnp.sqrt((1 - ES_SIGMA_RATE) * sigma**2 + ES_SIGMA_RATE * var)
    return w @ elite, jnp.maximum(sigma, 1e-3), order[0]


def es_search(
    prob: Problem, key, t: Task, budget: int, population: int = 32, restarts: int = 1
) -> Found:
    """A separable evolution strategy: ``restarts`` independent runs of ``population``
    samples per generation, ``budget // (population * restarts)`` generations. Each
    generation keeps the best quarter, moves the mean to their weighted recombination and
    adapts each coordinate's step size to their spread (rank-mu, :data:`ES_SIGMA_RATE`)."""
    gens = max(1, budget // (population * restarts))
    w = _es_weights(population)
    D = prob.lay.lo.size
    value = jax.vmap(lambda y: prob.value(y, t))

    def one(key):
        k0, k = jax.random.split(key)
        mean = prob.sample(k0, t)

        def body(carry, k):
            mean, sigma, best_y, best_v, hits = carry
            ys = _es_sample(prob, t, mean, sigma, k, population)
            vs = value(ys)
            new_mean, sigma, i = _es_update(mean, sigma, ys, vs, w)
            better = vs[i] < best_v
            best_y = jnp.where(better, ys[i], best_y)
            carry = (new_mean, sigma, best_y, jnp.minimum(vs[i], best_v), hits + jnp.sum(vs <= 0))
            return carry, carry[3]

        init = (mean, jnp.full((D,), 0.3), mean, jnp.float32(jnp.inf), jnp.int32(0))
        (_, _, y, v, hits), curve = jax.lax.scan(body, init, jax.random.split(k, gens))
        return y, v, hits, curve

    ys, vs, hits, curves = jax.vmap(one)(jax.random.split(key, restarts))
    y, v = _best(vs, ys)
    share = jnp.sum(hits) / (gens * population * restarts)
    return Found(y, v, share, jnp.mean(vs <= 0), jnp.min(curves, axis=0))


SEARCH = {"gradient": gradient_search, "es": es_search, "random": random_search}


@functools.lru_cache(maxsize=32)
def _compiled(prob: Problem, searcher: str, budget: int):
    fn = SEARCH[searcher]

    def tasks_of(prob, keys, tasks):
        return jax.vmap(lambda k, t: fn(prob, k, t, budget))(keys, tasks)

    if prob.members is None:
        return jax.jit(lambda args, keys, tasks: tasks_of(prob.member(args), keys, tasks))
    return jax.jit(jax.vmap(lambda a, keys, tasks: tasks_of(prob.member(a), keys, tasks)))


def search(prob: Problem, searcher: str, key, tasks: Task, budget: int) -> Found:
    """``searcher`` (a name of :data:`SEARCHERS`) on every task of the batch ``tasks``
    (one vmapped program), ``budget`` episodes per task. With ``prob.members`` every
    field of the result has a leading member axis (each member its own keys)."""
    if searcher not in SEARCH:
        raise ValueError(f"searcher must be one of {SEARCHERS}, got {searcher!r}")
    B = tasks.use_h.shape[-1]
    run = _compiled(prob, searcher, int(budget))
    if prob.members is None:
        return run(prob.args, jax.random.split(key, B), tasks)
    M = prob.members
    keys = jax.vmap(lambda k: jax.random.split(k, B))(jax.random.split(key, M))
    if tasks.use_h.ndim == 1:  # the same tasks for every member
        tasks = jax.tree.map(lambda x: jnp.broadcast_to(x, (M, *x.shape)), tasks)
    return run(prob.args, keys, tasks)


def objectives(prob: Problem) -> dict[str, Task]:
    """The worst-case objectives over the whole space: ``h_cav`` (the CAV's CBF, the hard
    guarantee), ``spacing_<c>`` (the CAV's gap) and ``spacing_<j>`` for each follower j."""
    n, c, lay = prob.params.n, prob.params.cav, prob.lay
    out = {"h_cav": task(lay, n, h=True)}
    for i in range(c, n):
        out[f"spacing_{i}"] = task(lay, n, targets=(i,))
    return out


def _timed(fn):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - t0


def worst_case(prob: Problem, key, budget: int = 2048, searchers=SEARCHERS, report=None):
    """Every searcher on every objective of :func:`objectives`, ``budget`` episodes per
    objective and searcher (one vmapped program per searcher). Returns ``{objective:
    {searcher: {"value", "episode_share", "restart_share", "seconds", "y"}}}`` (seconds
    include compilation on a first call; the same for every objective of a searcher)."""
    if prob.members is not None:
        raise ValueError("worst_case searches one controller; give a problem without members")
    names = list(objectives(prob))
    tasks = stack(list(objectives(prob).values()))
    out = {name: {} for name in names}
    for i, searcher in enumerate(searchers):
        found, seconds = _timed(
            lambda s=searcher, i=i: search(prob, s, jax.random.fold_in(key, i), tasks, budget)
        )
        for j, name in enumerate(names):
            out[name][searcher] = {
                "value": float(found.value[j]),
                "episode_share": float(found.episode_share[j]),
                "restart_share": float(found.restart_share[j]),
                "seconds": seconds,
                "y": np.asarray(found.y[j]),
            }
        if report is not None:
            best = ", ".join(f"{n} {out[n][searcher]['value']:.3g}" for n in names)
            report(
                f"worst case, {searcher}: {budget} episodes per objective, {seconds:.1f} s: {best}"
            )
    return out
