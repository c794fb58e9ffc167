"""Falsification: the worst case a controller meets, searched through the simulator.

The paper's safety evidence is two scenario families on a grid. Here an adversary searches
the disturbances themselves, through the differentiable simulator and safety layer, with
many searches vmapped into one program:

- **Search space** (:class:`SearchSpace`): piecewise-constant acceleration overrides of
  the HDVs and the head (a :class:`~jaxplatoon.scenarios.Profile`, default [-6, 6] m/s^2
  in 1-s segments over the whole episode), perturbations of the initial spacings and
  speeds, and the HDVs' OVM parameters within the heterogeneous ranges of the
  :class:`~jaxplatoon.config.PlatoonConfig`. Optionally the CAV's own command ``u_rl``
  (:func:`guarantee`'s adversary, the command the safety layer then filters).
- **Objectives** (minimised): the CAV's ``h_c = s_c - tau v_c`` (the hard guarantee), the
  CAV's spacing and each follower's spacing, each its minimum over the episode up to its
  first collision (:func:`series`).
- **Minimum-norm collisions** (:func:`min_norm`): per disturbed vehicle, the smallest
  override profile found (L-infinity norm in m/s^2, L2 norm ``sqrt(sum_k a_k^2 segment_s)``
  in m/s^1.5) that makes a spacing of the CAV or a follower reach 0, everything else
  nominal. Found by searching balls of a grid of radii at once and refining the grid
  between the largest clean and the smallest colliding radius. What is found is an upper
  bound on the true minimum: a falsifier finds counterexamples, it proves nothing.
- **Searchers** (:data:`SEARCHERS`), compared on the same number of simulated episodes:
  ``gradient`` (Adam through the rollout on a soft minimum, restarts vmapped, projected
  onto the bounds), ``es`` (a separable evolution strategy: weighted recombination of the
  best quarter and rank-mu adaptation of per-coordinate step sizes, as sep-CMA-ES without
  evolution paths) and ``random`` (uniform samples, the baseline). evosax's CMA-ES was not
  used: it eigendecomposes its covariance (a LAPACK call inside the jitted program, which
  the project keeps out, :mod:`tests.test_no_lapack`) and would add a dependency.
- **The guarantee at scale** (:func:`guarantee`): the safety layer, the CAV commanded by an
  adversarial profile too, against episodes an evolution strategy proposes; it counts
  every feasible step that leaves the CAV's safe set, and reports the infeasible ones.

Every search runs in normalised coordinates ``y in [0, 1]^D`` of the space's box.
"""

from __future__ import annotations

import dataclasses
import functools
import math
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
from jaxplatoon.rollout import H_TOL, rollout
from jaxplatoon.scenarios import Profile

SEARCHERS = ("gradient", "es", "random")
NORMS = ("linf", "l2")
SOFT_MIN_TEMPERATURE = 0.2  # m: the gradient searcher's soft minimum over steps and vehicles


@dataclass(frozen=True)
class SearchSpace:
    """What the adversary may change (bounds are symmetric boxes around the nominal).

    - ``vehicles``: the overridden vehicles (default: every vehicle but the CAV);
    - ``segment_s``: the profile's segment length (s); ``window_s``: how long the
      overrides last (default: the whole episode), after which HDVs follow their model;
    - ``accel``: bounds of the override accelerations (m/s^2, unclipped by the dynamics);
    - ``init_spacing`` (m), ``init_speed`` (m/s): bounds of the initial perturbations of
      every spacing and speed (0: the equilibrium);
    - ``drivers``: the HDVs' OVM alpha, beta and s_go within the platoon config's
      heterogeneous ranges (OVM only);
    - ``cav_command``: the CAV's command ``u_rl`` as a profile in [a_min, a_max] too.
    """

    vehicles: tuple[int, ...] | None = None
    segment_s: float = 1.0
    window_s: float | None = None
    accel: tuple[float, float] = (-6.0, 6.0)
    init_spacing: float = 2.0
    init_speed: float = 2.0
    drivers: bool = True
    cav_command: bool = False

    def __post_init__(self):
        if not self.segment_s > 0:
            raise ValueError(f"SearchSpace.segment_s must be > 0, got {self.segment_s}")
        if self.window_s is not None and not self.window_s >= self.segment_s:
            raise ValueError(
                f"SearchSpace.window_s must be >= segment_s = {self.segment_s}, got {self.window_s}"
            )
        lo, hi = self.accel
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"SearchSpace.accel must be finite bounds lo < hi, got {self.accel}")
        for name in ("init_spacing", "init_speed"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x >= 0):
                raise ValueError(f"SearchSpace.{name} must be finite and >= 0, got {x}")

    def replace(self, **changes) -> SearchSpace:
        return dataclasses.replace(self, **changes)


class Layout(NamedTuple):
    """A :class:`SearchSpace` laid out for one platoon: the flat vector's box and parts."""

    vehicles: tuple[int, ...]
    segments: int  # K
    segment_steps: int
    lo: np.ndarray  # (D,)
    hi: np.ndarray
    parts: dict  # name -> (start, stop)


def layout(space: SearchSpace, params: env_lib.EnvParams, platoon: PlatoonConfig) -> Layout:
    """The flat search vector of ``space`` for one platoon: ``accel`` (vehicles x K), then
    ``ds`` (n - 1), ``dv`` (n), ``drivers`` (3 x HDVs, in [0, 1] of their ranges) and
    ``command`` (K) where the space has them."""
    n, c, dt = params.n, params.cav, float(params.dt)
    vehicles = tuple(i for i in range(n) if i != c) if space.vehicles is None else space.vehicles
    bad = [i for i in vehicles if not (0 <= i < n) or i == c]
    if bad or len(set(vehicles)) != len(vehicles) or not vehicles:
        raise ValueError(
            f"SearchSpace.vehicles must be distinct vehicles in 0..{n - 1} other than the CAV "
            f"({c}), got {space.vehicles}"
        )
    if space.drivers and platoon.model != "ovm":
        raise ValueError("SearchSpace.drivers searches OVM parameters; the platoon uses IDM")
    seg = max(1, round(space.segment_s / dt))
    window = params.episode_steps * dt if space.window_s is None else space.window_s
    K = max(1, math.ceil(round(window / dt) / seg))
    pieces = [("accel", len(vehicles) * K, *space.accel)]
    if space.init_spacing > 0:
        pieces.append(("ds", n - 1, -space.init_spacing, space.init_spacing))
    if space.init_speed > 0:
        pieces.append(("dv", n, -space.init_speed, space.init_speed))
    if space.drivers:
        pieces.append(("drivers", 3 * (n - 2), 0.0, 1.0))
    if space.cav_command:
        pieces.append(("command", K, float(params.a_min), float(params.a_max)))
    parts, lo, hi, at = {}, [], [], 0
    for name, size, a, b in pieces:
        parts[name] = (at, at + size)
        lo.append(np.full(size, a, np.float32))
        hi.append(np.full(size, b, np.float32))
        at += size
    return Layout(vehicles, K, seg, np.concatenate(lo), np.concatenate(hi), parts)


class Task(NamedTuple):
    """One search, as arrays (a batch of tasks is vmapped): the objective, the part of the
    space in use and the ball it is confined to."""

    use_h: jax.Array  # bool: minimise h_c (else the spacings of ``targets``)
    targets: jax.Array  # (n,) bool: the spacings minimised
    vehicles: jax.Array  # (V,) bool: which of the layout's vehicles are overridden
    perturb: jax.Array  # bool: initial perturbations and drivers in use (else nominal)
    norm: jax.Array  # int32: 0 L-infinity, 1 L2 (of the overrides)
    radius: jax.Array  # the ball's radius (inf: the box only)


def task(
    lay: Layout,
    n: int,
    *,
    h=False,
    targets=(),
    vehicles=None,
    perturb=True,
    norm="linf",
    radius=np.inf,
) -> Task:
    vs = lay.vehicles if vehicles is None else vehicles
    return Task(
        use_h=jnp.bool_(h),
        targets=jnp.asarray(np.isin(np.arange(n), targets)),
        vehicles=jnp.asarray(np.isin(lay.vehicles, vs)),
        perturb=jnp.bool_(perturb),
        norm=jnp.int32(NORMS.index(norm)),
        radius=jnp.float32(radius),
    )


def stack(tasks) -> Task:
    return jax.tree.map(lambda *x: jnp.stack(x), *tasks)


def _part(lay: Layout, z, name):
    if name not in lay.parts:
        return None
    a, b = lay.parts[name]
    return z[a:b]


def overrides(lay: Layout, z, t: Task) -> jax.Array:
    """The override accelerations of ``z`` (V, K), zero for the vehicles not in use."""
    acc = _part(lay, z, "accel").reshape(len(lay.vehicles), lay.segments)
    return jnp.where(t.vehicles[:, None], acc, 0.0)


def norms_of(lay: Layout, z, t: Task, segment_s) -> tuple[jax.Array, jax.Array]:
    """``(L-infinity, L2)`` norms of the overrides in use: max |a| (m/s^2) and
    ``sqrt(sum a^2 segment_s)`` (m/s^1.5)."""
    acc = overrides(lay, z, t)
    return jnp.max(jnp.abs(acc)), jnp.sqrt(jnp.sum(acc**2) * segment_s)


def project(lay: Layout, z, t: Task, segment_s):
    """``z`` clipped to the box, its overrides into the task's ball, the initial
    perturbations zero where the task leaves them out (its drivers are then nominal:
    :func:`decode` ignores them)."""
    z = jnp.clip(z, lay.lo, lay.hi)
    acc = overrides(lay, z, t)
    acc = jnp.where(t.norm == 0, jnp.clip(acc, -t.radius, t.radius), acc)
    l2 = jnp.sqrt(jnp.maximum(jnp.sum(acc**2) * segment_s, 1e-12))
    shrink = (t.norm == 1) & (l2 > t.radius)
    # the untaken branch stays finite (an infinite radius would make its gradient NaN)
    scale = jnp.where(shrink, jnp.where(shrink, t.radius, 1.0) / l2, 1.0)
    a, b = lay.parts["accel"]
    z = z.at[a:b].set((acc * scale).ravel())
    for name in ("ds", "dv"):
        if name in lay.parts:
            a, b = lay.parts[name]
            z = z.at[a:b].set(jnp.where(t.perturb, z[a:b], 0.0))
    return z


def _nominal_fraction(platoon):
    """Where each nominal OVM parameter lies in its heterogeneous range, (3,)."""
    o, r = platoon.ovm, platoon.heterogeneity
    out = []
    for name in ("alpha", "beta", "s_go"):
        lo, hi = getattr(r, name)
        out.append(0.5 if hi == lo else (getattr(o, name) - lo) / (hi - lo))
    return np.asarray(out, np.float32)


def decode(lay: Layout, z, t: Task, params: env_lib.EnvParams, platoon: PlatoonConfig):
    """``(params, initial state, command (K,) or None)`` of the point ``z`` under ``t``."""
    n, c = params.n, params.cav
    values = jnp.zeros((n, lay.segments), jnp.float32)
    values = values.at[jnp.asarray(lay.vehicles)].set(overrides(lay, z, t))
    on = jnp.zeros((n,), bool).at[jnp.asarray(lay.vehicles)].set(t.vehicles)
    p = params.replace(disturbance=Profile(on, values, lay.segment_steps))
    state = env_lib.equilibrium(params)
    ds, dv = _part(lay, z, "ds"), _part(lay, z, "dv")
    if ds is not None:
        state = state.replace(s=state.s.at[1:].add(jnp.where(t.perturb, ds, 0.0)))
    if dv is not None:
        state = state.replace(v=jnp.maximum(state.v + jnp.where(t.perturb, dv, 0.0), 0.0))
    frac = _part(lay, z, "drivers")
    if frac is not None:
        nominal = jnp.asarray(_nominal_fraction(platoon))[:, None]
        frac = jnp.where(t.perturb, frac.reshape(3, n - 2), nominal)
        hdv = jnp.asarray([i for i in range(1, n) if i != c])
        r = platoon.heterogeneity
        cf = params.cf
        fields = {}
        for j, name in enumerate(("alpha", "beta", "s_go")):
            lo, hi = getattr(r, name)
            fields[name] = getattr(cf, name).at[hdv].set(lo + (hi - lo) * frac[j])
        p = p.replace(cf=cf.replace(**fields))
    command = _part(lay, z, "command")
    return p, state, command


def series(traj, params) -> tuple[jax.Array, jax.Array]:
    """Per step after the first, up to the first collision: ``h_c`` (T,) and every spacing
    (T, n) (entry 0 unused), +inf after the state where some spacing first reached 0.

    The episode ends at a collision, as in :func:`jaxplatoon.env.step`: what the
    simulator does after it (vehicles passing through each other) is no disturbance's
    worst case, so the objectives ignore it."""
    s, v = traj.s[1:], traj.v[1:]
    hit = jnp.any(s[:, 1:] <= 0.0, axis=-1)
    after = jnp.cumsum(hit) - hit > 0  # a collision at an earlier step
    h = jnp.where(after, jnp.inf, s[:, params.cav] - params.tau * v[:, params.cav])
    return h, jnp.where(after[:, None], jnp.inf, s)


def objective(h, s, t: Task, soft: float | None = None):
    """The task's objective: min over steps of h_c, or of the target spacings (of
    :func:`series`: up to the first collision); with ``soft`` a smooth minimum of
    temperature ``soft`` (m) for gradients."""
    x = jnp.where(t.use_h, h[:, None], jnp.where(t.targets, s, jnp.inf))
    if soft is None:
        return jnp.min(x)
    big = jnp.where(jnp.isinf(x), 1e4, x)
    return -soft * jax.nn.logsumexp(-big / soft)


def command_policy(command, segment_steps: int):
    """The CAV commanded by a piecewise-constant profile (K,), then 0 after the window."""

    def policy(key, obs, state, params):
        del key, obs, params
        k = state.t // segment_steps
        u = jnp.where(k < command.shape[0], command[jnp.minimum(k, command.shape[0] - 1)], 0.0)
        return u, {}

    return policy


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


# ---- the worst case and the minimum-norm collisions -------------------------------------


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


class Collision(NamedTuple):
    """The smallest colliding disturbance found for one vehicle and norm (None: none in the
    bounds)."""

    norm: float
    radius: float  # of the ball it was found in
    y: np.ndarray


def min_norm(
    prob: Problem,
    key,
    *,
    vehicles=None,
    norms=NORMS,
    radii: int = 12,
    rounds: int = 2,
    budget: int = 256,
    searcher: str = "gradient",
    targets=None,
    report=None,
):
    """Per disturbed vehicle and norm, the smallest override profile found that makes one
    of ``targets``' spacings (default: the CAV's and its followers') reach 0, with nominal
    drivers and initial state: ``{vehicle: {norm: Collision or None}}``, a list of them
    (one per member) where ``prob.members`` is set.

    Round one searches balls of ``radii`` radii up to the bounds' largest (L-infinity: the
    larger |accel| bound; L2: that over the whole window). Each further round searches
    ``radii`` radii between the largest clean radius and the smallest colliding one, or,
    where nothing collided yet, round one's radii again from new starts. Every ball gets
    ``budget`` episodes of ``searcher``; all balls of a round (of every member) are one
    program.
    """
    lay, n, c = prob.lay, prob.params.n, prob.params.cav
    M = 1 if prob.members is None else prob.members
    vehicles = lay.vehicles if vehicles is None else tuple(vehicles)
    targets = tuple(range(c, n)) if targets is None else tuple(targets)
    a_max = max(abs(x) for x in prob.space.accel)
    top = {"linf": a_max, "l2": a_max * math.sqrt(lay.segments * prob.segment_s)}
    pairs = [(v, nm) for v in vehicles for nm in norms]
    lo = [{p: 0.0 for p in pairs} for _ in range(M)]
    hi = [{p: top[p[1]] for p in pairs} for _ in range(M)]
    best: list[dict] = [{p: None for p in pairs} for _ in range(M)]
    norm_of = jax.jit(jax.vmap(lambda y, t: norms_of(lay, prob.to_z(y, t), t, prob.segment_s)))
    for r in range(rounds):
        grids = [
            [(p, np.linspace(lo[m][p], hi[m][p], radii + 1)[1:]) for p in pairs] for m in range(M)
        ]
        batches = [[(p, float(rad)) for p, g in grid for rad in g] for grid in grids]
        tasks = [
            stack(
                [
                    task(lay, n, targets=targets, vehicles=(p[0],), perturb=False, norm=p[1],
                         radius=rad)
                    for p, rad in batch
                ]
            )
            for batch in batches
        ]  # fmt: skip
        tasks = tasks[0] if prob.members is None else stack(tasks)
        found, seconds = _timed(
            lambda r=r, tasks=tasks: search(
                prob, searcher, jax.random.fold_in(key, r), tasks, budget
            )
        )
        if prob.members is None:
            found, tasks = jax.tree.map(lambda x: x[None], (found, tasks))
        value = np.asarray(found.value)
        for m in range(M):
            task_m = jax.tree.map(lambda x, m=m: x[m], tasks)
            linf, l2 = map(np.asarray, norm_of(found.y[m], task_m))
            for i, (p, rad) in enumerate(batches[m]):
                b = best[m][p]
                if value[m, i] > 0:
                    if b is None or rad < b.radius:
                        lo[m][p] = max(lo[m][p], rad)
                    continue
                size = float(linf[i] if p[1] == "linf" else l2[i])
                if b is None or size < b.norm:
                    best[m][p] = Collision(size, rad, np.asarray(found.y[m, i]))
            for p in pairs:
                if best[m][p] is not None:
                    hi[m][p] = best[m][p].radius
                    lo[m][p] = min(lo[m][p], hi[m][p])
                else:
                    lo[m][p], hi[m][p] = 0.0, top[p[1]]
        if report is not None:
            hits = sum(b[p] is not None for b in best for p in pairs)
            report(
                f"minimum-norm collisions, round {r + 1}: {M} x {len(batches[0])} balls x "
                f"{budget} episodes ({searcher}), {seconds:.1f} s; {hits}/{M * len(pairs)} "
                "(member, vehicle, norm) cases collide"
            )
    out = [{v: {nm: b[(v, nm)] for nm in norms} for v in vehicles} for b in best]
    return out[0] if prob.members is None else out


# ---- the guarantee at scale -------------------------------------------------------------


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


# ---- one controller's report ------------------------------------------------------------

MIN_NORM_WINDOW_S = 8.0  # s: the safety-region grid's longest window (analysis.REGION_DURATIONS)


def vehicle_name(i: int) -> str:
    return "head" if i == 0 else f"HDV {i}"


def describe_point(prob: Problem, y, t: Task) -> dict:
    """A point as plain numbers: the override profiles by vehicle, the initial
    perturbations, the drivers and the CAV's command where the space has them."""
    lay = prob.lay
    z = np.asarray(prob.to_z(jnp.asarray(y), t))
    acc = np.asarray(overrides(lay, jnp.asarray(z), t))
    on = np.asarray(t.vehicles)
    out = {
        "segment_s": prob.segment_s,
        "overrides": {
            vehicle_name(v): np.round(acc[i], 4).tolist()
            for i, v in enumerate(lay.vehicles)
            if on[i]
        },
    }
    linf, l2 = norms_of(lay, jnp.asarray(z), t, prob.segment_s)
    out["linf"], out["l2"] = float(linf), float(l2)
    for name in ("ds", "dv", "command"):
        part = _part(lay, z, name)
        if part is not None and (name == "command" or bool(t.perturb)):
            out[name] = np.round(part, 4).tolist()
    if "drivers" in lay.parts and bool(t.perturb):
        p, _, _ = decode(lay, jnp.asarray(z), t, prob.params, prob.platoon)
        out["drivers"] = {
            f: np.round(np.asarray(getattr(p.cf, f)), 4).tolist() for f in ("alpha", "beta", "s_go")
        }
    return out


@functools.lru_cache(maxsize=8)
def _jitted_case_study(prob: Problem):
    from jaxplatoon.analysis import case_study

    def run(z, t):
        policy, p, state = prob.setup(z, t)
        return case_study(policy, p, jax.random.key(0), prob.steps, state)

    return jax.jit(run)


def trace(prob: Problem, y, t: Task) -> dict:
    """The rollout of a point as the time series the trace figure draws
    (:func:`jaxplatoon.analysis.case_study`, from the point's initial state)."""
    z = prob.to_z(jnp.asarray(y), t)
    return jax.tree.map(np.asarray, _jitted_case_study(prob)(z, t))


def _first_collision(tr: dict, targets) -> tuple[int | None, int]:
    """The vehicle among ``targets`` whose spacing reaches 0 first, and the step."""
    s = tr["s"][1:]
    steps = [(int(np.argmax(s[:, i] <= 0)), i) for i in targets if (s[:, i] <= 0).any()]
    if not steps:
        return None, -1
    step, i = min(steps)
    return i, step


def trace_figure(tr: dict, path, title: str) -> None:
    """Spacing, speed, acceleration and the CBFs of one rollout, vehicle by vehicle."""
    from jaxplatoon.figures import pyplot, save_figure

    plt = pyplot()
    c, t = tr["cav"], tr["t"]
    n = tr["s"].shape[1]
    fig, axes = plt.subplots(4, 1, figsize=(7, 9), sharex=True)
    names = ["head"] + [("CAV" if i == c else f"HDV {i}") for i in range(1, n)]
    for i in range(1, n):
        axes[0].plot(t, tr["s"][:, i], lw=1.2 if i == c else 0.9, label=names[i])
    axes[0].axhline(0.0, color="k", lw=0.6)
    axes[0].set_ylabel("spacing (m)")
    for i in range(n):
        axes[1].plot(t, tr["v"][:, i], lw=1.2 if i == c else 0.9, label=names[i])
    axes[1].set_ylabel("speed (m/s)")
    for i in range(n):
        axes[2].plot(t[1:], tr["a"][:, i], lw=1.2 if i == c else 0.9, label=names[i])
    axes[2].plot(t[1:], tr["u_rl"], "k:", lw=0.8, label="CAV u_rl")
    axes[2].set_ylabel("acceleration (m/s^2)")
    axes[3].plot(t, tr["h_cav"], lw=1.2, label="h_c (CAV)")
    for j in range(tr["h_followers"].shape[1]):
        axes[3].plot(t, tr["h_followers"][:, j], lw=0.9, label=f"h_{c + 1 + j}")
    axes[3].axhline(0.0, color="k", lw=0.6)
    axes[3].set_ylabel("CBF h (m)")
    axes[3].set_xlabel("time (s)")
    if tr["collision_step"] >= 0:
        for ax in axes:
            ax.axvline(t[tr["collision_step"] + 1], color="r", lw=0.8, ls="--")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3, loc="best")
    axes[0].set_title(title)
    save_figure(fig, path)
    plt.close(fig)


def falsify(
    prob: Problem,
    key,
    *,
    budget: int = 2048,
    searchers=SEARCHERS,
    min_norm_budget: int = 256,
    min_norm_radii: int = 12,
    min_norm_rounds: int = 3,
    min_norm_window_s: float | None = MIN_NORM_WINDOW_S,
    report=None,
) -> tuple[dict, dict]:
    """The worst case per objective by every searcher (:func:`worst_case`) and the
    minimum-norm collisions per disturbed vehicle (:func:`min_norm`, overrides lasting
    ``min_norm_window_s``, nominal drivers and initial state). Returns ``(result, traces)``:
    the JSON-ready report and the trace of the worst ``h_c`` case."""
    t0 = time.perf_counter()
    k_worst, k_norm = jax.random.split(key)
    worst = worst_case(prob, k_worst, budget, searchers, report)
    tasks = objectives(prob)
    result = {
        "steps": prob.steps,
        "space": dataclasses.asdict(prob.space),
        "budget_per_objective": budget,
        "worst_case": {},
    }
    traces = {}
    for name, by in worst.items():
        best = min(by, key=lambda s: by[s]["value"])
        result["worst_case"][name] = {
            "by_searcher": {s: {k: r[k] for k in r if k != "y"} for s, r in by.items()},
            "best_searcher": best,
            "value": by[best]["value"],
            "disturbance": describe_point(prob, by[best]["y"], tasks[name]),
        }
        if name == "h_cav":
            traces[name] = trace(prob, by[best]["y"], tasks[name])
    norm_prob = dataclasses.replace(prob, space=prob.space.replace(window_s=min_norm_window_s))
    found = min_norm(
        norm_prob,
        k_norm,
        radii=min_norm_radii,
        rounds=min_norm_rounds,
        budget=min_norm_budget,
        report=report,
    )
    n, c = prob.params.n, prob.params.cav
    targets = tuple(range(c, n))
    result["min_norm"] = {
        "window_s": norm_prob.lay.segments * norm_prob.segment_s,
        "budget_per_ball": min_norm_budget,
        "targets": [vehicle_name(i) if i != c else "CAV" for i in targets],
        "by_vehicle": {},
    }
    for v, by in found.items():
        row = {}
        for nm, col in by.items():
            if col is None:
                row[nm] = None
                continue
            t = task(norm_prob.lay, n, targets=targets, vehicles=(v,), perturb=False, norm=nm)
            tr = trace(norm_prob, col.y, t)
            who, step = _first_collision(tr, targets)
            row[nm] = {
                "norm": col.norm,
                "radius": col.radius,
                "collided": None if who is None else ("CAV" if who == c else vehicle_name(who)),
                "step": step,
                "disturbance": describe_point(norm_prob, col.y, t),
            }
        result["min_norm"]["by_vehicle"][vehicle_name(v)] = row
    result["seconds"] = time.perf_counter() - t0
    return result, traces


def markdown(result: dict, title: str) -> str:
    """``falsify.md``: the worst case per objective and searcher, and the minimum-norm
    collisions."""
    from jaxplatoon.io import markdown_table

    searchers = list(next(iter(result["worst_case"].values()))["by_searcher"])
    rows = []
    for name, r in result["worst_case"].items():
        cells = [name]
        for s in searchers:
            b = r["by_searcher"][s]
            cells.append(f"{b['value']:.4g} ({100 * b['restart_share']:.0f} %)")
        cells.append(r["best_searcher"])
        rows.append(cells)
    mn = result["min_norm"]
    norm_rows = []
    for v, by in mn["by_vehicle"].items():
        cells = [v]
        for nm in NORMS:
            col = by.get(nm)
            cells.append(
                "none within the bounds"
                if col is None
                else f"{col['norm']:.3g} ({col['collided']}, step {col['step']})"
            )
        norm_rows.append(cells)
    space = result["space"]
    lines = [
        f"# Falsification: {title}",
        "",
        f"{result['steps']}-step episodes. Search space: overrides of "
        f"{'every vehicle but the CAV' if space['vehicles'] is None else space['vehicles']} "
        f"in [{space['accel'][0]:g}, {space['accel'][1]:g}] m/s^2, {space['segment_s']:g}-s "
        f"segments; initial perturbations up to {space['init_spacing']:g} m and "
        f"{space['init_speed']:g} m/s; drivers {'searched' if space['drivers'] else 'nominal'}.",
        f"Each searcher had {result['budget_per_objective']} episodes per objective "
        f"({result['seconds']:.0f} s in all, compilation included).",
        "",
        "## Worst case per objective (minimum over the episode, m)",
        "",
        "Each cell: the lowest value found (the share of restarts that reached <= 0). The "
        "episode ends at its first collision, so a spacing below 0 is how deep that "
        "collision goes in one step (dt times the closing speed).",
        "",
        markdown_table(["objective", *searchers, "best"], rows),
        "",
        "## Minimum-norm collisions",
        "",
        f"The smallest override of one vehicle found that makes a spacing of "
        f"{', '.join(mn['targets'])} reach 0; overrides last {mn['window_s']:g} s, then the "
        f"driver follows its model; nominal drivers and initial state. L-infinity in m/s^2, "
        f"L2 = sqrt(sum a^2 dt) in m/s^1.5. An upper bound on the true minimum "
        f"({mn['budget_per_ball']} gradient episodes per ball).",
        "",
        markdown_table(["disturbed vehicle", "L-infinity", "L2"], norm_rows),
        "",
    ]
    return "\n".join(lines)


def write(result: dict, traces: dict, out, title: str) -> None:
    """``falsify.json``, ``falsify.md`` and ``falsify_worst_case.png`` into ``out``."""
    import json
    from pathlib import Path

    from jaxplatoon.io import atomic_write_text

    out = Path(out)
    atomic_write_text(out / "falsify.json", json.dumps(result, indent=2))
    atomic_write_text(out / "falsify.md", markdown(result, title))
    if "h_cav" in traces:
        v = result["worst_case"]["h_cav"]["value"]
        trace_figure(
            traces["h_cav"], out / "falsify_worst_case.png", f"{title}: worst h_c {v:.3g} m"
        )
