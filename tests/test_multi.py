"""Several CAVs in one platoon (jaxplatoon.subplatoons, jaxplatoon.multi): bad CAV
positions, the equilibrium, each CAV's layer against the one-CAV layer on its own
sub-platoon (and the paper's layer where there is one CAV), every CAV's robust safe set
invariant for any braking of the cars ahead within the bound (hypothesis, through the
simulator's transition), one SI model per identified driver, and multi-agent PPO trained
through the CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxplatoon as jp
from jaxplatoon import barriers, cli, env, safety, si, subplatoons
from jaxplatoon.controllers import car_following
from jaxplatoon.multi import layer
from jaxplatoon.scenarios import Profile

TEN = jp.PlatoonConfig(n=10, cavs=(2, 5, 8))
ACTIONS = {m: safety.make_safe_action(m) for m in ("ipm", "exact")}


@pytest.mark.parametrize(
    "cavs, what",
    [
        ((0, 3), "without the head"),
        ((3, 3), "no duplicates"),
        ((2, 12), "in [1, n-1] = [1, 9]"),
        ((5, 2), "sorted"),
        ((2.0, 5), "integer"),
    ],
)
def test_bad_cav_positions_name_the_problem_in_one_line_and_exit_2(cavs, what, capsys):
    with pytest.raises(ValueError, match="PlatoonConfig.cavs") as err:
        jp.PlatoonConfig(n=10, cavs=cavs)
    assert what in str(err.value) and "\n" not in str(err.value)
    arg = ",".join(str(c) for c in cavs)
    try:  # an argument argparse refuses exits from the parser, a bad config from main
        code = cli.main(["train", "--platoon-length", "10", "--cavs", arg, "--run-dir", "/none"])
    except SystemExit as exit:
        code = exit.code
    line = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in line and line.startswith("jaxplatoon")


def test_one_cav_is_the_paper_platoon_and_several_have_their_own_sub_platoons():
    assert jp.PlatoonConfig(cavs=(2,)) == jp.PlatoonConfig()
    assert TEN.cav == 2 and TEN.cav_positions == (2, 5, 8)
    assert TEN.sub_platoons == ((1, 5), (4, 8), (7, 10))
    lay = subplatoons.layout(10, (2, 5, 8))
    assert lay.size == 4 and lay.valid.sum(axis=1).tolist() == [4, 4, 3]
    # one model per identified driver: every CAV's leader (an HDV) and its own followers
    assert si.positions(10, (2, 5, 8)) == (1, 3, 4, 6, 7, 9)
    assert si.positions(10, (2, 3, 8)) == (1, 4, 5, 6, 7, 9)  # CAV 3's leader is a CAV
    assert si.positions(5, 2) == (1, 3, 4)


def _random_states(key, n, count):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    s = jnp.clip(20.0 + 8.0 * jax.random.normal(k1, (count, n)), 0.5, None)
    v = jnp.clip(15.0 + 4.0 * jax.random.normal(k2, (count, n)), 0.0, 30.0)
    return s, v, jax.random.normal(k3, (count, n)), 6.0 * jax.random.normal(k4, (count, 3))


@pytest.mark.parametrize("method, barrier", [("ipm", "robust"), ("exact", "paper")])
def test_each_cav_layer_is_the_one_cav_layer_on_its_own_sub_platoon(method, barrier):
    """The padded views change nothing: each CAV's executed action (to float round-off:
    the batched solve's kernels differ with the number of rows), CBF values and the
    margins of its real rows equal the one-CAV layer's on its sub-platoon alone."""
    pc = TEN.replace(barrier=barrier)
    p, act = env.make_params(pc), ACTIONS[method]
    theta = layer.initial_theta(p)
    s, v, f, u = _random_states(jax.random.key(1), pc.n, 64)

    def multi(s, v, f, u):
        return layer.cav_actions(act, theta, u, jp.EnvState(s=s, v=v, t=jnp.int32(0)), f, p)

    got, info = jax.jit(jax.vmap(multi))(s, v, f, u)
    lay = subplatoons.layout(pc.n, pc.cavs)
    for k, (first, end) in enumerate(pc.sub_platoons):
        m = end - first
        alone = env.make_params(pc.replace(n=m, cavs=(), cav=1))
        th = theta.replace(raw_followers=theta.raw_followers[: m - 2])

        def one(s, v, f, u, th=th, alone=alone):
            return act(th, u, jp.EnvState(s=s, v=v, t=jnp.int32(0)), f, alone)

        sl = slice(first, end)
        want, w_info = jax.jit(jax.vmap(one))(s[:, sl], v[:, sl], f[:, sl], u[:, k])
        np.testing.assert_allclose(got[:, k], want, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(info.h_cav[:, k], w_info.h_cav)
        rows = [0, *range(1, m - 1), -3, -2, -1]  # the CAV's, its followers', the hard ones
        np.testing.assert_allclose(
            np.asarray(info.margins[:, k])[:, rows], w_info.margins, rtol=1e-5, atol=1e-4
        )
        padded = np.asarray(info.margins[:, k, m - 1 : lay.size - 1])  # never binds
        assert padded.size == 0 or float(padded.min()) > 100.0


def test_with_one_cav_the_view_is_the_papers_layer_exactly():
    """The view machinery on a one-CAV platoon (the paper's: CAV 2 of 5) gives the paper's
    layer bit for bit: the view from the CAV's leader on is all the layer reads."""
    p = env.make_params(jp.PlatoonConfig())
    theta = safety.initial_theta(p)
    s, v, f, u = _random_states(jax.random.key(2), 5, 64)
    for act in ACTIONS.values():

        def view(s, v, f, u, act=act):
            st = jp.EnvState(s=s, v=v, t=jnp.int32(0))
            return layer.cav_actions(act, theta, u[:1], st, f, p.replace(cavs=(2,)))[0][0]

        def paper(s, v, f, u, act=act):
            return act(theta, u[0], jp.EnvState(s=s, v=v, t=jnp.int32(0)), f, p)[0]

        np.testing.assert_array_equal(
            jax.jit(jax.vmap(view))(s, v, f, u), jax.jit(jax.vmap(paper))(s, v, f, u)
        )


def test_a_platoon_whose_cavs_are_at_equilibrium_stays_there():
    """20 vehicles, CAVs 3, 9 and 15: car-following commands through every CAV's layer
    from the equilibrium, no noise: 300 steps later every spacing and speed is where it
    was, no layer corrected anything and every reward is the equilibrium's."""
    pc = jp.PlatoonConfig(n=20, cavs=(3, 9, 15), head_noise_std=0.0)
    p = env.make_params(pc)
    theta = layer.initial_theta(p)
    est = si.make("oracle", pc)

    def body(state, k):
        u, _ = car_following(k, None, state, p)
        u_safe, info = layer.cav_actions(
            ACTIONS["ipm"], theta, u, state, est.predict(None, state, p), p
        )
        _, nxt, reward, term, _, _ = env.step_env(k, state, u_safe, p)
        return nxt, (jnp.max(jnp.abs(u_safe - u)), reward, term)

    eq = env.equilibrium(p)
    last, (corr, reward, term) = jax.jit(
        lambda: jax.lax.scan(body, eq, jax.random.split(jax.random.key(0), 300))
    )()
    np.testing.assert_allclose(last.s, eq.s, atol=1e-5)
    np.testing.assert_allclose(last.v, eq.v, atol=1e-5)
    assert float(jnp.max(corr)) < 1e-4 and not bool(jnp.any(term))
    assert reward.shape == (300, 3)
    np.testing.assert_allclose(reward, np.broadcast_to(reward[0], reward.shape), atol=1e-5)


SETTINGS = settings(
    max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
TOL = 1e-3  # m, float32 round-off of h_r


def _floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, width=32)


@pytest.fixture(scope="module")
def one_step():
    """Every CAV's robust layer at a 10-vehicle state, then the simulator's transition with
    every HDV (the head too) overridden to its own acceleration within [-b_lead, a_max + 5]."""
    p = env.make_params(TEN.replace(barrier="robust"))
    lay = subplatoons.layout(p.n, p.cavs)
    one = subplatoons.view_params(p, lay.size)

    def run(s, v, u_rl, shares, b_lead):
        q = p.replace(b_lead=b_lead)
        state = jp.EnvState(s=s, v=v, t=jnp.int32(0))
        u, info = layer.cav_actions(ACTIONS["ipm"], layer.initial_theta(q), u_rl, state,
                                    jnp.zeros(p.n), q)  # fmt: skip
        hdv = ~np.isin(np.arange(p.n), p.cavs)
        a = -b_lead + shares * (b_lead + q.a_max + 5.0)
        nxt, _ = env.transition(state, u, 0.0, q.replace(disturbance=Profile(
            jnp.asarray(hdv), a[:, None], 1000)))  # fmt: skip
        s_v, v_v, _ = subplatoons.view(nxt.s, nxt.v, nxt.v, lay)
        h_next = jax.vmap(lambda s, v: barriers.robust_h(s, v, one.replace(b_lead=b_lead)))(
            s_v, v_v
        )
        return info.h_cav, h_next, info.infeasible

    return jax.jit(run)


@given(
    st.lists(_floats(0.5, 90.0), min_size=10, max_size=10),
    st.lists(_floats(0.0, 30.0), min_size=10, max_size=10),
    st.lists(_floats(-50.0, 50.0), min_size=3, max_size=3),
    st.lists(_floats(0.0, 1.0), min_size=10, max_size=10),
    st.sampled_from([5.0, 6.0, 8.0]),
)
@SETTINGS
def test_every_cavs_robust_safe_set_is_invariant_whatever_the_cars_ahead_do(
    one_step, s, v, u_rl, shares, b_lead
):
    """From inside its safe set (h_r >= 0) each CAV stays inside after one step, for any
    acceleration of every HDV with braking within b_lead (the CAV ahead brakes at most at
    a_min = -5 >= -b_lead), and braking is always feasible."""
    f = np.float32
    h, h_next, infeasible = one_step(
        jnp.asarray(s, f), jnp.asarray(v, f), jnp.asarray(u_rl, f), jnp.asarray(shares, f),
        f(b_lead),
    )  # fmt: skip
    assert not bool(jnp.any(infeasible))
    inside = np.asarray(h) >= 0
    assert np.all(np.asarray(h_next)[inside] >= -TOL), (h, h_next)


def test_multi_agent_ppo_trains_through_the_cli_and_resumes_from_its_files(tmp_path, capsys):
    """``train --platoon-length 10 --cavs 2,5,8``: a shared actor over three CAVs, one SI
    model per identified driver, a complete run directory with the evaluation beside
    car-following CAVs; its checkpoint restores exactly."""
    from jaxplatoon.ppo.checkpoint import load_run

    run = tmp_path / "three"
    args = ["train", "--platoon-length", "10", "--cavs", "2,5,8", "--num-envs", "4",
            "--num-steps", "16", "--total-timesteps", "128", "--num-minibatches", "2",
            "--update-epochs", "1", "--updates-per-chunk", "1", "--qp", "exact",
            "--run-dir", str(run), "--no-tensorboard"]  # fmt: skip
    assert cli.main(args) == 0
    assert (run / "status.json").exists()
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(np.isfinite(r["policy_loss"]) for r in rows)
    assert {"mean_return_cav_2", "mean_return_cav_5", "mean_return_cav_8"} <= set(rows[0])
    ev = json.loads((run / "eval.json").read_text())
    assert set(ev) == {"safe_rl_si", "car_following"}
    cases = set(ev["safe_rl_si"]) - {"training scenario"}
    assert "HDV 4 brakes ahead of CAV 5" in cases and "HDV 9 surges behind CAV 8" in cases
    assert len(ev["safe_rl_si"]["head brakes"]["min_h_cav"]) == 3
    config, runner = load_run(run)
    assert config.platoon.cavs == (2, 5, 8) and runner.ep_return.shape == (4, 3)
    models = jax.tree.leaves(runner.si_state)[0]
    assert models.shape[0] == len(si.positions(10, (2, 5, 8)))  # one per identified driver
    assert cli.main(args) == 0 and "is complete" in capsys.readouterr().out


def test_cooperating_cavs_read_the_command_of_the_cav_ahead():
    """CAVs 2, 3 and 6 of 8 (3 follows 2): cooperating, CAV 3's layer is the one-CAV
    layer with its leader's acceleration the command CAV 2's layer just gave, where the
    independent CAV 3 estimates it as 0; CAVs that follow no CAV decide alike."""
    pc = jp.PlatoonConfig(n=8, cavs=(2, 3, 6), barrier="paper")
    assert layer.leaders_are_cavs(env.make_params(pc)).tolist() == [False, True, False]
    act = ACTIONS["exact"]
    s, v, f, u = _random_states(jax.random.key(3), pc.n, 32)
    f = f.at[:, 2].set(0.0)  # what the estimators give a CAV (not a driver they identify)
    out = {}
    for mode in ("independent", "cooperative"):
        p = env.make_params(pc.replace(cooperation=mode))
        theta = layer.initial_theta(p)

        def both(s, v, f, u, p=p, theta=theta):
            st = jp.EnvState(s=s, v=v, t=jnp.int32(0))
            return layer.cav_actions(act, theta, u, st, f, p)[0]

        out[mode] = np.asarray(jax.jit(jax.vmap(both))(s, v, f, u))
    ind, coop = out["independent"], out["cooperative"]
    np.testing.assert_array_equal(ind[:, [0, 2]], coop[:, [0, 2]])
    p = env.make_params(pc)
    theta = layer.initial_theta(p)
    alone = env.make_params(pc.replace(n=4, cavs=(), cav=1))  # vehicles 2 .. 5 (CAV 3's)
    th = theta.replace(raw_followers=theta.raw_followers[:2])

    def cav3(s, v, f, u, lead):
        return act(th, u, jp.EnvState(s=s, v=v, t=jnp.int32(0)), f.at[0].set(lead), alone)[0]

    run = jax.jit(jax.vmap(cav3))
    sl = slice(2, 6)
    np.testing.assert_allclose(coop[:, 1], run(s[:, sl], v[:, sl], f[:, sl], u[:, 1], coop[:, 0]),
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(ind[:, 1], run(s[:, sl], v[:, sl], f[:, sl], u[:, 1], 0 * u[:, 1]),
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    assert np.any(ind[:, 1] != coop[:, 1])  # the feasibility row reads it


def test_one_cav_analyses_refuse_a_platoon_of_several_in_one_line():
    from jaxplatoon.evaluation import evaluate_controllers
    from jaxplatoon.falsify.guarantee import guarantee
    from jaxplatoon.ppo import TrainConfig, trained_policy

    p = env.make_params(TEN)
    for call in (
        lambda: evaluate_controllers({}, TEN, jax.random.key(0)),
        lambda: guarantee(p, jax.random.key(0), platoon=TEN),
        lambda: trained_policy(None, TrainConfig(platoon=TEN)),
    ):
        with pytest.raises(ValueError, match=r"one CAV|\(2, 5, 8\)") as err:
            call()
        assert "\n" not in str(err.value)


def test_mappo_with_the_platoon_reward_trains_and_one_cav_scores_as_its_view():
    """A centralised critic (the platoon's observation and the CAV's one-hot) and the
    platoon-wide reward: one update is finite and its critic reads (2n - 1 + k) inputs;
    the multi-CAV metrics of a one-CAV platoon are the paper's rollout metrics."""
    from jaxplatoon.multi import evaluate as multi_eval
    from jaxplatoon.ppo import TrainConfig, make_trainer
    from jaxplatoon.rollout import metrics, rollout

    pc = jp.PlatoonConfig(n=7, cavs=(2, 4))
    cfg = TrainConfig(num_envs=2, num_steps=8, total_timesteps=16, update_epochs=1,
                      num_minibatches=1, qp_method="exact", critic="mappo",
                      cav_reward="platoon", platoon=pc)  # fmt: skip
    init, update = make_trainer(cfg)
    runner, m = jax.jit(update)(init(jax.random.key(0)))
    assert all(np.isfinite(float(x)) for x in jax.tree.leaves(m))
    assert runner.agent["critic"]["params"]["Dense_0"]["kernel"].shape[0] == 2 * 7 - 1 + 2
    p = env.scenario_params(env.make_params(jp.PlatoonConfig()), jp.brake_ahead(0, 4.0))
    traj = rollout(car_following, jax.random.key(0), p, 120)
    mine, paper = multi_eval.metrics(traj, p), metrics(traj, p)
    assert float(mine["min_h_cav"][0]) == float(paper["min_h_cav"])
    assert float(mine["string_stability"]) == pytest.approx(float(paper["string_stability"]))
    assert float(mine["return"][0]) == pytest.approx(float(paper["return"]), rel=1e-6)


def test_safety_regions_take_a_multi_cav_policy():
    """The safety region of a surge behind CAV 5 (HDV 6), with every CAV driving by the
    car-following model: without the disturbance (magnitude 0) no gap closes in any cell,
    and the map has whose gaps closed per magnitude, duration and vehicle."""
    from jaxplatoon import analysis, scenarios

    p = env.scenario_params(env.make_params(TEN), scenarios.no_disturbance())
    region = analysis.safety_region(car_following, p, jax.random.key(0), vehicle=6, sign=1.0,
                                    magnitudes=(0.0, 3.0), durations=(0.0, 8.0), steps=120,
                                    by_vehicle=True)  # fmt: skip
    assert region.shape == (2, 2, TEN.n)
    assert not bool(np.any(np.asarray(region)[0]))


def test_the_multi_cav_guarantee_holds_for_the_robust_barrier_and_catches_the_papers():
    """512 adversarial episodes (every driver's acceleration random with braking within
    b_lead, every CAV's command random): no CAV that starts in its robust safe set leaves
    it or has its gap close, braking is always feasible; the paper barrier's layer, on
    the same episodes and the same h_r, leaves it: the check can fail."""
    from jaxplatoon.multi.guarantee import guarantee

    robust = guarantee(TEN, jax.random.key(0), episodes=512, batch=512, steps=60)
    assert robust["cavs_inside"] > 512  # most CAVs start inside
    assert robust["left_safe_set"] == robust["cav_at_fault_inside"] == robust["infeasible"] == 0
    paper = guarantee(TEN.replace(barrier="paper"), jax.random.key(0), episodes=512, batch=512,
                      steps=60)  # fmt: skip
    assert paper["cavs_inside"] == robust["cavs_inside"] and paper["left_safe_set"] > 0


def test_pooled_identification_is_one_model_trained_on_every_drivers_transitions():
    """``pooled=True`` (``TrainConfig.pooled_si``): one RLS model for the six drivers CAVs
    2, 5 and 8 read, equal to one RLS update on all their transitions at once, and its
    estimate of each driver is that model at the driver's own features."""
    from jaxplatoon.si import rls

    est = si.make("rls", TEN, pooled=True)
    state = est.init(jax.random.key(0), 4)
    x = jax.random.normal(jax.random.key(1), (4, 6, 3))
    y = jax.random.normal(jax.random.key(2), (4, 6))
    mask = jnp.array([True, True, False, True])
    got, _ = jax.jit(est.observe)(jax.random.key(3), state, x, y, mask)
    want = rls.update(rls.init(), x.reshape(-1, 3), y.reshape(-1), mask=jnp.repeat(mask, 6))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a[0], b, rtol=1e-5, atol=1e-6)
    p = env.make_params(TEN)
    s, v, _, _ = _random_states(jax.random.key(4), TEN.n, 1)
    st = jp.EnvState(s=s[0], v=v[0], t=jnp.int32(0))
    f_hat = est.predict(got, st, p)
    pos = np.asarray(si.positions(TEN.n, TEN.cavs))
    feats = si.features(st.s, st.v, TEN.n, TEN.cavs, p.s_star, p.v_star)
    model = jax.tree.map(lambda a: a[0], got)
    np.testing.assert_allclose(f_hat[pos], rls.predict(model, feats), rtol=1e-6)
    assert np.all(np.asarray(f_hat)[np.setdiff1d(np.arange(TEN.n), pos)] == 0)


def test_the_gymnasium_adapters_take_one_action_per_cav():
    """A 10-vehicle platoon with three CAVs as a Gymnasium environment: it passes the
    checker, its action is (3,), its reward the CAVs' mean of ``env.step_env``'s own, the
    vector environment takes (B, 3) and refuses another shape in one line, and the
    safety filter is every CAV's own layer."""
    pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    from jaxplatoon.gym_env import PlatoonEnv, PlatoonVectorEnv, SafetyFilter

    p = env.make_params(TEN)
    check_env(PlatoonEnv(p), skip_render_check=True)
    single = PlatoonEnv(p)
    single.reset(seed=0)
    start, key = single.state, jax.random.split(single._key)[1]  # noqa: SLF001
    u = np.array([1.0, -2.0, 0.5], np.float32)
    _, reward, _, _, info = single.step(u)
    _, _, want, _, _, _ = env.step_env(key, start, jnp.asarray(u), p)
    assert single.action_space.shape == (3,) and info["cav_rewards"].shape == (3,)
    np.testing.assert_allclose(info["cav_rewards"], want, rtol=1e-6)
    assert reward == pytest.approx(float(np.mean(want)), rel=1e-6)
    vec = PlatoonVectorEnv(4, p)
    vec.reset(seed=0)
    _, rewards, _, _, info = vec.step(np.zeros((4, 3), np.float32))
    assert rewards.shape == (4,) and info["cav_rewards"].shape == (4, 3)
    with pytest.raises(ValueError, match=r"shape \(4, 3\)"):
        vec.step(np.zeros(4, np.float32))
    shielded = SafetyFilter(PlatoonEnv(p), method="exact")
    shielded.reset(seed=0)
    state = shielded.unwrapped.state
    shielded.step(np.array([9.0, 9.0, -9.0], np.float32))
    u_rl, theta = jnp.array([9.0, 9.0, -9.0]), layer.initial_theta(p)
    f_hat = env.true_accelerations(state, p)
    want, _ = layer.cav_actions(ACTIONS["exact"], theta, u_rl, state, f_hat, p)
    np.testing.assert_allclose(shielded.unwrapped._last_u, want, rtol=1e-6)  # noqa: SLF001


def test_the_falsifier_searches_a_platoon_of_several_cavs():
    """The falsifier's random search over every driver's override (the CAVs' leaders
    within b_lead) and every CAV's command, 512 episodes of 100 steps: without a layer it
    drives some CAV's barrier below 0; with every CAV's robust layer the worst it finds is
    still inside, and the minimum-norm search finds the smallest braking of the driver
    ahead of CAV 5 that runs car-following CAVs into a collision."""
    from jaxplatoon.falsify.min_norm import min_norm
    from jaxplatoon.falsify.search import objectives, problem, random_search
    from jaxplatoon.falsify.space import SearchSpace

    p = env.make_params(TEN)
    space = SearchSpace(cav_command=True, lead_accel=(-TEN.b_lead, TEN.a_max), drivers=False)
    act, theta = ACTIONS["ipm"], layer.initial_theta(p)

    def shielded(base):
        def policy(key, obs, state, params):
            u, _ = base(key, obs, state, params)
            return layer.cav_actions(act, theta, u, state, jnp.zeros(params.n), params)[0], {}

        return policy

    worst = {}
    for name, controller in (("none", lambda base: base), ("robust", shielded)):
        prob = problem(controller, p, TEN, space, steps=100)
        found = random_search(prob, jax.random.key(0), objectives(prob)["h_cav"], 512, 256)
        worst[name] = float(found.value)
    assert worst["none"] < 0.0 <= worst["robust"] + 1e-3, worst
    prob = problem(car_following, p, TEN, SearchSpace(drivers=False), steps=100)
    hit = min_norm(prob, jax.random.key(0), vehicles=(4,), norms=("linf",), radii=4, rounds=1,
                   budget=32)[4]["linf"]  # fmt: skip
    assert hit is not None and 0.0 < hit.norm <= 6.0
