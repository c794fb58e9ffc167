"""The trainer: the PPO ratio, gradients through the safety layer, learning, safety during
training, determinism, resume, and vmapped seeds."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import cbf, safety, si
from jaxplatoon.ppo import (
    PRESETS,
    TrainConfig,
    make_train,
    make_trainer,
    policy_mean,
    trained_policy,
)
from jaxplatoon.ppo import train as ppo_train
from jaxplatoon.ppo.checkpoint import load_run
from jaxplatoon.ppo.run import train_run
from jaxplatoon.testing import compiled_names, event_scalars

SMALL = TrainConfig(
    num_envs=16,
    num_steps=64,
    total_timesteps=16 * 64 * 4,
    update_epochs=2,
    num_minibatches=4,
    qp_method="exact",
    updates_per_chunk=2,
)


def _leaves_equal(a, b):
    return all(
        np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


@pytest.mark.parametrize("qp", ["ipm", "exact"])
def test_gradients_reach_actor_and_cbf_parameters_through_the_qp(qp):
    paper = jp.PlatoonConfig(barrier="paper")  # its CAV gain is learnable (not saturated)
    cfg = SMALL.replace(qp_method=qp, platoon=paper)
    init, _ = make_trainer(cfg)
    params = jax.jit(init)(jax.random.key(0)).agent
    p = jp.make_params(paper)
    f_hat = jnp.zeros(5)

    safe_action = safety.make_safe_action(qp)

    @jax.jit  # one compilation for both states
    def grads_at(st):
        obs = jp.observation(st, p)
        return jax.grad(lambda prm: policy_mean(prm, obs, st.s, st.v, f_hat, p, safe_action)[1])(
            params
        )

    def flat(tree):
        return np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)])

    eq = jp.equilibrium(p)
    # CAV 4 m behind its leader: h_c < 0, the CAV CBF binds and mu_s depends on k_cav
    g_bind = grads_at(eq.replace(s=eq.s.at[2].set(4.0)))
    # at equilibrium nothing binds: mu_s = mu and the gradient is the actor's
    g_free = grads_at(eq)
    for g in (g_bind, g_free):
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(g))
    assert np.abs(flat(g_bind["cbf"])).max() > 0.1
    assert np.abs(flat(g_bind["actor"])).max() < 1e-6  # the binding constraint blocks it
    assert np.abs(flat(g_free["actor"])).max() > 1e-3
    assert np.abs(flat(g_free["cbf"])).max() < 1e-6


def test_training_updates_cbf_gains_stays_finite_and_the_same_seed_gives_the_same_result():
    """One program for both (one of the suite's larger ones, compiled once): the trained gains
    move and stay in range, and a seed trains bit for bit the same, another seed not."""
    train = jax.jit(make_train(SMALL))
    runner, m = train(jax.random.key(1))
    again, m_again = train(jax.random.key(1))
    assert _leaves_equal(runner.agent, again.agent) and _leaves_equal(m, m_again)
    other, _ = train(jax.random.key(4))
    assert not _leaves_equal(runner.agent, other.agent)
    # before each update's first minibatch step the policy is the one that acted: the
    # stored log-probs are what the loss recomputes through the layer, ratio 1
    assert float(np.max(np.asarray(m["ratio_first_max_dev"]))) <= 1e-5
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(runner.agent))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(m))
    init_raw = cbf.init_cbf_params(2)
    assert not np.allclose(runner.agent["cbf"].raw_cav, init_raw.raw_cav)
    k = cbf.gains(runner.agent["cbf"], 0.1)
    assert 0 < float(k.k_cav) <= 10.0


def test_short_safe_rl_si_training_improves_the_return_and_keeps_h_c_nonnegative():
    cfg = SMALL.replace(
        num_envs=32,
        num_steps=128,
        total_timesteps=32 * 128 * 24,
        update_epochs=4,
        num_minibatches=8,
    )
    runner, m = jax.jit(make_train(cfg))(jax.random.key(0))
    rets = np.asarray(m["mean_return"])[np.asarray(m["episodes"]) > 0]
    assert len(rets) >= 5
    assert rets[-3:].mean() > rets[0] + 200, rets
    # the CAV safe set is never left during training where the QP was feasible
    assert int(np.asarray(m["infeasible"]).sum()) == 0
    assert float(np.asarray(m["min_h_cav"]).min()) >= -1e-4
    assert int(np.asarray(m["collisions"]).sum()) == 0


def test_the_oracle_estimate_stored_in_training_is_the_true_acceleration():
    """With ``estimator="oracle"`` the safety layer inside a training step sees exactly the
    HDVs' true accelerations (the env's own model plus the scenario override)."""
    c = ppo_train.components(SMALL.replace(estimator="oracle", num_envs=4, num_steps=8))
    runner = jax.jit(lambda k: ppo_train.init_runner(c, k))(jax.random.key(0))
    st = runner.env_state  # off equilibrium, so the drivers accelerate
    st = st.replace(v=st.v + jax.random.uniform(jax.random.key(3), st.v.shape, minval=-2, maxval=2))
    runner = runner._replace(env_state=st)
    _, tr = jax.jit(lambda r, k: ppo_train.env_step(c, r, k))(runner, jax.random.key(1))
    want = jax.vmap(jp.true_accelerations, in_axes=(0, None))(runner.env_state, runner.env_params)
    # the same function compiled in another graph: equal to float32 round-off
    np.testing.assert_allclose(np.asarray(tr.f_hat), np.asarray(want), rtol=1e-6, atol=1e-6)
    assert np.abs(np.asarray(want)).max() > 0.1  # not all zero: the drivers react


def test_rls_inside_training_identifies_idm_drivers():
    """IDM drivers with the RLS estimator in the safe_rl_si trainer: after three updates the
    online estimate predicts the followers' accelerations at the platoons' final states (not
    yet observed) far better than the untrained, nominal-initialised estimator, and explains
    most of their variation."""
    cfg = SMALL.replace(
        estimator="rls",
        platoon=jp.PlatoonConfig(model="idm"),
        num_envs=8,
        num_steps=64,
        total_timesteps=8 * 64 * 3,
    )
    c = ppo_train.components(cfg)
    runner, m = jax.jit(make_train(cfg))(jax.random.key(2))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves((runner.agent, m)))
    st, ep = runner.env_state, runner.env_params
    true = jax.vmap(jp.true_accelerations, in_axes=(0, None))(st, ep)[:, ep.cav + 1 :]

    def mse(si_state):
        pred = jax.vmap(c.estimator.predict, in_axes=(None, 0, None))(si_state, st, ep)
        return float(jnp.mean((pred[:, ep.cav + 1 :] - true) ** 2))

    trained = mse(runner.si_state)
    untrained = mse(c.estimator.init(jax.random.key(0), cfg.num_envs))
    assert trained < 0.05 * untrained, (trained, untrained)
    assert trained < 0.1 * float(jnp.mean(true**2)), trained


def test_per_platoon_rls_in_training_learns_each_platoons_own_drivers():
    """Heterogeneous drivers, one RLS model per platoon inside the trainer: each platoon's
    model predicts its own followers far better than its neighbour's model does. The
    trained policy then runs with platoon 0's models on platoon 0's drivers."""
    cfg = SMALL.replace(
        estimator="rls",
        platoon=jp.PlatoonConfig(heterogeneous=True),
        num_envs=8,
        num_steps=64,
        total_timesteps=8 * 64 * 3,
    )
    c = ppo_train.components(cfg)
    assert c.estimator.platoon_axis == 0
    runner, m = jax.jit(make_train(cfg))(jax.random.key(2))
    st, ep = runner.env_state, runner.env_params
    true = jax.vmap(jp.true_accelerations)(st, ep)[:, ep.cav + 1 :]

    def mse(si_state):
        pred = jax.vmap(c.estimator.predict)(si_state, st, ep)[:, ep.cav + 1 :]
        return float(jnp.mean((pred - true) ** 2))

    own = mse(runner.si_state)
    neighbour = mse(jax.tree.map(lambda x: jnp.roll(x, 1, axis=0), runner.si_state))
    assert own < 0.25 * neighbour and own < 0.5 * float(jnp.mean(true**2)), (own, neighbour)
    p0 = jp.scenario_params(jax.tree.map(lambda x: x[0], ep), jp.brake_ahead(vehicle=1))
    traj, met = jp.simulate(trained_policy(runner, cfg), p0, jax.random.key(0))
    assert np.isfinite(np.asarray(traj.u)).all() and not bool(met["collision"][0])


def test_vmapped_safe_rl_si_seeds_do_not_interact():
    """The paper preset's method (IPM safety layer, learned SI inside the scan) at a small
    size, over two updates, vmapped over seeds:
    a seed trains the same whether it sits first or second in the batch and whoever its
    neighbour is, and as it trains alone, unbatched."""
    cfg = PRESETS["paper"].replace(  # the paper's choices (IPM, learned SI), two updates
        num_steps=16,
        total_timesteps=4 * 16 * 2,
        update_epochs=1,
        num_minibatches=2,
        updates_per_chunk=2,
        learned_si=si.LearnedSIConfig(batch=16, buffer=256),
    )
    assert (cfg.controller, cfg.qp_method, cfg.estimator_kind) == ("safe_rl_si", "ipm", "learned")
    train = jax.jit(jax.vmap(make_train(cfg)))
    k0, k1, k2 = jax.random.split(jax.random.key(5), 3)
    ra, ma = train(jnp.stack([k0, k1]))
    rb, mb = train(jnp.stack([k1, k2]))
    for a, b in zip(
        jax.tree.leaves((ra.agent, ra.si_state)),
        jax.tree.leaves((rb.agent, rb.si_state)),
        strict=True,
    ):
        np.testing.assert_allclose(np.asarray(a)[1], np.asarray(b)[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ma["mean_step_reward"][1], mb["mean_step_reward"][0], rtol=1e-5)
    assert not np.allclose(np.asarray(ra.agent["log_std"])[0], np.asarray(rb.agent["log_std"])[1])
    alone, m_alone = jax.jit(make_train(cfg))(k1)
    for a, b in zip(
        jax.tree.leaves((ra.agent, ra.si_state)),
        jax.tree.leaves((alone.agent, alone.si_state)),
        strict=True,
    ):
        np.testing.assert_allclose(np.asarray(a)[1], np.asarray(b), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ma["mean_step_reward"][1], m_alone["mean_step_reward"], rtol=1e-4)
    # through the IPM layer too, the stored log-prob is what the update recomputes
    assert float(np.max(np.asarray(ma["ratio_first_max_dev"])[:, 0])) <= 1e-5


def test_a_short_last_chunk_reuses_the_compiled_chunk():
    """``make_chunk``: 1 update through the 2-update program equals the first of 2, its
    unused metric rows are zero, and the one program served both (no second compile).
    (SMALL's own chunk size: ``train_run`` compiles the same program.)"""
    init, update = make_trainer(SMALL)
    chunk = jax.jit(ppo_train.make_chunk(update, SMALL.updates_per_chunk))
    runner = jax.jit(init)(jax.random.key(0))
    r2, m2 = chunk(runner, 2)
    r1, m1 = chunk(runner, 1)
    assert chunk._cache_size() == 1
    r_ref, m_ref = jax.jit(update)(runner)
    assert _leaves_equal(r1.agent, r_ref.agent) and not _leaves_equal(r1.agent, r2.agent)
    for k, v in m1.items():
        np.testing.assert_array_equal(np.asarray(v)[0], np.asarray(m_ref[k]), err_msg=k)
        np.testing.assert_array_equal(np.asarray(v)[0], np.asarray(m2[k])[0], err_msg=k)
        assert not np.asarray(v)[1:].any(), k
    assert [int(u) for u in m2["update"]] == [1, 2]


def test_resume_equals_uninterrupted(tmp_path):
    cfg = SMALL.replace(total_timesteps=16 * 64 * 6)
    full, rows_full = train_run(cfg, tmp_path / "full", seed=7, report=lambda s: None)
    # interrupted after 2 updates (one checkpoint), then started again
    _, rows_part = train_run(
        cfg,
        tmp_path / "part",
        seed=7,
        report=lambda s: None,
        stop_after_updates=2,
    )
    assert len(rows_part) == 2
    assert not (tmp_path / "part" / "status.json").exists()
    out = {}
    names = compiled_names(
        lambda: out.update(run=train_run(cfg, tmp_path / "part", seed=7, report=lambda s: None))
    )
    resumed, rows = out["run"]
    # the restored runner is what the preflight compiled the chunk for: compiled once
    assert names.count("jit(chunk)") == 1, names
    assert _leaves_equal(full.agent, resumed.agent)
    assert _leaves_equal(full.si_state, resumed.si_state)
    assert rows == rows_full
    lines = (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["update"] for x in lines] == [1, 2, 3, 4, 5, 6]
    _assert_events_are_the_rows(tmp_path / "part", rows_full)
    cfg2, restored = load_run(tmp_path / "part")
    assert cfg2 == cfg and _leaves_equal(restored.agent, full.agent)
    with pytest.raises(ValueError, match="different configuration"):
        train_run(cfg.replace(lr=1e-3), tmp_path / "part", seed=7, report=lambda s: None)

    # a damaged newest checkpoint: reported by path, skipped for the newest one that
    # restores (evaluate and resume alike), set aside on resume, nothing deleted
    newest = tmp_path / "part" / "checkpoints" / "000006"
    damaged = [f for f in newest.rglob("*") if f.is_file()]
    for f in damaged:
        f.write_bytes(b"\xff\xfe not a checkpoint")
    said = []
    _, older = load_run(tmp_path / "part", report=said.append)
    assert int(older.update) == 4 and any(str(newest) in m for m in said), said
    resumed, rows = train_run(cfg, tmp_path / "part", seed=7, report=said.append)
    assert _leaves_equal(full.agent, resumed.agent) and rows == rows_full
    aside = list((tmp_path / "part" / "damaged_checkpoints").iterdir())
    assert len(aside) == 1 and len([f for f in aside[0].rglob("*") if f.is_file()]) == len(damaged)
    # updates 5 and 6 were logged before the checkpoint was damaged and again after the
    # resume from update 4: the events still hold each step once
    _assert_events_are_the_rows(tmp_path / "part", rows_full)


def _assert_events_are_the_rows(run_dir, rows):
    from jaxplatoon.ppo.events import tag

    pytest.importorskip("tensorboardX")
    logged, hparams = event_scalars(run_dir)
    assert hparams["seed"] == 7 and hparams["platoon.tau"] == pytest.approx(0.3)
    steps = [r["env_steps"] for r in rows]
    for name in rows[0]:
        t = tag(name)
        if t is None:
            continue
        want = [(r["env_steps"], r[name]) for r in rows]
        if name == "mean_return":  # logged once an episode has ended
            want = [(s, x) for (s, x), r in zip(want, rows, strict=True) if r["episodes"] > 0]
        got = logged.pop(t, [])
        assert [s for s, _ in got] == [s for s, _ in want], (t, got, steps)
        np.testing.assert_allclose([x for _, x in got], [x for _, x in want], rtol=1e-6)
    assert not logged, f"tags without a metric: {sorted(logged)}"


def test_a_damaged_config_names_the_file_and_the_field(tmp_path):
    from jaxplatoon.config import config_to_dict

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    doc = {"seed": 0, "config": config_to_dict(SMALL)}
    cases = {
        "missing": lambda d: d["config"]["platoon"].pop("tau"),
        "unknown": lambda d: d["config"].update(learning_rate=1.0),
        "invalid": lambda d: d["config"]["platoon"].update(n=2),
    }
    for what, damage in cases.items():
        d = json.loads(json.dumps(doc))
        damage(d)
        (run_dir / "config.json").write_text(json.dumps(d))
        with pytest.raises(ValueError, match="config.json") as err:
            load_run(run_dir)
        assert (
            "platoon.tau"
            if what == "missing"
            else "learning_rate"
            if what == "unknown"
            else "PlatoonConfig.n"
        ) in str(err.value), str(err.value)
    (run_dir / "config.json").write_bytes(b"\xff\xfe")
    r = subprocess.run(
        [sys.executable, "-m", "jaxplatoon", "evaluate", "--run-dir", str(run_dir)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "config.json" in r.stderr


def test_train_config_validation():
    with pytest.raises(ValueError, match="TrainConfig.controller"):
        TrainConfig(controller="car_following")
    with pytest.raises(ValueError, match="TrainConfig.num_minibatches"):
        TrainConfig(num_envs=10, num_steps=10, num_minibatches=3)
    with pytest.raises(ValueError, match="TrainConfig.gamma"):
        TrainConfig(gamma=1.5)
    with pytest.raises(ValueError, match="TrainConfig.qp_method"):
        TrainConfig(qp_method="osqp")
    # shared learned SI adds one row per platoon per step: more platoons than buffer rows
    # would fail inside the trace; the config names the limit instead
    many = {"num_envs": 16_384, "total_timesteps": 16_384 * 128}
    with pytest.raises(ValueError, match=r"num_envs must be <= learned_si.buffer = 10000"):
        TrainConfig(**many)
    big_buffer = si.LearnedSIConfig(buffer=16_384)
    assert TrainConfig(**many, learned_si=big_buffer).num_envs == 16_384
    assert TrainConfig(**many, platoon=jp.PlatoonConfig(heterogeneous=True)).num_envs == 16_384
    with pytest.raises(ValueError, match="TrainConfig.init_k_cbf"):
        TrainConfig(init_k_cbf=20.0)  # the CBF gains live in (0, 1/dt]
    with pytest.raises(ValueError, match=r"TrainConfig.init_k_cav must be 0 \(the barrier's"):
        TrainConfig(init_k_cav=-1.0)


def test_the_cav_rows_initial_gain_is_the_barriers_own_unless_given():
    """``init_k_cav`` 0: the paper barrier's CAV gain starts at ``init_k_cbf`` (the followers'),
    the robust barrier's at 1/dt (its one-step shield form, gamma = 1); a value given wins.
    The initial theta_cbf holds the gain, and the followers keep ``init_k_cbf``."""
    robust, paper = jp.PlatoonConfig(barrier="robust"), jp.PlatoonConfig(barrier="paper")
    cases = [  # (config, the CAV's initial gain, the followers')
        (TrainConfig(init_k_cbf=2.0, platoon=paper), 2.0, 2.0),
        (TrainConfig(init_k_cbf=2.0), 10.0, 2.0),  # the default barrier is the robust one
        (TrainConfig(init_k_cbf=2.0, platoon=robust), 10.0, 2.0),
        (TrainConfig(init_k_cbf=2.0, init_k_cav=4.0, platoon=robust), 4.0, 2.0),
        (TrainConfig(init_k_cav=4.0, platoon=paper), 4.0, 1.0),
    ]
    for cfg, k_cav, k_f in cases:
        h = ppo_train.hyper(cfg)
        assert cfg.init_cav_gain == h.init_k_cav == k_cav
        theta = safety.init_theta(2, cfg.platoon.dt, h.init_k_cbf, h.init_k_feas, h.init_k_cav)
        k = cbf.gains(theta, cfg.platoon.dt)
        np.testing.assert_allclose([k.k_cav, *k.k_followers], [k_cav, k_f, k_f], rtol=1e-5)


def test_cli_bad_options_give_one_line_and_exit_code_2(tmp_path, capsys, monkeypatch):
    """Each bad option: exit code 2 and one line on stderr. In-process through ``cli.main``
    (what ``python -m jaxplatoon`` raises as its exit status), and once as a process."""
    from jaxplatoon import cli

    monkeypatch.chdir(tmp_path)

    def status(args):
        try:
            return cli.main(args)
        except SystemExit as e:  # argparse errors
            return e.code

    for args in (
        ["train", "--num-envs", "0"],
        ["train", "--controller", "dqn"],
        ["train", "--gamma", "2"],
        ["evaluate", "--run-dir", str(tmp_path / "none")],
        ["frobnicate"],
        ["--watchdog", "0", "evaluate"],
        ["reproduce", "--slack-weight", "0"],
        ["sweep", "--grid", "lr=x"],
    ):
        code = status(args)
        err = capsys.readouterr().err
        assert code == 2, (args, err)
        assert len(err.strip().splitlines()) == 1, err
    assert not any(tmp_path.iterdir())  # nothing written by a rejected command
    r = subprocess.run(
        [sys.executable, "-m", "jaxplatoon", "train", "--num-envs", "0"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert status(["train", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--preset" in out and "run directory" in out


def test_a_short_training_run_through_the_qpax_layer():
    """``--qp qpax`` (implicit backend) trains: finite, ratio 1 before the first step."""
    cfg = SMALL.replace(qp_method="qpax", total_timesteps=16 * 64 * 2, updates_per_chunk=1)
    runner, m = jax.jit(make_train(cfg))(jax.random.key(0))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(runner.agent))
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(m))
    assert float(m["ratio_first_max_dev"][0]) <= 1e-4


def test_the_end_of_a_run_through_the_cli(tmp_path, capsys, monkeypatch):
    """train to completion (figures, evaluation, status), the "already complete" path,
    evaluate --run-dir on the complete run, evaluate a built-in controller, and si-eval.
    The built-in controller is evaluated first as a process (``python -m jaxplatoon``,
    under the watchdog, with the CLI's own compilation cache); the rest call
    ``cli.main``, the function that ``python -m jaxplatoon`` runs, in this process (no
    second import of JAX, and the trained run's programs compiled once)."""
    from jaxplatoon import cli

    monkeypatch.chdir(tmp_path)

    def run(*args):
        code = cli.main(list(args))
        out, err = capsys.readouterr()
        assert code == 0, (args, err[-3000:])
        return out

    tiny = [
        "--controller",
        "safe_rl",
        "--qp",
        "exact",
        "--total-timesteps",
        "256",
        "--num-envs",
        "4",
        "--num-steps",
        "32",
        "--update-epochs",
        "1",
        "--num-minibatches",
        "2",
        "--updates-per-chunk",
        "1",
        "--run-dir",
        "run",
    ]
    # the watchdog dumps every thread's stack while the command runs, and the command
    # completes; with no JAX_COMPILATION_CACHE_DIR the CLI keeps its compiled programs in
    # its own folder
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    r = subprocess.run(
        [sys.executable, "-m", "jaxplatoon", "--watchdog", "1", "evaluate", "--controller",
         "zero"], capture_output=True, text=True, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert "most recent call first" in r.stderr and "File " in r.stderr
    assert r.stdout.count("| zero |") == 5
    cached = [f for f in (tmp_path / "xdg" / "jaxplatoon" / "xla").rglob("*") if f.is_file()]
    assert cached, "the CLI wrote no compiled program to its cache folder"
    out = run("train", *tiny)
    run_dir = tmp_path / "run"
    for name in (
        "config.json",
        "metrics.jsonl",
        "training_curve.png",
        "eval.json",
        "eval.md",
        "status.json",
    ):
        assert (run_dir / name).stat().st_size > 0, name
    assert (run_dir / "training_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    status = json.loads((run_dir / "status.json").read_text())
    assert status["complete"] and status["updates"] == 2 and status["env_steps"] == 256
    ev = json.loads((run_dir / "eval.json").read_text())
    assert set(ev) == {"safe_rl", "car_following"} and len(ev["safe_rl"]) == 5
    # the layer's diagnostics: its correction of the mean and how often each row binds
    train_row = ev["safe_rl"]["training scenario"]
    assert train_row["mean_abs_u_safe"] >= 0 and set(train_row["active"]) == set(
        safety.row_names(5, 2)
    )
    assert "active" not in ev["car_following"]["training scenario"]
    assert "# Evaluation" in out and "update    2/2" in out
    again = run("train", *tiny)
    assert "is complete" in again and "# Evaluation" in again
    assert run("evaluate", "--run-dir", "run").count("| safe_rl |") == 5
    assert run("evaluate", "--controller", "zero").count("| zero |") == 5
    out = run("si-eval", "--steps", "30", "--platoons", "2", "--out", "si", "--drivers", "idm")
    rows = json.loads((tmp_path / "si" / "si_mse.json").read_text())
    assert [r["estimator"] for r in rows] == ["learned", "rls"]
    assert all(r["drivers"] == "IDM" and r["mse_vehicle_4"] >= 0 for r in rows)
    assert (tmp_path / "si" / "si_mse.md").read_text().count("|") > 20
