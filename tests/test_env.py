"""Properties of the car-following models, the dynamics and the environment."""

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon.car_following import idm_params, ovm_params
from jaxplatoon.rollout import H_TOL

# the paper's barrier (h_c = s_c - tau v_c): these tests check its rows; the default is robust
CFG = jp.PlatoonConfig(barrier="paper")


def test_ovm_known_values():
    p = ovm_params(CFG.ovm)
    V = jax.jit(jp.ovm_desired_speed)
    np.testing.assert_allclose(V(jnp.float32(20.0), p), 15.0, atol=1e-5)
    np.testing.assert_allclose(V(jnp.float32(5.0), p), 0.0, atol=1e-6)
    np.testing.assert_allclose(V(jnp.float32(-3.0), p), 0.0, atol=1e-6)
    np.testing.assert_allclose(V(jnp.float32(35.0), p), 30.0, atol=1e-5)
    np.testing.assert_allclose(V(jnp.float32(80.0), p), 30.0, atol=1e-6)
    # a quarter of the way: 15 (1 - cos(pi/4))
    np.testing.assert_allclose(V(jnp.float32(12.5), p), 15 * (1 - math.cos(math.pi / 4)), rtol=1e-5)


def test_ovm_jacobian_at_equilibrium_is_the_true_linearisation():
    p = ovm_params(CFG.ovm)
    jac = jax.jit(jax.jacobian(lambda x: jp.ovm(x[0], x[1], x[2], p)))(
        jnp.array([20.0, 15.0, 15.0])
    )
    # (dF/ds, dF/dv, dF/dv_prev) = (alpha1, -alpha2, alpha3)
    np.testing.assert_allclose(jac, [0.6 * 15 * math.pi / 30, -1.5, 0.9], rtol=1e-5)
    np.testing.assert_allclose(jac[0], 0.9425, atol=1e-4)


def test_idm_equilibrium_at_default_point():
    a = jax.jit(jp.idm)(
        jnp.float32(20.0), jnp.float32(15.0), jnp.float32(15.0), idm_params(CFG.idm)
    )
    assert abs(float(a)) < 1e-5


@pytest.mark.parametrize("model", ["ovm", "idm"])
def test_equilibrium_is_a_fixed_point(model):
    cfg = CFG.replace(model=model, head_noise_std=0.0)
    params = jp.make_params(cfg)
    traj, m = jp.simulate("car_following", params, jax.random.key(0), num_platoons=3, steps=400)
    np.testing.assert_allclose(traj.s[..., 1:], 20.0, atol=1e-4 if model == "idm" else 1e-6)
    np.testing.assert_allclose(traj.v, 15.0, atol=1e-5 if model == "idm" else 1e-6)
    assert not m["collision"].any()


def test_one_step_from_equilibrium_is_exact_to_1e6():
    params = jp.make_params(CFG.replace(head_noise_std=0.0))
    _, state = jp.reset(jax.random.key(0), params)
    _, nxt, reward, term, trunc, info = jax.jit(jp.step_env)(jax.random.key(1), state, 0.0, params)
    np.testing.assert_allclose(nxt.s[1:], 20.0, atol=1e-6)
    np.testing.assert_allclose(nxt.v, 15.0, atol=1e-6)
    assert float(reward) == pytest.approx(0.0, abs=1e-6)
    assert not bool(term) and not bool(trunc)


def test_reward_terms_at_known_states():
    params = jp.make_params(CFG)
    eq = jp.equilibrium(params)
    terms = jax.jit(jp.reward_terms)(eq, params)
    assert all(float(v) == 0.0 for v in terms.values())
    # CAV at 20 m/s behind a 15 m/s leader, 10 m gap: TTC = 2 s, headway 0.5 s
    st = eq.replace(s=eq.s.at[2].set(10.0), v=eq.v.at[2].set(20.0))
    terms = jax.jit(jp.reward_terms)(st, params)
    np.testing.assert_allclose(terms["safety"], math.log(2.0 / 4.0), rtol=1e-6)
    np.testing.assert_allclose(terms["stability"], -25.0, rtol=1e-6)  # followers still at 15
    assert float(terms["efficiency"]) == 0.0
    # Long gap: headway >= 2.5 s costs -1
    st = eq.replace(s=eq.s.at[2].set(40.0))
    assert float(jax.jit(jp.reward_terms)(st, params)["efficiency"]) == -1.0
    # A collided state stays finite thanks to the TTC floor
    st = eq.replace(s=eq.s.at[2].set(0.0), v=eq.v.at[2].set(20.0))
    safety = jax.jit(jp.reward_terms)(st, params)["safety"]
    np.testing.assert_allclose(safety, math.log(0.01 / 4.0), rtol=1e-6)


def test_follower_ttc_option():
    params = jp.make_params(CFG.replace(reward=jp.RewardConfig(follower_ttc_weights=(0.5, 0.1))))
    eq = jp.equilibrium(params)
    st = eq.replace(s=eq.s.at[3].set(10.0), v=eq.v.at[3].set(20.0))
    safety = jax.jit(jp.reward_terms)(st, params)["safety"]
    np.testing.assert_allclose(safety, 0.5 * math.log(0.5), rtol=1e-6)


def test_vmapped_step_equals_loop_of_single_steps():
    params = jp.make_params(CFG.replace(init_noise=1.0))
    B = 6
    keys = jax.random.split(jax.random.key(3), B)
    _, states = jax.vmap(jp.reset, in_axes=(0, None))(keys, params)
    actions = jnp.linspace(-3.0, 3.0, B)
    step_keys = jax.random.split(jax.random.key(4), B)
    batched = jax.jit(jax.vmap(jp.step, in_axes=(0, 0, 0, None)))(
        step_keys, states, actions, params
    )
    single = jax.jit(jp.step)
    for b in range(B):
        st = jax.tree.map(lambda x, b=b: x[b], states)
        out = single(step_keys[b], st, actions[b], params)
        for x_b, x in zip(jax.tree.leaves(out), jax.tree.leaves(batched), strict=True):
            # vectorised and scalar cos differ by a few float32 ulps
            np.testing.assert_allclose(x[b], x_b, rtol=1e-5, atol=1e-5)


def test_heterogeneous_params_vmap_over_platoons():
    cfg = CFG.replace(heterogeneous=True, head_noise_std=0.0)
    keys = jax.random.split(jax.random.key(0), 8)
    params = jax.vmap(lambda k: jp.make_params(cfg, key=k))(keys)
    assert params.cf.alpha.shape == (8, 5)
    lo, hi = cfg.heterogeneity.alpha
    assert float(params.cf.alpha.min()) >= lo and float(params.cf.alpha.max()) <= hi
    traj, m = jp.simulate(
        "car_following", params, jax.random.key(1), num_platoons=8, steps=50, batched_params=True
    )
    # different drivers, different trajectories
    assert float(jnp.std(traj.v[:, -1, 3])) > 1e-3
    # each platoon drives with its own drivers: platoon i equals an unbatched run of its params
    for i in (0, 5):
        p_i = jax.tree.map(lambda x, i=i: x[i], params)
        key_i = jax.random.split(jax.random.key(1), 8)[i]
        traj_i = jp.rollout(jp.as_policy("car_following"), key_i, p_i, 50)
        np.testing.assert_allclose(traj.v[i], traj_i.v, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="key"):
        jp.make_params(cfg)


def test_same_key_same_trajectory_and_different_key_differs():
    params = jp.make_params(CFG)
    t1, _ = jp.simulate("car_following", params, jax.random.key(7), num_platoons=4, steps=100)
    t2, _ = jp.simulate("car_following", params, jax.random.key(7), num_platoons=4, steps=100)
    t3, _ = jp.simulate("car_following", params, jax.random.key(8), num_platoons=4, steps=100)
    np.testing.assert_array_equal(t1.v, t2.v)
    assert not np.allclose(t1.v, t3.v)


def _numpy_s1(vehicle, decel, steps=400, n=5, cav=2):
    """Independent NumPy re-implementation of S1 under car-following (float64)."""
    alpha, beta, s_st, s_go, vmax, dt = 0.6, 0.9, 5.0, 35.0, 30.0, 0.1

    def accel(s, v, vp):
        if s <= s_st:
            V = 0.0
        elif s >= s_go:
            V = vmax
        else:
            V = vmax / 2 * (1 - math.cos(math.pi * (s - s_st) / (s_go - s_st)))
        return alpha * (V - v) + beta * (vp - v)

    s = np.full(n, 20.0)
    v = np.full(n, 15.0)
    vs = [v.copy()]
    ss = [s.copy()]
    for t in range(steps):
        a = np.zeros(n)
        for i in range(1, n):
            a[i] = accel(s[i], v[i], v[i - 1])
        a[1:] = np.clip(a[1:], -5, 5)  # the model's output is saturated, an override is not
        if t < 25:
            a[vehicle] = -decel
        elif t < 50:
            a[vehicle] = 0.0
        elif vehicle == 0:
            a[0] = min(decel, max(-decel, (15.0 - v[0]) / dt))
        v_new = np.maximum(0.0, v + dt * a)
        v_new[0] = min(v_new[0], vmax)
        s_new = s.copy()
        s_new[1:] = s[1:] + dt * (v[:-1] - v[1:])
        s, v = s_new, v_new
        ss.append(s.copy())
        vs.append(v.copy())
    return np.array(ss), np.array(vs)


@pytest.mark.parametrize("vehicle", [0, 1])
def test_s1_car_following_matches_numpy_reimplementation(vehicle):
    params = jp.scenario_params(jp.make_params(CFG), jp.brake_ahead(vehicle=vehicle, decel=4.0))
    traj, m = jp.simulate("car_following", params, jax.random.key(0), num_platoons=1)
    s_ref, v_ref = _numpy_s1(vehicle, 4.0)
    np.testing.assert_allclose(traj.v[0], v_ref, atol=2e-3)
    np.testing.assert_allclose(traj.s[0][:, 1:], s_ref[:, 1:], atol=2e-3)
    # the braking vehicle really went from 15 to 5 m/s in 2.5 s and held it
    np.testing.assert_allclose(traj.v[0, 25, vehicle], 5.0, atol=1e-4)
    np.testing.assert_allclose(traj.v[0, 50, vehicle], 5.0, atol=1e-4)
    assert not bool(m["collision"][0])


def test_an_override_beyond_the_actuator_limit_is_applied_unclipped():
    """HDV 1 brakes at 6 m/s^2 (beyond a_min = -5) for 2.5 s: it decelerates at 6, as the
    NumPy platoon does, while the car-following reactions behind it stay saturated at -5."""
    params = jp.scenario_params(jp.make_params(CFG), jp.brake_ahead(vehicle=1, decel=6.0))
    traj, _ = jp.simulate("car_following", params, jax.random.key(0))
    np.testing.assert_allclose(traj.a[0, :25, 1], -6.0)
    np.testing.assert_allclose(traj.v[0, 25, 1], 15.0 - 15.0, atol=1e-4)
    behind = np.asarray(traj.a[0, :, 2:])
    assert behind.min() == -5.0  # the models wanted more than 5 and were saturated
    s_ref, v_ref = _numpy_s1(1, 6.0)
    np.testing.assert_allclose(traj.v[0], v_ref, atol=2e-3)
    np.testing.assert_allclose(traj.s[0][:, 1:], s_ref[:, 1:], atol=2e-3)


@pytest.mark.parametrize("duration", [0.0, 0.1, 0.3, 0.5, 0.7, 2.5, 7.9, 8.0])
def test_grid_windows_are_whole_steps_with_the_odd_step_active(duration):
    """A grid cell of T seconds: k = round(T / dt) steps, ceil(k/2) active then the rest
    holding, then the HDV's own model again."""
    k = round(duration / 0.1)
    params = jp.scenario_params(jp.make_params(CFG), jp.grid_cell(1, 3.0, duration, -1.0))
    # one rollout length for every duration (and test_s2_surge_profile): one compilation
    traj, _ = jp.simulate("zero", params, jax.random.key(0))
    a1 = np.asarray(traj.a[0, :, 1])
    k_on = math.ceil(k / 2)
    np.testing.assert_array_equal(a1[:k_on], -3.0)
    np.testing.assert_array_equal(a1[k_on:k], 0.0)
    assert k == 0 or a1[k] > 0  # released: the driver speeds back up towards v*


def test_s2_surge_profile():
    params = jp.scenario_params(jp.make_params(CFG), jp.surge_behind(vehicle=3, accel=1.0))
    traj, _ = jp.simulate("zero", params, jax.random.key(0))
    np.testing.assert_allclose(traj.v[0, 40, 3], 19.0, atol=1e-4)  # +1 m/s^2 for 4 s
    np.testing.assert_allclose(traj.v[0, 80, 3], 19.0, atol=1e-4)  # held 4 s
    np.testing.assert_allclose(traj.a[0, :40, 3], 1.0, atol=1e-6)


def test_collision_terminates_and_auto_resets():
    params = jp.make_params(CFG.replace(head_noise_std=0.0))
    _, state = jp.reset(jax.random.key(0), params)
    state = state.replace(s=state.s.at[2].set(0.5), v=state.v.at[2].set(20.0))
    obs, nxt, reward, term, trunc, info = jax.jit(jp.step)(jax.random.key(1), state, 5.0, params)
    assert bool(term) and not bool(trunc)
    assert float(info["collision"]) == -100.0
    assert float(reward) < -100.0
    eq = jp.equilibrium(params)
    np.testing.assert_allclose(nxt.s, eq.s)
    assert int(nxt.t) == 0
    np.testing.assert_allclose(obs, 0.0, atol=1e-7)
    assert float(info["final_obs"][1]) < -0.9  # the CAV gap before the reset


def test_truncation_at_time_limit():
    params = jp.make_params(CFG.replace(episode_steps=3, head_noise_std=0.0))
    _, state = jp.reset(jax.random.key(0), params)
    step = jax.jit(jp.step)
    flags = []
    for t in range(4):
        _, state, _, term, trunc, _ = step(jax.random.key(t), state, 0.0, params)
        flags.append((bool(term), bool(trunc)))
    assert flags == [(False, False), (False, False), (False, True), (False, False)]


def test_observation_finite_on_extreme_states():
    params = jp.make_params(CFG)
    st = jp.EnvState(
        s=jnp.array([0.0, -5.0, 1e4, 0.0, 3.0]),
        v=jnp.array([0.0, 30.0, 0.0, 0.0, 1.0]),
        t=jnp.int32(0),
    )
    obs = jax.jit(jp.observation)(st, params)
    chex.assert_shape(obs, (9,))
    chex.assert_tree_all_finite(obs)
    chex.assert_tree_all_finite(jax.jit(jp.reward_terms)(st, params))


def test_no_retracing_across_calls():
    params = jp.make_params(CFG)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(key, state, action):
        return jp.step(key, state, action, params)

    _, state = jp.reset(jax.random.key(0), params)
    for t in range(5):
        _, state, *_ = run(jax.random.key(t), state, jnp.float32(0.1 * t))


@pytest.mark.parametrize(
    "changes, field",
    [
        (dict(n=2), "n"),
        (dict(cav=0), "cav"),
        (dict(cav=5), "cav"),
        (dict(dt=0.0), "dt"),
        (dict(dt=-0.1), "dt"),
        (dict(a_min=5.0, a_max=5.0), "a_min"),
        (dict(tau=0.0), "tau"),
        (dict(head_noise_std=-1.0), "head_noise_std"),
        (dict(dt=float("nan")), "dt"),
        (dict(tau=float("inf")), "tau"),
        (dict(model="krauss"), "model"),
        (dict(episode_steps=0), "episode_steps"),
    ],
)
def test_platoon_config_validation(changes, field):
    with pytest.raises(ValueError, match=rf"PlatoonConfig\.{field}"):
        jp.PlatoonConfig(**changes)


@pytest.mark.parametrize(
    "cls, changes, field",
    [
        (jp.OVMConfig, dict(s_st=40.0), "s_go"),
        (jp.OVMConfig, dict(v_max=0.0), "v_max"),
        (jp.OVMConfig, dict(v_max=-30.0), "v_max"),
        (jp.OVMConfig, dict(alpha=float("nan")), "alpha"),
        (jp.IDMConfig, dict(v0=0.0), "v0"),
        (jp.RewardConfig, dict(ttc_floor=0.0), "ttc_floor"),
        (jp.RewardConfig, dict(follower_ttc_weights=(-1.0,)), "follower_ttc_weights"),
        (jp.HeterogeneityConfig, dict(alpha=(0.8, 0.4)), "alpha"),
    ],
)
def test_component_config_validation(cls, changes, field):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field}"):
        cls(**changes)


def test_heterogeneous_idm_drivers_are_rejected_by_name():
    """IDM has no heterogeneity ranges: asking for heterogeneous IDM drivers is an error,
    not identical drivers in disguise."""
    with pytest.raises(ValueError, match="PlatoonConfig.heterogeneous"):
        jp.PlatoonConfig(model="idm", heterogeneous=True)


def test_simulate_does_not_retrace_for_the_same_controller():
    traces = []

    def controller(obs):
        traces.append(1)  # runs once per trace, never per step
        return 0.0

    p = jp.make_params(CFG)
    _, m1 = jp.simulate(controller, p, jax.random.key(0), num_platoons=2, steps=5)
    _, m2 = jp.simulate(controller, p, jax.random.key(1), num_platoons=2, steps=5)
    assert len(traces) == 1
    assert not np.array_equal(np.asarray(m1["return"]), np.asarray(m2["return"]))
    # a batch of keys, one per platoon: the same program and the same platoons
    _, m3 = jp.simulate(controller, p, jax.random.split(jax.random.key(1), 2), steps=5)
    assert len(traces) == 1
    np.testing.assert_array_equal(np.asarray(m3["return"]), np.asarray(m2["return"]))
    with pytest.raises(ValueError, match="2 keys given for num_platoons=3"):
        jp.simulate(controller, p, jax.random.split(jax.random.key(1), 2), num_platoons=3)


def test_evaluation_rows_are_the_simulations_of_each_scenario_on_its_own():
    """evaluate_controllers runs the training scenario and every test scenario in one
    vmapped call; each row equals that scenario simulated on its own with the same key
    (to float32 round-off of the sums), so no platoon got another's params or key (the
    test scenarios have no noise: there the params decide)."""
    from jaxplatoon import evaluation

    key, pc = jax.random.key(3), jp.PlatoonConfig()
    suite = evaluation.scenario_suite()
    ev = evaluation.evaluate_controllers({"cf": "car_following"}, pc, key, num_platoons=8)["cf"]
    base = jp.make_params(pc)
    _, m = jp.simulate("car_following", base, key, num_platoons=8)
    np.testing.assert_allclose(ev["training scenario"]["mean_return"], m["return"].mean(), 1e-5)
    np.testing.assert_allclose(ev["training scenario"]["mean_headway"], m["mean_headway"].mean())
    keys = jax.random.split(key, len(suite))
    for i, (name, dist) in enumerate(suite.items()):
        _, m = jp.simulate("car_following", jp.scenario_params(base, dist), keys[i : i + 1])
        np.testing.assert_allclose(ev[name]["return"], float(m["return"][0]), rtol=1e-5)
        np.testing.assert_allclose(ev[name]["min_spacing"], m["min_spacing"][0], atol=1e-3)
    returns = [ev[name]["return"] for name in suite]
    assert len(set(returns)) == len(returns)  # four different scenarios


def test_rollout_metrics_on_a_hand_built_trajectory():
    """Every metric against values worked out by hand (n = 3, CAV at 1, tau = 0.3, v* = 15)."""
    p = jp.make_params(jp.PlatoonConfig(n=3, cav=1, barrier="paper"))
    s = jnp.array([[0, 20, 20], [0, 10, 20], [0, 2, 20], [0, 20, 3], [0, 20, 20]], jnp.float32)
    v = jnp.stack([jnp.full(5, 10.0), jnp.full(5, 10.0), jnp.full(5, 13.0)], axis=1)
    traj = jp.Trajectory(
        s=s,
        v=v,
        a=jnp.zeros((4, 3)),
        u=jnp.zeros(4),
        reward=jnp.array([-1.0, -2.0, 0.5, 0.0]),
        terms={},
        extras={
            "infeasible": jnp.array([False, True, True, False]),
            "u_safe": jnp.array([0.0, -1.0, 2.0, 1.0]),
        },
    )
    m = jax.jit(jp.metrics)(traj, p)
    assert not bool(m["collision"])
    np.testing.assert_allclose(m["min_spacing"], [2.0, 3.0])
    np.testing.assert_allclose(m["min_h_cav"], 2.0 - 3.0, rtol=1e-6)  # s_c - tau v_c, t = 2
    assert int(m["steps_h_negative"]) == 1
    np.testing.assert_allclose(m["min_h_followers"], [3.0 - 0.3 * 13.0], rtol=1e-6)
    np.testing.assert_allclose(m["mean_headway"], (1.0 + 0.2 + 2.0 + 2.0) / 4, rtol=1e-6)
    # tail energy 5 * (13 - 15)^2 = 20 over the head's 5 * (10 - 15)^2 = 125
    np.testing.assert_allclose(m["string_stability"], 20.0 / 125.0, rtol=1e-6)
    np.testing.assert_allclose(m["return"], -2.5)
    assert int(m["infeasible"]) == 2
    np.testing.assert_allclose(m["mean_abs_u_safe"], 1.0)
    # round-off below zero is not a violation; beyond H_TOL it is
    near = traj._replace(s=traj.s.at[1, 1].set(3.0 - 0.5 * H_TOL))
    far = traj._replace(s=traj.s.at[1, 1].set(3.0 - 2.0 * H_TOL))
    assert int(jax.jit(jp.metrics)(near, p)["steps_h_negative"]) == 1
    assert int(jax.jit(jp.metrics)(far, p)["steps_h_negative"]) == 2
    crashed = traj._replace(s=traj.s.at[3, 2].set(0.0))
    assert bool(jax.jit(jp.metrics)(crashed, p)["collision"])


def test_the_case_studies_are_defined_once_and_titled_from_their_fields():
    """The evaluation's scenario titles (the keys of eval.json) are computed from the one
    definition of the case studies, and read as the paper's S1 and S2 cases."""
    from jaxplatoon import evaluation, scenarios

    assert list(evaluation.scenario_suite()) == [
        "S1 brake ahead (HDV 1, -4 m/s^2, 2.5 s + 2.5 s)",
        "S1 brake ahead (head, -4 m/s^2, 2.5 s + 2.5 s)",
        "S2 surge behind (HDV 3, +1 m/s^2, 4 s + 4 s)",
        "S2 surge behind (HDV 4, +1 m/s^2, 4 s + 4 s)",
    ]
    d = scenarios.surge_behind(vehicle=4, accel=2.5, t_accel=3.0, t_hold=1.5)
    assert scenarios.describe(d) == "S2 surge behind (HDV 4, +2.5 m/s^2, 3 s + 1.5 s)"


def test_semi_implicit_positions_lag_by_dt_times_the_speed_change():
    """The two position updates, driven by the same accelerations under jit: the speeds are
    equal and each gap differs by dt times the change of its relative speed (SUMO's Euler
    against ours, jaxplatoon.sumo.check), whatever the accelerations."""
    a = jax.random.uniform(jax.random.key(0), (60, 5), minval=-3.0, maxval=3.0)
    s0, v0 = jnp.full(5, 20.0), jnp.full(5, 15.0)

    @functools.partial(jax.jit, static_argnums=0)
    def run(semi):
        def body(c, a_t):
            s, v = jp.euler_step(*c, a_t, 0.1, 30.0, semi)
            return (s, v), None

        return jax.lax.scan(body, (s0, v0), a)[0]

    (s_e, v_e), (s_i, v_i) = run(False), run(True)
    np.testing.assert_array_equal(v_e, v_i)
    rel = lambda v: jnp.concatenate([jnp.zeros(1), v[:-1] - v[1:]])  # noqa: E731
    np.testing.assert_allclose(s_i - s_e, 0.1 * (rel(v_i) - rel(v0)), atol=1e-4)
    with pytest.raises(ValueError, match="position_update must be one of"):
        jp.PlatoonConfig(position_update="ballistic")
