"""The adversary's search space: override profiles, initial perturbations, drivers and
the CAV's command, laid out as one flat vector, and the objectives of an episode."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import env as env_lib
from jaxplatoon.barriers import barrier, barrier_values
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.scenarios import Profile

NORMS = ("linf", "l2")


@dataclass(frozen=True)
class SearchSpace:
    """What the adversary may change (bounds are symmetric boxes around the nominal).

    - ``vehicles``: the overridden vehicles (default: every vehicle but the CAV);
    - ``segment_s``: the profile's segment length (s); ``window_s``: how long the
      overrides last (default: the whole episode), after which HDVs follow their model;
    - ``accel``: bounds of the override accelerations (m/s^2, unclipped by the dynamics);
      ``lead_accel``: other bounds for the car ahead of the CAV (None: ``accel``), e.g.
      ``(-b_lead, a_max)``, the robust barrier's assumption
      (:mod:`jaxplatoon.barriers`);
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
    lead_accel: tuple[float, float] | None = None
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
        for name in ("accel", "lead_accel"):
            bounds = getattr(self, name)
            if name == "lead_accel" and bounds is None:
                continue
            lo, hi = bounds
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"SearchSpace.{name} must be finite bounds lo < hi, got {bounds}")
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
    cavs = params.cavs or (c,)  # several CAVs: every one of them, and every one's leader
    vehicles = (
        tuple(i for i in range(n) if i not in cavs) if space.vehicles is None else space.vehicles
    )
    bad = [i for i in vehicles if not (0 <= i < n) or i in cavs]
    if bad or len(set(vehicles)) != len(vehicles) or not vehicles:
        what = f"the CAV ({c})" if not params.cavs else f"the CAVs {params.cavs}"
        raise ValueError(
            f"SearchSpace.vehicles must be distinct vehicles in 0..{n - 1} other than {what}, "
            f"got {space.vehicles}"
        )
    if space.drivers and platoon.model != "ovm":
        raise ValueError("SearchSpace.drivers searches OVM parameters; the platoon uses IDM")
    seg = max(1, round(space.segment_s / dt))
    window = params.episode_steps * dt if space.window_s is None else space.window_s
    K = max(1, math.ceil(round(window / dt) / seg))
    lead = space.accel if space.lead_accel is None else space.lead_accel
    leaders = {k - 1 for k in cavs}
    bounds = np.asarray([lead if i in leaders else space.accel for i in vehicles], np.float32)
    pieces = [("accel", len(vehicles) * K, *np.repeat(bounds, K, axis=0).T)]
    if space.init_spacing > 0:
        pieces.append(("ds", n - 1, -space.init_spacing, space.init_spacing))
    if space.init_speed > 0:
        pieces.append(("dv", n, -space.init_speed, space.init_speed))
    if space.drivers:
        pieces.append(("drivers", 3 * (n - 1 - len(cavs)), 0.0, 1.0))
    if space.cav_command:  # each CAV's profile in turn
        pieces.append(("command", K * len(cavs), float(params.a_min), float(params.a_max)))
    parts, lo, hi, at = {}, [], [], 0
    for name, size, a, b in pieces:
        parts[name] = (at, at + size)
        lo.append(np.broadcast_to(np.float32(a), (size,)))
        hi.append(np.broadcast_to(np.float32(b), (size,)))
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
    """``(params, initial state, command (K,) or None)`` of the point ``z`` under ``t``
    (several CAVs: the command (K, k))."""
    n, c = params.n, params.cav
    cavs = params.cavs or (c,)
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
        hdv = [i for i in range(1, n) if i not in cavs]
        frac = jnp.where(t.perturb, frac.reshape(3, len(hdv)), nominal)
        hdv = jnp.asarray(hdv)
        r = platoon.heterogeneity
        cf = params.cf
        fields = {}
        for j, name in enumerate(("alpha", "beta", "s_go")):
            lo, hi = getattr(r, name)
            fields[name] = getattr(cf, name).at[hdv].set(lo + (hi - lo) * frac[j])
        p = p.replace(cf=cf.replace(**fields))
    command = _part(lay, z, "command")
    if command is not None and params.cavs:
        command = command.reshape(len(cavs), lay.segments).T
    return p, state, command


def series(traj, params) -> tuple[jax.Array, jax.Array]:
    """Per step after the first, up to the first collision: ``h_c`` (T,) (with several CAVs
    the smallest of theirs) and every spacing (T, n) (entry 0 unused), +inf after the
    state where some spacing first reached 0.

    The episode ends at a collision, as in :func:`jaxplatoon.env.step`: what the
    simulator does after it (vehicles passing through each other) is no disturbance's
    worst case, so the objectives ignore it."""
    s, v = traj.s[1:], traj.v[1:]
    hit = jnp.any(s[:, 1:] <= 0.0, axis=-1)
    after = jnp.cumsum(hit) - hit > 0  # a collision at an earlier step
    if params.cavs:  # the smallest of every CAV's barrier
        h_c = jnp.min(jax.vmap(lambda s, v: barrier_values(s, v, params)[0])(s, v), axis=-1)
    else:
        h_c = jax.vmap(barrier(params).h_cav, in_axes=(0, 0, None))(s, v, params)
    h = jnp.where(after, jnp.inf, h_c)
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
