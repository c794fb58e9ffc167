"""The mixed-platoon environment in the gymnax 1.0 style.

``reset(key, params) -> (obs, state)`` and
``step(key, state, action, params) -> (obs, state, reward, terminated, truncated, info)``
with auto-reset; ``step_env`` is the same step without the reset. The action is the CAV's
acceleration (m/s^2), saturated to [a_min, a_max]. The reward is computed on the state
after the step (spec section 3); ``terminated`` is a collision (any spacing <= 0),
``truncated`` the time limit.

With several CAVs (``PlatoonConfig.cavs``) the action holds one acceleration per CAV,
(k,), and the reward is one per CAV, (k,): the paper's reward over the CAV's own
sub-platoon (:mod:`jaxplatoon.subplatoons`), with the collision penalty where a gap in it
closed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxplatoon import scenarios, subplatoons
from jaxplatoon.car_following import driver_params
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.cost import step_cost
from jaxplatoon.dynamics import assemble_accelerations, euler_step


@struct.dataclass
class RewardParams:
    """Reward weights as arrays (see :class:`~jaxplatoon.config.RewardConfig`)."""

    w_stability: jax.Array
    w_efficiency: jax.Array
    w_safety: jax.Array
    kappa: jax.Array  # (n_f,) weight of each follower's speed deviation (0: not counted);
    # several CAVs: (k, M - 2), each CAV's over its view's followers (padded ones 0)
    headway_threshold: jax.Array
    ttc_threshold: jax.Array
    ttc_floor: jax.Array
    collision_penalty: jax.Array
    follower_ttc_weights: tuple = struct.field(pytree_node=False, default=())
    terminate_on_collision: bool = struct.field(pytree_node=False, default=True)


@struct.dataclass
class EnvParams:
    """Everything a step needs; arrays may carry a leading batch axis for vmap."""

    dt: jax.Array
    s_star: jax.Array
    v_star: jax.Array
    a_min: jax.Array
    a_max: jax.Array
    tau: jax.Array
    b_lead: jax.Array  # m/s^2, the car ahead's braking bound of the robust barrier
    standstill_gap: jax.Array  # m, the robust barrier's gap at standstill
    v_max_head: jax.Array
    head_noise_std: jax.Array
    init_noise: jax.Array
    cf: object  # OVMParams or IDMParams, fields of shape (n,)
    reward: RewardParams
    disturbance: scenarios.Disturbance
    n: int = struct.field(pytree_node=False, default=5)
    cav: int = struct.field(pytree_node=False, default=2)
    episode_steps: int = struct.field(pytree_node=False, default=400)
    model: str = struct.field(pytree_node=False, default="ovm")
    barrier: str = struct.field(pytree_node=False, default="paper")  # jaxplatoon.barriers
    position_update: str = struct.field(pytree_node=False, default="explicit")  # dynamics
    cavs: tuple = struct.field(pytree_node=False, default=())  # several CAVs: their indices
    cooperation: str = struct.field(pytree_node=False, default="independent")  # multi.layer


@struct.dataclass
class EnvState:
    """Spacings (n,) in m (entry 0 unused), speeds (n,) in m/s, and the step count."""

    s: jax.Array
    v: jax.Array
    t: jax.Array


def _f32(x):
    return jnp.asarray(x, jnp.float32)


def make_params(
    config: PlatoonConfig = PlatoonConfig(),
    disturbance: scenarios.Disturbance | None = None,
    key: jax.Array | None = None,
) -> EnvParams:
    """EnvParams from a config. With ``config.heterogeneous`` a ``key`` draws the drivers."""
    n = config.n
    cf = driver_params(config, key)
    r = config.reward

    def kappa(n_f, slots):  # the first ``counted`` of a CAV's n_f followers, in ``slots``
        counted = n_f if r.stability_followers is None else min(r.stability_followers, n_f)
        return [r.kappa if j < counted else 0.0 for j in range(slots)]

    if config.cavs:
        lay = subplatoons.layout(n, config.cavs)
        n_fs = lay.valid.sum(axis=1) - 2
        kappas = _f32([kappa(int(n_f), lay.size - 2) for n_f in n_fs])
    else:
        kappas = _f32(kappa(n - 1 - config.cav, n - 1 - config.cav))
    reward = RewardParams(
        w_stability=_f32(r.w_stability),
        w_efficiency=_f32(r.w_efficiency),
        w_safety=_f32(r.w_safety),
        kappa=kappas,
        headway_threshold=_f32(r.headway_threshold),
        ttc_threshold=_f32(r.ttc_threshold),
        ttc_floor=_f32(r.ttc_floor),
        collision_penalty=_f32(r.collision_penalty),
        follower_ttc_weights=tuple(float(w) for w in r.follower_ttc_weights),
        terminate_on_collision=bool(r.terminate_on_collision),
    )
    return EnvParams(
        dt=_f32(config.dt),
        s_star=_f32(config.s_star),
        v_star=_f32(config.v_star),
        a_min=_f32(config.a_min),
        a_max=_f32(config.a_max),
        tau=_f32(config.tau),
        b_lead=_f32(config.b_lead),
        standstill_gap=_f32(config.standstill_gap),
        v_max_head=_f32(config.v_max_head),
        head_noise_std=_f32(config.head_noise_std),
        init_noise=_f32(config.init_noise),
        cf=cf,
        reward=reward,
        disturbance=scenarios.no_disturbance() if disturbance is None else disturbance,
        n=n,
        cav=config.cav,
        episode_steps=config.episode_steps,
        model=config.model,
        barrier=config.barrier,
        position_update=config.position_update,
        cavs=config.cavs,
        cooperation=config.cooperation,
    )


def scenario_params(params: EnvParams, disturbance: scenarios.Disturbance) -> EnvParams:
    """Params for a test scenario: the given disturbance, no head noise, no initial noise."""
    return params.replace(disturbance=disturbance, head_noise_std=_f32(0.0), init_noise=_f32(0.0))


def scenario_batch(params: EnvParams, disturbances) -> EnvParams:
    """:func:`scenario_params` of each disturbance, stacked on a leading scenario axis (for
    one vmapped call over scenarios, e.g. ``simulate(..., batched_params=True)``)."""
    each = [scenario_params(params, d) for d in disturbances]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *each)


def observation(state: EnvState, params: EnvParams) -> jax.Array:
    """Normalised deviations from equilibrium: ``(s_1..s_{n-1} - s*)/s*`` then ``(v - v*)/v*``.

    Shape (2n - 1,). Finite for every finite state.
    """
    return jnp.concatenate(
        [(state.s[1:] - params.s_star) / params.s_star, (state.v - params.v_star) / params.v_star]
    )


def equilibrium(params: EnvParams) -> EnvState:
    """All spacings at s*, all speeds at v*, t = 0."""
    n = params.n
    return EnvState(
        s=jnp.full((n,), params.s_star, jnp.float32),
        v=jnp.full((n,), params.v_star, jnp.float32),
        t=jnp.int32(0),
    )


def reset(key: jax.Array, params: EnvParams):
    """Equilibrium, perturbed by ``init_noise`` (Gaussian, m and m/s) when it is positive."""
    eq = equilibrium(params)
    k_s, k_v = jax.random.split(key)
    n = params.n
    ds = params.init_noise * jax.random.normal(k_s, (n,)) * (jnp.arange(n) > 0)
    dv = params.init_noise * jax.random.normal(k_v, (n,))
    state = eq.replace(s=eq.s + ds, v=jnp.maximum(eq.v + dv, 0.0))
    return observation(state, params), state


def _ttc_reward(s, v_lead, v, rp: RewardParams):
    closing = v - v_lead
    ttc = s / jnp.where(closing > 0, closing, 1.0)
    ttc = jnp.maximum(ttc, rp.ttc_floor)
    active = (closing > 0) & (ttc <= rp.ttc_threshold)
    return jnp.where(active, jnp.log(ttc / rp.ttc_threshold), 0.0)


def reward_terms(state: EnvState, params: EnvParams) -> dict:
    """The weighted reward terms of spec section 3 evaluated at ``state`` (no collision term)."""
    rp = params.reward
    s, v, c = state.s, state.v, params.cav
    follower_dev = jnp.sum(rp.kappa * (v[c + 1 :] - v[c - 1]) ** 2)
    stability = -((v[c] - v[c - 1]) ** 2) - follower_dev
    efficiency = jnp.where(s[c] >= rp.headway_threshold * v[c], -1.0, 0.0)
    safety = _ttc_reward(s[c], v[c - 1], v[c], rp)
    for k, w in enumerate(rp.follower_ttc_weights):
        j = c + 1 + k
        if j < params.n:
            safety = safety + w * _ttc_reward(s[j], v[j - 1], v[j], rp)
    return {
        "stability": rp.w_stability * stability,
        "efficiency": rp.w_efficiency * efficiency,
        "safety": rp.w_safety * safety,
    }


def cav_reward_terms(state: EnvState, params: EnvParams) -> dict:
    """:func:`reward_terms` of every CAV over its own sub-platoon, each (k,) (several CAVs)."""
    lay = subplatoons.layout(params.n, params.cavs)
    s, v, _ = subplatoons.view(state.s, state.v, state.v, lay)
    one = subplatoons.view_params(params, lay.size)

    def terms(s, v, kappa):
        p = one.replace(reward=one.reward.replace(kappa=kappa))
        return reward_terms(EnvState(s=s, v=v, t=state.t), p)

    return jax.vmap(terms)(s, v, params.reward.kappa)


def cav_index(params: EnvParams):
    """Where the CAV commands go: ``cav``, or with several CAVs their indices (an array)."""
    return params.cav if not params.cavs else np.asarray(params.cavs)


def head_acceleration(key: jax.Array, params: EnvParams) -> jax.Array:
    """The head's random-walk acceleration ``eps ~ N(0, head_noise_std^2)``."""
    return params.head_noise_std * jax.random.normal(key, ())


def transition(state: EnvState, u: jax.Array, a_head: jax.Array, params: EnvParams):
    """The noise-free platoon transition: CAV command ``u`` and head acceleration ``a_head``
    (both m/s^2) to ``(next_state, accelerations (n,))``, scenario overrides applied."""
    mask, values = scenarios.override(
        params.disturbance, state.t, state.v[0], params.v_star, params.dt, params.n
    )
    a = assemble_accelerations(
        params.model,
        state.s,
        state.v,
        jnp.asarray(u, jnp.float32).reshape((len(params.cavs),) if params.cavs else ()),
        a_head,
        mask,
        values,
        params.cf,
        params.cavs or params.cav,
        params.a_min,
        params.a_max,
    )
    semi_implicit = params.position_update == "semi_implicit"
    s, v = euler_step(state.s, state.v, a, params.dt, params.v_max_head, semi_implicit)
    return EnvState(s=s, v=v, t=state.t + 1), a


def true_accelerations(state: EnvState, params: EnvParams) -> jax.Array:
    """What every HDV will do at this step (model plus scenario override), (n,).

    The CAV entries are 0 and the head's is its override or 0 (its noise is
    unpredictable). This is the ``oracle`` estimate for the safety layer.
    """
    u = jnp.zeros((len(params.cavs),) if params.cavs else ())
    _, a = transition(state, u, 0.0, params)
    return a.at[cav_index(params)].set(0.0)


def step_env(key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
    """One step without auto-reset. ``info`` holds the reward terms, the accelerations and
    ``collided`` (any spacing <= 0; ``terminated`` too unless the reward config says
    ``terminate_on_collision=False``) with ``collided_by`` (n,), the vehicles whose own
    gaps are closed (:mod:`jaxplatoon.collisions`), and the step's safety ``cost``
    (:mod:`jaxplatoon.cost`)."""
    next_state, a = transition(state, action, head_acceleration(key, params), params)
    s = next_state.s
    terms = (cav_reward_terms if params.cavs else reward_terms)(next_state, params)
    collided_by = jnp.concatenate([jnp.zeros((1,), bool), s[1:] <= 0.0])  # own gap closed
    collided = jnp.any(collided_by)
    # with RewardConfig.terminate_on_collision=False (the authors' protocol) the episode runs
    # on to the time limit after a collision; ``info["collided"]`` still reports it
    terminated = collided if params.reward.terminate_on_collision else jnp.bool_(False)
    truncated = (next_state.t >= params.episode_steps) & ~terminated
    if params.cavs:  # each CAV's penalty: a gap in its own sub-platoon closed
        own = subplatoons.own_collisions(collided_by, subplatoons.layout(params.n, params.cavs))
    else:
        own = collided
    collision = jnp.where(own, -params.reward.collision_penalty, 0.0)
    reward = terms["stability"] + terms["efficiency"] + terms["safety"] + collision
    info = dict(terms, collision=collision, collided=collided, collided_by=collided_by)
    info.update(accel=a, u=a[cav_index(params)], cost=step_cost(s, next_state.v, collided, params))
    return observation(next_state, params), next_state, reward, terminated, truncated, info


def step(key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams):
    """:func:`step_env` with auto-reset: a finished episode continues from a fresh reset.

    ``info["final_obs"]`` keeps the observation before the reset (for bootstrapping on
    truncation).
    """
    k_step, k_reset = jax.random.split(key)
    obs, next_state, reward, terminated, truncated, info = step_env(k_step, state, action, params)
    obs_reset, state_reset = reset(k_reset, params)
    done = terminated | truncated
    state_out = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_reset, next_state)
    obs_out = jnp.where(done, obs_reset, obs)
    info = dict(info, final_obs=obs)
    return obs_out, state_out, reward, terminated, truncated, info
