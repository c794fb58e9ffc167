"""PPO-Lagrangian and the test-time shield: the multiplier's rules on hand-built costs,
the Lagrangian loss's gradient against finite differences, training under jit, the
shield's action against the layer applied to PPO's mean, the safety cost, and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import barriers, cli, cost, safety
from jaxplatoon.controllers import as_policy
from jaxplatoon.ppo import TrainConfig, lagrangian, make_trainer, trained_policy
from jaxplatoon.ppo import train as ppo_train
from jaxplatoon.ppo.networks import Actor
from jaxplatoon.rollout import rollout

PAPER = jp.PlatoonConfig(barrier="paper")
SMALL = TrainConfig(
    controller="ppo_lagrangian",
    num_envs=8,
    num_steps=64,
    total_timesteps=8 * 64 * 2,
    update_epochs=1,
    num_minibatches=4,
    platoon=PAPER,
)


def _run_rule(cfg, costs):
    """The multiplier after each hand-built episode cost (one finished episode per update)."""

    @jax.jit
    def scan(state, c):
        def body(st, x):
            st, _ = lagrangian.learn_multiplier(st, x[None], jnp.array([True]), cfg)
            return st, st["multiplier"]

        return jax.lax.scan(body, state, c)

    _, lams = scan(lagrangian.init_state(cfg, 1), jnp.asarray(costs, jnp.float32))
    return np.asarray(lams)


@pytest.mark.parametrize("rule", ["gradient", "pid"])
def test_the_multiplier_rises_over_the_limit_and_falls_to_zero_under_it(rule):
    cfg = SMALL.replace(multiplier=rule, cost_limit=10.0, multiplier_lr=0.05)
    over, under = [30.0] * 20, [0.0] * 200
    lams = _run_rule(cfg, over + under)
    rising, falling = lams[: len(over)], lams[len(over) :]
    # (the PID's derivative term kicks on the first update only: the cost rose from 0)
    assert (np.diff(rising[1:]) >= 0).all() and rising[-1] > rising[0] > 0
    assert (np.diff(falling) <= 1e-7).all()
    assert falling[-1] == 0.0 and (lams >= 0).all()
    if rule == "gradient":  # projected ascent: exactly lr (J_c - d) a step above 0
        np.testing.assert_allclose(np.diff(rising), 0.05 * 20.0, rtol=1e-5)
    # at the limit, the gradient rule holds still
    if rule == "gradient":
        steady = _run_rule(cfg, [10.0] * 5)
        np.testing.assert_allclose(steady, cfg.multiplier_init, rtol=1e-6)


def test_no_finished_episode_leaves_the_multiplier_unchanged():
    st = lagrangian.init_state(SMALL, 4)
    new, j_c = lagrangian.learn_multiplier(
        st, jnp.full((3, 4), 99.0), jnp.zeros((3, 4), bool), SMALL
    )
    assert float(j_c) == 0.0 and float(new["multiplier"]) == float(st["multiplier"])
    done = jnp.zeros((3, 4), bool).at[1, 2].set(True).at[2, 0].set(True)
    costs = jnp.zeros((3, 4)).at[1, 2].set(40.0).at[2, 0].set(20.0)
    _, j_c = lagrangian.learn_multiplier(st, costs, done, SMALL)
    assert float(j_c) == pytest.approx(30.0)  # the mean over the two finished episodes


def test_running_cost_reports_the_episode_and_restarts():
    st = lagrangian.init_state(SMALL, 2)
    st, ep = lagrangian.running_cost(st, jnp.array([1.0, 2.0]), jnp.array([False, False]))
    st, ep = lagrangian.running_cost(st, jnp.array([1.0, 100.0]), jnp.array([False, True]))
    np.testing.assert_array_equal(ep, [0.0, 102.0])
    np.testing.assert_array_equal(st["ep_cost"], [2.0, 0.0])


def _minibatch(cfg):
    """A rollout of the small config and the loss's inputs, the multiplier at 2."""
    c = ppo_train.components(cfg)
    runner = jax.jit(lambda k: ppo_train.init_runner(c, k))(jax.random.key(3))
    runner = runner._replace(lagrange={**runner.lagrange, "multiplier": jnp.float32(2.0)})
    ep = runner.env_params
    runner, traj = jax.lax.scan(
        lambda r, k: ppo_train.env_step(c, r, k, ep),
        runner,
        jax.random.split(jax.random.key(4), 32),
    )
    adv, targets = ppo_train.gae(traj, cfg.gamma, cfg.gae_lambda)
    h = ppo_train.hyper(cfg)
    _, adv, targets, _ = ppo_train._lagrangian_advantage(c, h, runner.lagrange, traj, adv, targets)
    flat = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), (traj, adv, targets))
    return c, runner.agent, flat, ep


def test_the_lagrangian_loss_gradient_matches_finite_differences():
    """The loss (PPO on the Lagrangian's advantage, both critics) against central
    differences along a random direction, in float64."""
    cfg = SMALL
    c, agent, (mb, adv, targets), ep = _minibatch(cfg)
    h = ppo_train.hyper(cfg)
    with jax.enable_x64(True):
        agent64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), agent)
        data = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64) if x.dtype == jnp.float32 else x,
                            (mb, adv, targets))  # fmt: skip

        def loss(a):
            return ppo_train.loss_fn(c, h, a, data[0], data[1], data[2], ep)[0]

        grad = jax.grad(loss)(agent64)
        keys = jax.random.split(jax.random.key(5), len(jax.tree.leaves(agent64)))
        leaves, tree = jax.tree.flatten(agent64)
        d = tree.unflatten(
            [jax.random.normal(k, x.shape, jnp.float64) for k, x in zip(keys, leaves, strict=True)]
        )
        eps = 1e-5
        for part in ("actor", "critic", "cost_critic"):  # each parameter group on its own
            dp = {n: (x if n == part else jax.tree.map(jnp.zeros_like, x)) for n, x in d.items()}
            plus = jax.tree.map(lambda a, b: a + eps * b, agent64, dp)
            minus = jax.tree.map(lambda a, b: a - eps * b, agent64, dp)
            fd = (loss(plus) - loss(minus)) / (2 * eps)
            ad = sum(
                jnp.vdot(g, x)
                for g, x in zip(jax.tree.leaves(grad), jax.tree.leaves(dp), strict=True)
            )
            assert abs(float(ad)) > 1e-6, part  # the part is in the loss
            np.testing.assert_allclose(float(ad), float(fd), rtol=1e-4, err_msg=part)


def test_the_multiplier_weighs_the_cost_advantage():
    adv_r, adv_c = jnp.array([1.0, -1.0, 0.5]), jnp.array([2.0, 0.0, -1.0])
    np.testing.assert_array_equal(lagrangian.combined_advantage(adv_r, adv_c, 0.0), adv_r)
    np.testing.assert_allclose(
        lagrangian.combined_advantage(adv_r, adv_c, 3.0), (adv_r - 3.0 * adv_c) / 4.0
    )


def test_training_learns_the_multiplier_from_the_rollouts_episode_costs():
    cfg = SMALL.replace(num_steps=256, total_timesteps=8 * 256 * 2, multiplier_lr=0.01)
    init, update = make_trainer(cfg)
    runner = jax.jit(init)(jax.random.key(0))
    assert "cost_critic" in runner.agent and float(runner.lagrange["multiplier"]) == pytest.approx(
        0.001
    )
    update = jax.jit(update)
    lam = float(runner.lagrange["multiplier"])
    for _ in range(2):
        runner, m = update(runner)
        assert np.isfinite(float(m["cost_value_loss"])) and float(m["cost"]) >= 0
        expected = max(0.0, lam + 0.01 * (float(m["episode_cost"]) - cfg.cost_limit))
        if float(m["episodes"]) == 0:
            expected = lam
        assert float(m["multiplier"]) == pytest.approx(expected, rel=1e-5, abs=1e-6)
        lam = float(runner.lagrange["multiplier"])
    # the other controllers' runners carry no multiplier and no cost critic
    plain = jax.jit(make_trainer(cfg.replace(controller="ppo"))[0])(jax.random.key(0))
    assert plain.lagrange == {} and "cost_critic" not in plain.agent
    for name in ("actor", "critic"):  # the cost critic has a key of its own
        for a, b in zip(
            jax.tree.leaves(plain.agent[name]), jax.tree.leaves(runner.agent[name]), strict=True
        ):
            assert a.shape == b.shape


def test_the_shields_action_is_the_layer_applied_to_ppos_mean():
    cfg = TrainConfig(controller="ppo", estimator="learned", platoon=PAPER, num_envs=4,
                      num_steps=16, total_timesteps=64, num_minibatches=2)  # fmt: skip
    runner = jax.jit(make_trainer(cfg)[0])(jax.random.key(1))
    shield = cfg.shield()
    assert (shield.controller, shield.estimator_kind, shield.has_layer) == (
        "ppo_shielded", "learned", True,
    )  # fmt: skip
    assert TrainConfig(controller="ppo", platoon=PAPER).shield().estimator_kind == "nominal"
    policy = trained_policy(runner, shield)
    plain = trained_policy(runner, cfg)
    p = jp.make_params(PAPER)
    eq = jp.equilibrium(p)
    c = ppo_train.components(shield)
    for st in (eq, eq.replace(s=eq.s.at[2].set(4.0))):  # free, and the CAV row binding
        obs = jp.observation(st, p)
        u, _ = jax.jit(policy)(None, obs, st, p)
        mu, _ = plain(None, obs, st, p)
        f_hat = c.estimator.predict(runner.si_state, st, p)
        want, _ = safety.safe_action(runner.agent["cbf"], Actor().apply(runner.agent["actor"], obs,
                                     p.a_min, p.a_max), st, f_hat, p, "exact")  # fmt: skip
        np.testing.assert_allclose(float(u), float(want), atol=1e-4)
    assert float(u) < float(mu) - 1.0  # 4 m behind its leader the shield brakes, PPO not
    with pytest.raises(ValueError, match="not trained: it shields the actor of a ppo run"):
        make_trainer(shield)
    with pytest.raises(ValueError, match="a shield reads a run of"):
        TrainConfig(controller="safe_rl").shield()


def test_the_cost_counts_violated_barriers_and_charges_a_collision():
    p = jp.make_params(PAPER)
    eq = jp.equilibrium(p)
    assert float(cost.step_cost(eq.s, eq.v, False, p)) == 0.0
    close = eq.s.at[2].set(1.0)  # h_c = 1 - 0.3 v_c < 0
    assert float(cost.step_cost(close, eq.v, False, p)) == 1.0
    assert float(cost.step_cost(close, eq.v, True, p)) == 1.0 + p.reward.collision_penalty
    # a follower's reduced-order CBF, h_j = s_j - s_c - tau (v_j - v_c), below 0
    fast = eq.v.at[3].set(eq.v[3] + 40.0)
    assert (
        bool(cost.violated(eq.s, fast, p)) and float(barriers.barrier_values(eq.s, fast, p)[0]) > 0
    )


def test_an_episodes_cost_is_its_violations_to_the_collision_and_the_penalty():
    """The rollout metric against NumPy on the trajectory, in a case that collides."""
    p = jp.scenario_params(jp.make_params(PAPER), jp.brake_ahead(vehicle=1, decel=5.0))
    traj = rollout(as_policy("zero"), jax.random.key(0), p, 200)
    from jaxplatoon.rollout import metrics

    m = metrics(traj, p)
    s, v = np.asarray(traj.s[1:]), np.asarray(traj.v[1:])
    viol = np.array([bool(cost.violated(a, b, p)) for a, b in zip(s, v, strict=True)])
    hit = (s[:, 1:] <= 0).any(axis=1)
    assert hit.any()  # the zero-acceleration CAV runs into the braking HDV 1
    first = int(np.argmax(hit))
    want = viol[: first + 1].sum() + float(p.reward.collision_penalty)
    assert float(m["cost"]) == pytest.approx(want)


@pytest.mark.parametrize(
    "field,value",
    [("cost_limit", -1.0), ("cost_limit", float("nan")), ("multiplier_lr", 0.0),
     ("multiplier_lr", float("inf")), ("multiplier_init", -0.1), ("multiplier", "adam"),
     ("pid_gains", (0.1, -1.0, 0.0))],
)  # fmt: skip
def test_bad_multiplier_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"TrainConfig.{field} must be"):
        SMALL.replace(**{field: value})


def test_cli_bad_cost_limits_and_rates_exit_2_with_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for args in (
        ["train", "--controller", "ppo_lagrangian", "--cost-limit", "-1"],
        ["train", "--controller", "ppo_lagrangian", "--multiplier-lr", "0"],
        ["train", "--controller", "ppo_lagrangian", "--multiplier", "adam"],
        ["train", "--controller", "ppo_shielded"],
        ["evaluate", "--controller", "ppo_shielded"],
    ):
        try:
            code = cli.main(args)
        except SystemExit as e:
            code = e.code
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1, (args, err)
    assert not any(tmp_path.iterdir())


def test_a_sweep_varies_the_cost_limit_and_the_rate_in_one_program():
    """Swept ``cost_limit`` and ``multiplier_lr`` are each member's own (runner Hyper data):
    one compiled update, each member's multiplier by its own rule, as trained alone."""
    from jaxplatoon.ppo.sweep import Sweep, make_sweep_trainer

    cfg = SMALL.replace(num_steps=256, total_timesteps=8 * 256 * 2)
    grid = (("cost_limit", (0.0, 500.0)), ("multiplier_lr", (0.01, 0.1)))
    sweep = Sweep(cfg, grid, seeds=(0,))
    init, update = make_sweep_trainer(sweep)
    runner, m = jax.jit(update)(jax.jit(init)())
    for j, member in enumerate(sweep.members()):
        j_c = float(m["episode_cost"][j])
        assert float(m["episodes"][j]) > 0
        want = max(0.0, 0.001 + member["multiplier_lr"] * (j_c - member["cost_limit"]))
        assert float(m["multiplier"][j]) == pytest.approx(want, rel=1e-5, abs=1e-6), member
    assert float(m["multiplier"].max()) > 0 and float(m["multiplier"].min()) == 0.0
