"""How PPO is coupled to the safety layer (``TrainConfig.coupling``): what each coupling
stores, the ratio before the first step, the correction penalty's gradient, the layer's
diagnostics on states whose active rows are known, and the reward presets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import cbf, env, safety
from jaxplatoon.config import (
    REWARD_PRESETS,
    PlatoonConfig,
    RewardConfig,
    config_from_dict,
    config_to_dict,
)
from jaxplatoon.ppo import TrainConfig
from jaxplatoon.ppo import train as ppo_train
from jaxplatoon.ppo.diagnostics import diagnostics
from jaxplatoon.ppo.sweep import Sweep, make_sweep_trainer, member_hyper

# big exploration noise and the exact layer: the QP moves many samples
TINY = TrainConfig(
    num_envs=8,
    num_steps=32,
    total_timesteps=8 * 32 * 2,
    update_epochs=1,
    num_minibatches=2,
    qp_method="exact",
    init_log_std=1.0,
    updates_per_chunk=1,
)
COUPLINGS = ("consistent", "authors", "mean_penalty", "mean_penalty_actor", "reward_penalty")


def _crowded_runner(c, key):
    """A fresh runner whose followers start close behind the CAV and faster (14-15 m,
    17-17.5 m/s: their CBFs violated), so that the layer acts on most samples."""
    runner = ppo_train.init_runner(c, key)
    st = runner.env_state
    s = st.s.at[:, 3].set(15.0).at[:, 4].set(14.0)
    v = st.v.at[:, 3].set(17.0).at[:, 4].set(17.5)
    st = st.replace(s=s, v=v)
    obs = jax.vmap(env.observation, in_axes=(0, None))(st, runner.env_params)
    return runner._replace(env_state=st, obs=obs)


def test_authors_coupling_stores_the_executed_action_with_the_clipped_samples_log_prob():
    """Their ppo_agent.py: ``a = clamp(dist.rsample())``, ``logp = dist.log_prob(a)``, then
    ``a = a + safeLayer(a)`` is what is stored. Same key, same noise: the authors' stored
    action is the layer applied to the consistent coupling's clipped sample."""
    cs = ppo_train.components(TINY)
    ca = ppo_train.components(TINY.replace(coupling="authors"))
    runner = jax.jit(lambda k: _crowded_runner(cs, k))(jax.random.key(0))
    key = jax.random.key(1)
    _, t_cons = jax.jit(lambda r, k: ppo_train.env_step(cs, r, k))(runner, key)
    _, t_auth = jax.jit(lambda r, k: ppo_train.env_step(ca, r, k))(runner, key)
    p = runner.env_params
    a = np.clip(np.asarray(t_cons.action), p.a_min, p.a_max)  # the clipped sample
    sigma = float(np.exp(runner.agent["log_std"]))

    def layer(u, s, v, f_hat):
        st = env.EnvState(s=s, v=v, t=jnp.int32(0))
        return cs.safe_action(runner.agent["cbf"], u, st, f_hat, p)[0]

    def mean_s(obs, s, v, f_hat):
        return ppo_train.policy_mean(runner.agent, obs, s, v, f_hat, p, cs.safe_action)[1]

    executed = jax.vmap(layer)(jnp.asarray(a), t_cons.s, t_cons.v, t_cons.f_hat)
    mu_s = jax.vmap(mean_s)(t_cons.obs, t_cons.s, t_cons.v, t_cons.f_hat)
    np.testing.assert_allclose(np.asarray(t_auth.action), np.asarray(executed), atol=1e-5)
    want_logp = jax.scipy.stats.norm.logpdf(jnp.asarray(a), mu_s, sigma)
    np.testing.assert_allclose(np.asarray(t_auth.logp), np.asarray(want_logp), atol=1e-5)
    # the consistent coupling stores the sample itself and its own log-prob
    want_cons = jax.scipy.stats.norm.logpdf(t_cons.action, mu_s, sigma)
    np.testing.assert_allclose(np.asarray(t_cons.logp), np.asarray(want_cons), atol=1e-5)
    moved = np.abs(np.asarray(t_auth.action) - a) > 1e-3
    assert moved.any(), "the layer moved no sample: the test would show nothing"


def test_the_ratio_is_one_before_the_first_step_for_every_consistent_coupling():
    """Every coupling as a member of one sweep (one program): the update's first ratio is
    exactly 1 for consistent, both mean penalties and reward_penalty; the authors'
    estimator is biased wherever the layer moved the sample."""
    sweep = Sweep(
        TINY,
        seeds=(0,),
        point_list=tuple((("coupling", c), ("correction_weight", 1.0)) for c in COUPLINGS),
    )
    h, axes = member_hyper(sweep)
    np.testing.assert_array_equal(np.asarray(h.store_executed), [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(h.correction_loss), [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(np.asarray(h.correction_loss_actor), [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(np.asarray(h.correction_reward), [0, 0, 0, 0, 1])
    assert axes.lr is None and axes.store_executed == 0
    init, update = make_sweep_trainer(sweep)
    _, m = jax.jit(update)(jax.jit(init)())
    dev = np.asarray(m["ratio_first_max_dev"])
    for i, c in enumerate(COUPLINGS):
        if c == "authors":
            assert dev[i] > 1e-2, dev
        else:
            assert dev[i] <= 1e-5, (c, dev)
    assert np.all(np.asarray(m["mean_abs_u_safe"]) > 1e-3)  # the layer acted


def test_the_correction_penalty_gradient_reaches_the_actor():
    """d/d(bias) of E[(mu_s - mu)^2] through the layer against central finite differences
    (float64), on states where the CAV CBF binds (mu_s = const, so the penalty pulls mu
    towards it) and where a follower CBF binds (soft: mu_s moves with mu)."""
    with jax.enable_x64(True):
        p = jp.make_params(jp.PlatoonConfig(barrier="paper"))
        eq = jp.equilibrium(p)
        states = [
            eq.replace(s=eq.s.at[2].set(4.0)),  # the CAV too close: its CBF binds
            eq.replace(s=eq.s.at[3].set(3.0), v=eq.v.at[3].set(18.0)),  # HDV 3 closes in
        ]
        c = ppo_train.components(TINY.replace(qp_method="exact"))
        agent = jax.jit(lambda k: ppo_train.init_runner(c, k))(jax.random.key(0)).agent
        agent = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), agent)
        f_hat = jnp.zeros(5, jnp.float64)
        bias = agent["actor"]["params"]["Dense_2"]["bias"]

        def penalty(b, st):
            ag = {**agent, "actor": {"params": {**agent["actor"]["params"]}}}
            ag["actor"]["params"]["Dense_2"] = {**agent["actor"]["params"]["Dense_2"], "bias": b}
            obs = env.observation(st, p)
            mu, mu_s = ppo_train.policy_mean(ag, obs, st.s, st.v, f_hat, p, c.safe_action)
            return (mu_s - mu) ** 2

        for st in states:
            st = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if x.ndim else x, st)
            g = float(jax.grad(penalty)(bias, st)[0])
            eps = 1e-5
            fd = float((penalty(bias + eps, st) - penalty(bias - eps, st)) / (2 * eps))
            assert abs(g) > 1e-3, g  # the penalty acts on the actor here
            np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-8)


def test_the_actor_only_penalty_reaches_the_actor_and_not_the_gains():
    """mean_penalty_actor: the same E[(mu_s - mu)^2] (its closed-form pass equals the
    layer's IPM answer), with a gradient that reaches the actor (against central finite
    differences on the output bias) and is exactly zero on theta_cbf, where the plain
    penalty's is not."""
    cfg = TINY.replace(qp_method="ipm")
    c = ppo_train.components(cfg)
    runner = jax.jit(lambda k: _crowded_runner(c, k))(jax.random.key(6))
    _, tr = jax.jit(lambda r, k: ppo_train.env_step(c, r, k))(runner, jax.random.key(7))
    h = ppo_train.hyper(cfg)
    p = runner.env_params

    def penalties(agent):
        mu, mu_s = jax.vmap(
            lambda o, s, v, f: ppo_train.policy_mean(agent, o, s, v, f, p, c.safe_action)
        )(tr.obs, tr.s, tr.v, tr.f_hat)
        fixed = ppo_train._actor_penalty(c, h, agent, mu, tr, p)
        return fixed, jnp.mean((mu_s - mu) ** 2)

    fixed, full = jax.jit(penalties)(runner.agent)
    assert float(full) > 1e-2  # the layer corrects these means
    np.testing.assert_allclose(float(fixed), float(full), rtol=1e-4)
    g = jax.jit(jax.grad(lambda a: penalties(a)[0]))(runner.agent)
    g_full = jax.jit(jax.grad(lambda a: penalties(a)[1]))(runner.agent)
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g["cbf"]))
    assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g_full["cbf"])) > 1e-4
    bias = np.asarray(g["actor"]["params"]["Dense_2"]["bias"])
    assert np.abs(bias).max() > 1e-4

    def at_bias(b):
        ag = {**runner.agent, "actor": {"params": {**runner.agent["actor"]["params"]}}}
        ag["actor"]["params"]["Dense_2"] = {**runner.agent["actor"]["params"]["Dense_2"], "bias": b}
        return penalties(ag)[0]

    b0 = runner.agent["actor"]["params"]["Dense_2"]["bias"]
    eps = 1e-2
    fd = (at_bias(b0 + eps) - at_bias(b0 - eps)) / (2 * eps)
    np.testing.assert_allclose(bias[0], float(fd), rtol=2e-2, atol=1e-4)


def test_the_mean_penalty_enters_the_loss_with_its_weight():
    """loss(mean_penalty, w) - loss(consistent) = w E[(mu_s - mu)^2] on the same batch."""
    c = ppo_train.components(TINY)
    runner = jax.jit(lambda k: _crowded_runner(c, k))(jax.random.key(2))
    _, tr = jax.jit(lambda r, k: ppo_train.env_step(c, r, k))(runner, jax.random.key(3))
    adv = jnp.linspace(-1.0, 1.0, tr.reward.shape[0])
    base_h = ppo_train.hyper(TINY)
    pen_h = ppo_train.hyper(TINY.replace(coupling="mean_penalty", correction_weight=2.5))
    l0, aux0 = ppo_train.loss_fn(c, base_h, runner.agent, tr, adv, adv, runner.env_params)
    l1, _ = ppo_train.loss_fn(c, pen_h, runner.agent, tr, adv, adv, runner.env_params)
    assert float(aux0["correction_penalty"]) > 1e-3
    np.testing.assert_allclose(float(l1 - l0), 2.5 * float(aux0["correction_penalty"]), rtol=1e-5)


def test_the_reward_penalty_costs_learning_reward_only():
    """reward_penalty subtracts w (u - a)^2 from the learning reward; the logged raw reward
    (the episode return) is the environment's."""
    c0 = ppo_train.components(TINY)
    c1 = ppo_train.components(TINY.replace(coupling="reward_penalty", correction_weight=2.0))
    runner = jax.jit(lambda k: _crowded_runner(c0, k))(jax.random.key(4))
    key = jax.random.key(5)
    _, t0 = jax.jit(lambda r, k: ppo_train.env_step(c0, r, k))(runner, key)
    _, t1 = jax.jit(lambda r, k: ppo_train.env_step(c1, r, k))(runner, key)
    np.testing.assert_array_equal(np.asarray(t0.raw_reward), np.asarray(t1.raw_reward))
    want = (t0.raw_reward - 2.0 * t0.u_safe**2) * TINY.reward_scale
    np.testing.assert_allclose(np.asarray(t1.reward), np.asarray(want), rtol=1e-5, atol=1e-7)
    assert float(jnp.abs(t0.u_safe).max()) > 1e-3


def test_active_rows_on_hand_built_states():
    """The rows that bind are the ones built to bind: the CAV CBF when the CAV is too close
    and commands +3; a follower CBF when that follower closes in; the lower actuator bound
    and both follower CBFs for a command of -8 at equilibrium; nothing for +0.5 there; and
    without a layer only the actuator rows."""
    p = jp.make_params(jp.PlatoonConfig(barrier="paper"))
    eq = jp.equilibrium(p)
    k = cbf.gains(cbf.init_cbf_params(2), p.dt)
    names = safety.row_names(p.n, p.cav)
    assert names == ("cav", "follower_3", "follower_4", "feasibility", "upper", "lower")
    cases = [
        (eq.replace(s=eq.s.at[2].set(5.0)), 3.0, {"cav"}),
        # h_4 = -5.3 m: the slack takes the rest, u = 0.3 * 6.3 / 1.09 = 1.73 < a_max
        (eq.replace(s=eq.s.at[4].set(15.0), v=eq.v.at[4].set(16.0)), 0.0, {"follower_4"}),
        # braking at equilibrium violates both follower CBFs (h_j = 0 there); u = a_min
        (eq, -8.0, {"lower", "follower_3", "follower_4"}),
        (eq, 0.5, set()),
    ]
    for st, u, want in cases:
        _, info = safety.safety_filter(u, st, jnp.zeros(5), k, p, method="exact")
        got = {n for n, a in zip(names, np.asarray(safety.active_rows(info)), strict=True) if a}
        assert got == want, (u, got, want)
    _, info = safety.no_safety_layer(None, 7.0, eq, None, p)
    got = {n for n, a in zip(names, np.asarray(safety.active_rows(info)), strict=True) if a}
    assert got == {"upper"}


def test_diagnostics_of_a_hand_built_rollout():
    """:func:`jaxplatoon.ppo.diagnostics.diagnostics` on a (T=2, B=2) rollout with known values."""
    c = ppo_train.components(TINY)
    agent = jax.jit(lambda k: ppo_train.init_runner(c, k))(jax.random.key(0)).agent
    nrow = 6
    active = np.zeros((2, 2, nrow), bool)
    active[0, 0, 0] = True  # the CAV row on 1 of 4 steps
    active[:, :, 2] = True  # follower 4 on every step
    s = np.full((2, 2, 5), 20.0, np.float32)
    s[..., 2] = [[10.0, 12.0], [14.0, 16.0]]  # mean 13
    tr = dict(
        mean_correction=jnp.asarray([[1.0, -3.0], [0.0, 2.0]]),  # mean |.| = 1.5
        u_safe=jnp.asarray([[0.5, 0.5], [-0.5, -0.5]]),
        active=jnp.asarray(active),
        s=jnp.asarray(s),
    )
    d = diagnostics(c, type("T", (), tr), agent)
    np.testing.assert_allclose(float(d["correction_mean"]), 1.5)
    np.testing.assert_allclose(float(d["mean_abs_u_safe"]), 0.5)
    np.testing.assert_allclose(float(d["active_cav"]), 0.25)
    np.testing.assert_allclose(float(d["active_follower_4"]), 1.0)
    np.testing.assert_allclose(float(d["active_follower_3"]), 0.0)
    np.testing.assert_allclose(float(d["mean_spacing_2"]), 13.0)
    np.testing.assert_allclose(float(d["mean_spacing_3"]), 20.0)
    for key in ("k_3", "k_4"):
        np.testing.assert_allclose(float(d[key]), 1.0, rtol=1e-5)  # the initial gains
    # the robust barrier's (the default) CAV row starts at 1/dt, its shield form
    np.testing.assert_allclose(float(d["k_cav"]), 10.0, rtol=1e-5)
    np.testing.assert_allclose(float(d["k_feas"]), 10.0, rtol=1e-5)
    obs0 = jnp.zeros(9)
    want = ppo_train.Actor().apply(agent["actor"], obs0, -5.0, 5.0)
    np.testing.assert_allclose(float(d["mu_eq"]), float(want), rtol=1e-6)


def test_the_authors_reward_preset():
    """Stability over the CAV and HDV 3 only, follower TTC terms 0.5 and 0.1, no collision
    penalty, and a collision does not end the episode (``collided`` still says it)."""
    pc = PlatoonConfig(reward=REWARD_PRESETS["authors"])
    p, q = env.make_params(pc), env.make_params(PlatoonConfig())
    eq = jp.equilibrium(p)
    st = eq.replace(v=eq.v.at[4].set(18.0))  # only HDV 4 deviates
    assert float(env.reward_terms(st, p)["stability"]) == 0.0
    assert float(env.reward_terms(st, q)["stability"]) == pytest.approx(-9.0)
    crash = eq.replace(s=eq.s.at[3].set(0.05), v=eq.v.at[3].set(17.0))
    for params, terminated, penalty in ((p, False, 0.0), (q, True, -100.0)):
        _, _, r, term, trunc, info = env.step_env(jax.random.key(0), crash, 0.0, params)
        assert bool(info["collided"]) and bool(term) == terminated and not bool(trunc)
        assert float(info["collision"]) == penalty
    with pytest.raises(ValueError, match="stability_followers"):
        RewardConfig(stability_followers=-1)


def test_old_config_files_read_as_the_consistent_coupling():
    """A config.json written before ``coupling`` existed was trained with the consistent
    coupling, whatever today's default is."""
    doc = config_to_dict(TINY.replace(coupling="reward_penalty"))
    del doc["coupling"], doc["correction_weight"]
    old = config_from_dict(TrainConfig, doc)
    assert old.coupling == "consistent"
    with pytest.raises(ValueError, match="coupling"):
        TrainConfig(coupling="biased")


def test_without_termination_a_collision_is_counted_once_and_kept_from_si():
    """With the authors' reward a collision does not end the episode: the trainer counts
    the step on which it begins (``collided``), not the steps the platoon stays crashed,
    and neither of them is given to the identification."""
    cfg = TINY.replace(platoon=PlatoonConfig(reward=REWARD_PRESETS["authors"]))
    c = ppo_train.components(cfg)
    runner = jax.jit(lambda k: ppo_train.init_runner(c, k))(jax.random.key(0))
    st = runner.env_state
    st = st.replace(s=st.s.at[0, 4].set(0.05), v=st.v.at[0, 4].set(18.0))  # platoon 0 crashes
    runner = runner._replace(env_state=st)
    step = jax.jit(lambda r, k: ppo_train.env_step(c, r, k))
    r1, t1 = step(runner, jax.random.key(1))
    r2, t2 = step(r1, jax.random.key(2))
    assert bool(t1.collided[0]) and not bool(t1.terminated[0])
    assert float(r1.env_state.s[0, 4]) <= 0.0  # still crashed: no reset
    assert not bool(t2.collided[0]) and not np.any(np.asarray(t1.collided[1:]))
    # shared learned SI, one replay per HDV position: 2 steps x 8 platoons, less platoon
    # 0's two steps (the crash and the crashed state)
    np.testing.assert_array_equal(np.asarray(r2.si_state.replay.count), [14, 14, 14])
