"""Gymnasium adapters for the platoon environment (optional extra: ``pip install
'jaxplatoon[gym]'``).

- :class:`PlatoonEnv`: one platoon as a ``gymnasium.Env``: Box spaces, seeding through
  ``reset(seed=...)``, and ``render()`` (``render_mode="rgb_array"``) drawing the platoon.
- :class:`PlatoonVectorEnv`: B platoons as a ``gymnasium.vector.VectorEnv`` whose reset
  and step are each one jitted, vmapped call. Finished platoons reset in the same step
  (``metadata["autoreset_mode"]`` is ``SAME_STEP``): ``info["final_obs"]`` (B, 2n - 1)
  holds the observation before the reset where ``info["_final_obs"]`` is True.
- :class:`SafetyFilter`: the CBF-QP safety layer as a ``gymnasium.ActionWrapper`` around
  :class:`PlatoonEnv`: the agent's action is the RL command ``u_rl`` and the platoon
  receives the filtered ``u``.

The dynamics, reward and termination are :mod:`jaxplatoon.env`'s (``step_env`` for the
single environment, where Gymnasium resets; ``step`` with auto-reset for the vector one).
Observations are float32 NumPy arrays, the action the CAV's acceleration in m/s^2. With
several CAVs (``PlatoonConfig.cavs``) the action holds one acceleration per CAV, (k,),
the reward is the CAVs' mean and ``info["cav_rewards"]`` each CAV's own (a centralised,
single-agent view of the platoon; :mod:`jaxplatoon.multi` trains the CAVs as agents).

Example:
  >>> from jaxplatoon.gym_env import PlatoonEnv
  >>> env = PlatoonEnv()
  >>> obs, info = env.reset(seed=0)
  >>> obs.shape, env.action_space.shape
  ((9,), (1,))
  >>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
"""

from __future__ import annotations

from functools import partial

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from jaxplatoon import env as platoon_env
from jaxplatoon import safety

_reset = jax.jit(platoon_env.reset)
_step = jax.jit(platoon_env.step_env)


def _spaces(params: platoon_env.EnvParams):
    n = params.n
    obs = spaces.Box(-np.inf, np.inf, (2 * n - 1,), np.float32)
    lo, hi = float(np.min(params.a_min)), float(np.max(params.a_max))
    return obs, spaces.Box(lo, hi, (_cavs(params),), np.float32)


def _cavs(params) -> int:
    """How many CAVs the params' platoon has (the action's size)."""
    return len(params.cavs) or 1


def _command(u: np.ndarray, params):
    """One platoon's validated action (k,) as the environment takes it."""
    return jnp.asarray(u) if params.cavs else jnp.float32(u[0])


def _reward(reward, info: dict, params):
    """The scalar reward (the CAVs' mean with several) and ``info["cav_rewards"]``."""
    if not params.cavs:
        return reward
    info["cav_rewards"] = np.asarray(reward, np.float32)
    return np.mean(np.asarray(reward), axis=-1)


def _seed_key(rng: np.random.Generator) -> jax.Array:
    return jax.random.key(int(rng.integers(0, 2**31 - 1)))


def validated_actions(action, count: int, what: str) -> np.ndarray:
    """``action`` as ``count`` finite float32 accelerations (count,), or a ``ValueError``
    naming the problem: not numbers (booleans, strings, objects, complex), the wrong
    shape, or NaN/inf. One platoon takes a scalar, (1,) or (1, 1); several take (count,)
    or (count, 1)."""
    arr = np.asarray(action)
    if arr.dtype.kind not in "iuf":
        raise ValueError(f"{what}: the action must be real numbers, got dtype {arr.dtype}")
    shapes = {(count,), (count, 1)} | ({(), (1, 1)} if count == 1 else set())
    if arr.shape not in shapes:
        raise ValueError(
            f"{what}: the action must be {count} acceleration(s) of shape "
            f"{' or '.join(map(str, sorted(shapes, key=len)))}, got shape {arr.shape}"
        )
    u = arr.astype(np.float32).reshape(count)
    if not np.isfinite(u).all():
        raise ValueError(f"{what}: the action must be finite, got {arr.tolist()}")
    return u


def _info(info: dict) -> dict:
    return {k: np.asarray(v) for k, v in info.items()}


class PlatoonEnv(gym.Env):
    """One mixed platoon: observation (2n - 1,) normalised deviations, action (1,) the
    CAV's acceleration in [a_min, a_max] m/s^2, reward and termination as in
    :func:`jaxplatoon.env.step_env`.

    Args:
      params: :class:`jaxplatoon.env.EnvParams` (default: the training scenario); a test
        scenario from :func:`jaxplatoon.env.scenario_params` works too.
      render_mode: None or "rgb_array".
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, params: platoon_env.EnvParams | None = None, render_mode=None):
        self.params = platoon_env.make_params() if params is None else params
        if np.ndim(self.params.dt) != 0:
            raise ValueError("PlatoonEnv takes one platoon's EnvParams (no batch axis)")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.observation_space, self.action_space = _spaces(self.params)
        self.render_mode = render_mode
        self.state: platoon_env.EnvState | None = None
        self._key = None
        self._last_u = None  # the CAV's executed acceleration, drawn by render()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._key, k = jax.random.split(_seed_key(self.np_random))
        obs, self.state = _reset(k, self.params)
        self._last_u = None
        return np.asarray(obs, np.float32), {}

    def step(self, action):
        if self.state is None:
            raise RuntimeError("PlatoonEnv.step called before reset()")
        u = validated_actions(action, _cavs(self.params), "PlatoonEnv.step")
        self._key, k = jax.random.split(self._key)
        obs, self.state, reward, term, trunc, info = _step(
            k, self.state, _command(u, self.params), self.params
        )
        info = _info(info)
        reward = _reward(reward, info, self.params)
        self._last_u = info["u"]
        return np.asarray(obs, np.float32), float(reward), bool(term), bool(trunc), info

    def render(self):
        if self.render_mode != "rgb_array" or self.state is None:
            return None
        if self.params.cavs:
            raise NotImplementedError("render() draws a platoon of one CAV")
        from jaxplatoon.animation import frame_image
        from jaxplatoon.barriers import barrier_values

        p, st = self.params, self.state
        h_c, h_f = barrier_values(st.s, st.v, p)  # the CBF values of the params' barrier
        h = np.concatenate([np.reshape(h_c, 1), np.asarray(h_f)])
        t = float(st.t) * float(p.dt)
        return frame_image(st.s, st.v, p.cav, float(p.tau), t=t, u=self._last_u, h=h)


class PlatoonVectorEnv(VectorEnv):
    """``num_envs`` platoons stepped together: ``reset`` and ``step`` are each one jitted,
    vmapped call of :func:`jaxplatoon.env.reset` / :func:`jaxplatoon.env.step` (auto-reset
    in the same step).

    Args:
      num_envs: platoons.
      params: EnvParams shared by all platoons, or with a leading (num_envs,) axis (e.g.
        heterogeneous drivers, ``jax.vmap(make_params)``) when ``batched_params``.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(
        self, num_envs: int, params: platoon_env.EnvParams | None = None, batched_params=False
    ):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.params = platoon_env.make_params() if params is None else params
        p_axis = 0 if batched_params else None
        if batched_params and np.shape(self.params.dt) != (self.num_envs,):
            raise ValueError(
                f"batched params need a leading axis of num_envs = {self.num_envs}, "
                f"got dt of shape {np.shape(self.params.dt)}"
            )
        one = jax.tree.map(lambda x: x[0], self.params) if batched_params else self.params
        self.single_observation_space, self.single_action_space = _spaces(one)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._vreset = jax.jit(jax.vmap(platoon_env.reset, in_axes=(0, p_axis)))
        self._vstep = jax.jit(jax.vmap(platoon_env.step, in_axes=(0, 0, 0, p_axis)))
        self.state: platoon_env.EnvState | None = None
        self._key = None
        self._last_u = None  # the CAV's executed acceleration, drawn by render()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._key, k = jax.random.split(_seed_key(self.np_random))
        obs, self.state = self._vreset(jax.random.split(k, self.num_envs), self.params)
        return np.asarray(obs, np.float32), {}

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("PlatoonVectorEnv.step called before reset()")
        k_cav = _cavs(self.params)
        if k_cav == 1:
            u = validated_actions(actions, self.num_envs, "PlatoonVectorEnv.step")
        else:  # one row of k accelerations per platoon
            arr, want = np.asarray(actions), (self.num_envs, k_cav)
            if arr.shape != want:
                raise ValueError(f"PlatoonVectorEnv.step: the actions must be one per platoon "
                                 f"and CAV, shape {want}, got shape {arr.shape}")  # fmt: skip
            u = validated_actions(arr.reshape(-1), arr.size, "PlatoonVectorEnv.step")
            u = u.reshape(want)
        self._key, k = jax.random.split(self._key)
        obs, self.state, reward, term, trunc, info = self._vstep(
            jax.random.split(k, self.num_envs), self.state, jnp.asarray(u), self.params
        )
        info = _info(info)
        reward = _reward(reward, info, self.params)
        term, trunc = np.asarray(term), np.asarray(trunc)
        info["final_obs"] = info["final_obs"].astype(np.float32)
        info["_final_obs"] = term | trunc
        return np.asarray(obs, np.float32), np.asarray(reward, np.float32), term, trunc, info


class SafetyFilter(gym.ActionWrapper):
    """The safety layer between an agent and a :class:`PlatoonEnv`: the agent's action is
    ``u_rl`` and the platoon receives ``safety.safe_action(theta_cbf, u_rl, ...)``.

    The layer sees the HDVs' true accelerations (the oracle estimate, as
    :func:`jaxplatoon.safety.safe_policy` by default). ``last_info`` holds the
    :class:`jaxplatoon.safety.SafetyInfo` of the last filtered action.

    Args:
      env: a :class:`PlatoonEnv` (possibly wrapped).
      theta_cbf: :class:`jaxplatoon.cbf.CBFParams` (default: the paper's initial gains).
      method: the QP method, one of :data:`jaxplatoon.safety.FILTER_METHODS`.
    """

    def __init__(self, env: gym.Env, theta_cbf=None, method: str = "ipm"):
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, PlatoonEnv):
            raise TypeError(f"SafetyFilter wraps a PlatoonEnv, got {type(base).__name__}")
        p = base.params
        act = safety.make_safe_action(method)
        if p.cavs:  # every CAV's own layer (jaxplatoon.multi.layer)
            from jaxplatoon.multi import layer

            act = partial(layer.cav_actions, act)
        initial = layer.initial_theta(p) if p.cavs else safety.initial_theta(p)
        self.theta_cbf = initial if theta_cbf is None else theta_cbf

        def filt(theta, u, state, params):
            f_hat = platoon_env.true_accelerations(state, params)
            return act(theta, u, state, f_hat, params)

        self._filter = jax.jit(filt)
        self.last_info = None

    def action(self, action):
        base = self.env.unwrapped
        if base.state is None:
            raise RuntimeError("SafetyFilter.step called before reset()")
        u_rl = validated_actions(action, _cavs(base.params), "SafetyFilter.step")
        u, self.last_info = self._filter(
            self.theta_cbf, _command(u_rl, base.params), base.state, base.params
        )
        return np.asarray(u, np.float32).reshape(_cavs(base.params))
