"""The Gymnasium adapters: Gymnasium's own checker, the vector environment against the
single one and against the JAX environment, auto-reset, the safety filter as an
ActionWrapper, rendering, and clear errors."""

import gymnasium as gym
import jax
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import jaxplatoon as jp
from jaxplatoon import env as platoon_env
from jaxplatoon.gym_env import PlatoonEnv, PlatoonVectorEnv, SafetyFilter


def test_single_env_passes_gymnasiums_checker_and_renders():
    env = PlatoonEnv(render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0  # something is drawn
    with pytest.raises(ValueError, match=r"acceleration\(s\) of shape"):
        env.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="render_mode"):
        PlatoonEnv(render_mode="human")
    with pytest.raises(RuntimeError, match="before reset"):
        PlatoonEnv().step(np.zeros(1, np.float32))


def _deterministic():
    """S1 with no head noise and no initial noise: the trajectory does not depend on keys."""
    return platoon_env.scenario_params(platoon_env.make_params(), jp.brake_ahead(vehicle=1))


def test_vector_env_equals_single_envs_and_the_jax_environment():
    params, B, T = _deterministic(), 4, 20  # 2 s: before any of these platoons collides
    actions = np.linspace(-2.0, 2.0, B, dtype=np.float32)
    vec = PlatoonVectorEnv(B, params)
    obs_v, _ = vec.reset(seed=0)
    singles = [PlatoonEnv(params) for _ in range(B)]
    obs_s = np.stack([e.reset(seed=i)[0] for i, e in enumerate(singles)])
    np.testing.assert_array_equal(obs_v, obs_s)
    for _ in range(T):
        obs_v, rew_v, term_v, trunc_v, _ = vec.step(actions)
        steps = [e.step(actions[i : i + 1]) for i, e in enumerate(singles)]
        np.testing.assert_allclose(obs_v, np.stack([s[0] for s in steps]), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(rew_v, [s[1] for s in steps], rtol=1e-5, atol=1e-5)
        assert not term_v.any() and not trunc_v.any()
    # the JAX environment itself, stepped by hand from the same start
    st = platoon_env.equilibrium(params)
    for _ in range(T):
        _, st, *_ = platoon_env.step_env(jax.random.key(0), st, actions[-1], params)
    np.testing.assert_allclose(np.asarray(singles[-1].state.v), np.asarray(st.v), atol=1e-5)
    assert vec.observation_space.contains(obs_v)


def test_vector_env_resets_finished_platoons_in_the_same_step():
    params = platoon_env.make_params()  # head random walk and initial noise
    vec = PlatoonVectorEnv(3, params)
    first, _ = vec.reset(seed=7)
    again, _ = vec.reset(seed=7)
    np.testing.assert_array_equal(first, again)  # seeded reset is reproducible
    for t in range(params.episode_steps):
        obs, rew, term, trunc, info = vec.step(np.zeros(3, np.float32))
        assert np.isfinite(rew).all()
        done = term | trunc
        np.testing.assert_array_equal(info["_final_obs"], done)
        if t < params.episode_steps - 1:
            assert not trunc.any()
    assert trunc.all() and not term.any()  # the time limit ends every episode at step 400
    assert not np.allclose(info["final_obs"], obs)  # obs is the fresh start, not the end
    assert (np.asarray(vec.state.t) == 0).all()
    with pytest.raises(ValueError, match=r"acceleration\(s\) of shape"):
        vec.step(np.zeros(2, np.float32))


def test_safety_filter_wrapper_keeps_a_reckless_agent_safe():
    """Full throttle in S1 (HDV 1 brakes at 4 m/s^2): unfiltered the platoon collides; through
    the SafetyFilter wrapper it does not, and the CAV's safe set h_c >= 0 holds throughout."""
    params = _deterministic()

    def run(env):
        env.reset(seed=0)
        h = []
        for _ in range(200):
            _, _, term, trunc, _ = env.step(np.array([5.0], np.float32))
            if isinstance(env, SafetyFilter):
                h.append(float(env.last_info.h_cav))
            if term or trunc:
                return term, h
        return False, h

    collided, _ = run(PlatoonEnv(params))
    assert collided
    safe = SafetyFilter(PlatoonEnv(params))
    assert isinstance(safe, gym.ActionWrapper)
    collided, h = run(safe)
    assert not collided and min(h) >= -1e-4, min(h)
    with pytest.raises(TypeError, match="PlatoonEnv"):
        SafetyFilter(gym.make("CartPole-v1"))


@pytest.mark.parametrize(
    "action, problem",
    [
        (np.array([np.nan], np.float32), "finite"),
        (np.array([np.inf], np.float32), "finite"),
        (np.array(["1.0"]), "real numbers"),
        (np.array([True]), "real numbers"),
        (np.array([1.0 + 0j]), "real numbers"),
        (np.zeros((1, 2), np.float32), "of shape"),
    ],
)
def test_bad_actions_are_refused_with_the_problem_named(action, problem):
    """Every adapter refuses a bad action at the Python boundary with a ValueError that
    names it, and the platoon's state is left as it was."""
    single, filtered = PlatoonEnv(), SafetyFilter(PlatoonEnv())
    vec = PlatoonVectorEnv(2)
    for env, bad in ((single, action), (filtered, action), (vec, np.repeat(action, 2, 0))):
        env.reset(seed=0)
        before = np.asarray(env.unwrapped.state.s if env is not vec else vec.state.s).copy()
        with pytest.raises(ValueError, match=problem):
            env.step(bad)
        after = env.unwrapped.state.s if env is not vec else vec.state.s
        np.testing.assert_array_equal(np.asarray(after), before)
    # good ones of every accepted shape still step
    for a in (np.float32(1.0), np.array([1.0]), np.array([[1.0]]), np.array([1], np.int32)):
        single.step(a)
