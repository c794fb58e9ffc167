"""One controller driven through a scenario in SUMO and in our simulator, step by step.

Both worlds run the same Python loop with the same jitted controller: at each step the
controller reads the state (SUMO's, or ours), its safety layer uses the HDV estimate of
its identification state, and the identification goes on online from the transition the
world produced (the SI of a ``safe_rl_si`` run meets SUMO's drivers, which it was never
trained on). Our world is :func:`jaxplatoon.env.transition`; it runs first, and SUMO's
head replays its head's speeds and its scenario overrides (an HDV told what to do).

An episode ends at its first collision (SUMO's own report there, a gap at or below 0
here), as :func:`jaxplatoon.env.step` ends one. The trajectory is a
:class:`jaxplatoon.rollout.Trajectory`, scored by :func:`jaxplatoon.rollout.metrics`
(collisions by responsibility, minimum gaps, h_c, the layer's activity, string
stability), plus the identification's one-step prediction error.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import env, scenarios, si, subplatoons
from jaxplatoon.controllers import BUILTIN
from jaxplatoon.rollout import Trajectory, metrics
from jaxplatoon.sumo.world import SumoWorld

# The scenarios by name: the training scenario (the head's random walk) and the case studies.
ALIASES = {"S1": "S1_hdv1_brakes", "S2": "S2_hdv3_surges"}


def scenario_names() -> tuple[str, ...]:
    return ("training", *scenarios.case_studies(), *ALIASES)


def scenario_params(platoon, name: str) -> env.EnvParams:
    """The :class:`~jaxplatoon.env.EnvParams` of scenario ``name`` (:func:`scenario_names`)."""
    cases = scenarios.case_studies()
    key = ALIASES.get(name, name)
    params = env.make_params(platoon.replace(heterogeneous=False))
    if key == "training":
        return params
    if key not in cases:
        raise ValueError(f"unknown scenario {name!r}; one of {', '.join(scenario_names())}")
    return env.scenario_params(params, cases[key])


class Agent(NamedTuple):
    """The CAV's controller as the loop runs it: ``act(si, state, params) -> (u, extras)``,
    ``observe(si, s, v, v_next, t, params) -> (si, squared errors (n_pos,))`` (of the
    prediction at :func:`jaxplatoon.si.positions` before it learns), its initial ``si``,
    and ``drives``: False for the car-following CAV, which each world drives by its own
    driver model (ours, or SUMO's)."""

    act: object
    observe: object
    si: object
    drives: bool


def builtin_agent(name: str) -> Agent:
    """A built-in controller (:data:`jaxplatoon.controllers.BUILTIN`): nothing to identify."""
    if name not in BUILTIN:
        raise ValueError(f"unknown controller {name!r}; built-in: {sorted(BUILTIN)}")
    policy = BUILTIN[name]

    def act(si_state, state, params):
        return policy(None, env.observation(state, params), state, params)

    def observe(si_state, s, v, v_next, t, params):
        return si_state, jnp.zeros((len(_positions(params)),))

    return Agent(jax.jit(act), jax.jit(observe), None, name != "car_following")


def trained_agent(config, parts) -> Agent:
    """A trained run's controller (:func:`jaxplatoon.ppo.identifying_policy`; several CAVs:
    :func:`jaxplatoon.multi.evaluate.identifying_policy`) with its identification state of
    platoon 0, identifying online."""
    if config.platoon.cavs:
        from jaxplatoon.multi.evaluate import identifying_policy
    else:
        from jaxplatoon.ppo.policy import identifying_policy

    policy = identifying_policy(parts, config)
    est = policy.estimator
    state0 = parts.si_state
    if est.platoon_axis is not None and state0 is not None:
        state0 = jax.tree.map(lambda x: x[:1], state0)  # platoon 0's models, a batch of 1

    def one(si_state):
        return si_state if est.platoon_axis is None else jax.tree.map(lambda x: x[0], si_state)

    def act(si_state, state, params):
        return policy(one(si_state), None, env.observation(state, params), state, params)

    def observe(si_state, s, v, v_next, t, params):  # step t's key: its replay samples
        x, y = si.transitions(s, v, v_next, params)
        st = env.EnvState(s=s, v=v, t=jnp.int32(0))
        pred = est.predict(one(si_state), st, params)[jnp.array(_positions(params))]
        key = jax.random.fold_in(jax.random.key(0), t)
        new, _ = est.observe(key, si_state, x[None], y[None], jnp.ones((1,), bool))
        return new, (pred - y) ** 2

    return Agent(jax.jit(act), jax.jit(observe), state0, True)


def _positions(params) -> tuple[int, ...]:
    """The drivers the layer reads (:func:`jaxplatoon.si.positions`), of every CAV."""
    return si.positions(params.n, params.cavs or params.cav)


@jax.jit
def _ours(state, u, key, params):
    nxt, a = env.transition(state, u, env.head_acceleration(key, params), params)
    return nxt, a


@jax.jit
def _override(t, v_head, params):
    d = params.disturbance
    return scenarios.override(d, t, v_head, params.v_star, params.dt, params.n)


def _loop(agent: Agent, params, s0, v0, steps: int, world_step):
    """The episode: ``world_step(t, state, u, v) -> (s, v, collided)`` moves the world."""
    si_state, s, v = agent.si, np.asarray(s0, np.float32), np.asarray(v0, np.float32)
    S, V, extras, errors = [s], [v], [], []
    for t in range(steps):
        state = env.EnvState(s=jnp.asarray(s), v=jnp.asarray(v), t=jnp.int32(t))
        u, ex = agent.act(si_state, state, params)
        s_next, v_next, collided = world_step(t, state, np.asarray(u, np.float32), v)
        v_next = jnp.asarray(v_next)
        si_state, err = agent.observe(si_state, state.s, state.v, v_next, state.t, params)
        S.append(np.asarray(s_next, np.float32))
        V.append(np.asarray(v_next, np.float32))
        extras.append(jax.tree.map(np.asarray, ex))
        errors.append(np.asarray(err))
        s, v = S[-1], V[-1]
        if collided:
            break
    stacked = jax.tree.map(lambda *x: np.stack(x), *extras) if extras else {}
    return np.stack(S), np.stack(V), stacked, np.asarray(errors)


def run_ours(agent: Agent, params, steps: int, key):
    """Our simulator's episode: ``(s, v, extras, si_errors, v_head, overrides)``, the last two
    what SUMO replays (the head's speeds (T+1,), the overrides' masks and values (T, n))."""
    keys = jax.random.split(key, steps)
    masks, values = [], []

    def step(t, state, u, v):
        mask, value = _override(jnp.int32(t), state.v[0], params)
        masks.append(np.asarray(mask))
        values.append(np.asarray(value))
        nxt, _ = _ours(state, jnp.asarray(u, jnp.float32), keys[t], params)
        return np.asarray(nxt.s), np.asarray(nxt.v), bool(np.any(np.asarray(nxt.s)[1:] <= 0))

    s0, v0 = env.equilibrium(params).s, env.equilibrium(params).v
    S, V, extras, err = _loop(agent, params, s0, v0, steps, step)
    return S, V, extras, err, V[:, 0], (np.stack(masks), np.stack(values))


def run_sumo(agent, params, platoon, drivers, v_head, overrides, seed=0, step_method="euler"):
    """SUMO's episode of as many steps as ``v_head`` has transitions, among ``drivers``:
    ``(s, v, extras, si_errors, reported)``, the last SUMO's own collision reports
    (:attr:`~jaxplatoon.sumo.world.SumoWorld.reported`)."""
    eq = env.equilibrium(params)
    driven = np.zeros(platoon.n, bool)
    driven[0] = True
    driven[env.cav_index(params)] = agent.drives
    lo, hi = float(params.a_min), float(params.a_max)
    dt = float(params.dt)
    with SumoWorld(platoon, drivers, eq.s, eq.v, driven, step_method, seed) as world:

        def step(t, state, u, v):
            target = np.full(platoon.n, np.nan)
            target[0] = v_head[t + 1]
            if agent.drives:
                cav = env.cav_index(params)
                target[cav] = v[cav] + dt * np.clip(u, lo, hi)
            mask, value = overrides[0][t], overrides[1][t]
            for i in np.flatnonzero(mask[1:]) + 1:
                target[i] = v[i] + dt * value[i]
            return world.step(target)

        episode = _loop(agent, params, eq.s, eq.v, len(v_head) - 1, step)
        return (*episode, list(world.reported))


def trajectory(S, V, extras, params) -> Trajectory:
    """A :class:`~jaxplatoon.rollout.Trajectory` of states ``S``, ``V`` (T+1, n), its
    accelerations from the speeds and its rewards from :func:`jaxplatoon.env.reward_terms`."""
    s, v = jnp.asarray(S), jnp.asarray(V)
    a = (v[1:] - v[:-1]) / params.dt
    states = env.EnvState(s=s[1:], v=v[1:], t=jnp.arange(1, s.shape[0]))
    reward_terms = env.cav_reward_terms if params.cavs else env.reward_terms
    terms = jax.vmap(reward_terms, in_axes=(0, None))(states, params)
    collided = jnp.any(s[1:, 1:] <= 0.0, axis=-1)
    if params.cavs:  # every CAV's penalty where a gap of its own sub-platoon closed
        lay = subplatoons.layout(params.n, params.cavs)
        collided = jax.vmap(lambda c: subplatoons.own_collisions(c, lay))(
            jnp.concatenate([jnp.zeros_like(s[1:, :1], bool), s[1:, 1:] <= 0.0], axis=-1)
        )
    terms = dict(terms, collision=jnp.where(collided, -params.reward.collision_penalty, 0.0))
    reward = terms["stability"] + terms["efficiency"] + terms["safety"] + terms["collision"]
    return Trajectory(s, v, a, a[:, env.cav_index(params)], reward, terms,
                      jax.tree.map(jnp.asarray, extras))  # fmt: skip


def score(S, V, extras, errors, overridden, params) -> dict:
    """:func:`jaxplatoon.rollout.metrics` of the episode, plain Python values, with
    ``steps`` (the episode's length) and ``si_mse``: the identification's mean squared
    one-step error (m^2/s^4) at the positions the layer reads, over the steps where the
    driver there drove itself (``overridden`` (T, n) bool: a scenario's override there)."""
    traj = trajectory(S, V, extras, params)
    if params.cavs:  # several CAVs: jaxplatoon.multi.evaluate's metrics
        from jaxplatoon.multi.evaluate import metrics as multi_metrics

        m = multi_metrics(traj, params)
    else:
        m = metrics(traj, params)
    out = {k: np.asarray(x).tolist() for k, x in m.items()}
    pos = list(_positions(params))
    own = ~np.asarray(overridden, bool)[: len(errors)][:, pos]
    err = np.asarray(errors).reshape(len(errors), len(pos))
    out.update(steps=int(len(S) - 1), si_mse=float(err[own].mean()) if own.any() else 0.0)
    return out
