"""Driver identification: convergence to known coefficients, the MLP bias, per-platoon
models, robustness on degenerate data, and the replay buffer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import initializers, si
from jaxplatoon.si import evaluate, learned, replay, rls

TRUE = np.array([0.6 * 15 * np.pi / 30, 1.5, 0.9])  # OVM linearisation (0.9425, 1.5, 0.9)


def _fit_learned(x, y, cfg, steps, key=jax.random.key(0)):
    """Offline: fill the buffer with (x, y) and take ``steps`` Adam steps, jitted."""

    @jax.jit
    def run(key):
        st = learned.init(key, cfg)
        st = learned.observe(st, x, y)

        def body(st, k):
            st, loss = learned.update(k, st, cfg, 20.0, 15.0)
            return st, loss

        return jax.lax.scan(body, st, jax.random.split(key, steps))

    return run(key)


def _linear_data(key, n=4000, coef=(0.7, 1.2, 0.5), scale=(5.0, 3.0, 3.0)):
    x = jax.random.normal(key, (n, 3)) * jnp.array(scale)
    y = coef[0] * x[:, 0] - coef[1] * x[:, 1] + coef[2] * x[:, 2]
    return x, y


def test_rls_converges_to_linear_model_coefficients():
    x, y = _linear_data(jax.random.key(0))
    state = rls.init()

    @jax.jit
    def run(state):
        def body(st, xy):
            return rls.update(st, xy[0][None], xy[1][None]), None

        return jax.lax.scan(body, state, (x, y))[0]

    state = run(state)
    np.testing.assert_allclose(state.theta, [0.7, 1.2, 0.5], atol=1e-3)


def test_learned_alphas_converge_to_linear_model_coefficients():
    x, y = _linear_data(jax.random.key(1))
    cfg = learned.LearnedSIConfig(lr=3e-3, buffer=4000)
    st, losses = _fit_learned(x, y, cfg, 3000)
    np.testing.assert_allclose(st.weights["alpha"], [0.7, 1.2, 0.5], atol=0.05)
    assert float(losses[-100:].mean()) < 1e-2 * float(losses[:10].mean())


def test_online_identification_of_ovm_near_equilibrium_approaches_true_linearisation():
    cfg = jp.PlatoonConfig(head_noise_std=0.5)
    params = jp.make_params(cfg)
    est = {
        "rls": si.make("rls", cfg),
        "learned": si.make("learned", cfg, learned_cfg=si.LearnedSIConfig(lr=1e-2)),
        "nominal": si.make("nominal", cfg),
    }
    run = jax.jit(
        lambda k, e: evaluate.train_online(
            k, e, params, num_platoons=32, steps=1500, cav_noise=0.3
        ),
        static_argnums=1,
    )
    st_rls, _ = run(jax.random.key(0), est["rls"])
    a_rls = np.asarray(st_rls.theta)
    np.testing.assert_allclose(a_rls, np.broadcast_to(TRUE, a_rls.shape), atol=0.05)
    st_l, _ = run(jax.random.key(0), est["learned"])
    a_l = np.asarray(st_l.weights["alpha"])
    np.testing.assert_allclose(a_l, np.broadcast_to(TRUE, a_l.shape), atol=0.05)
    # both predict the held-out accelerations far better than the untrained nominal model
    mse = {
        k: np.asarray(evaluate.prediction_mse(jax.random.key(9), est[k], s, params))
        for k, s in (("rls", st_rls), ("learned", st_l), ("nominal", None))
    }
    assert (mse["rls"] < 0.05 * mse["nominal"]).all()
    assert (mse["learned"] < 0.05 * mse["nominal"]).all()


def test_mlp_bias_beats_the_best_linear_fit_on_nonlinear_data():
    # OVM far from equilibrium: the raised cosine is strongly nonlinear over 6..34 m
    key = jax.random.key(2)
    k1, k2, k3 = jax.random.split(key, 3)
    n = 4000
    s = jax.random.uniform(k1, (n,), minval=6.0, maxval=34.0)
    v = jax.random.uniform(k2, (n,), minval=5.0, maxval=25.0)
    vp = v + jax.random.uniform(k3, (n,), minval=-3.0, maxval=3.0)
    p = jp.make_params().cf
    p1 = jax.tree.map(lambda a: a[1], p)
    y = jp.ovm(s, v, vp, p1)
    x = learned.deviations(s, v, vp, 20.0, 15.0)
    phi = np.asarray(rls.regressors(x))
    coef, *_ = np.linalg.lstsq(phi, np.asarray(y), rcond=None)
    mse_linear = float(np.mean((phi @ coef - np.asarray(y)) ** 2))
    cfg = learned.LearnedSIConfig(lr=3e-3, buffer=n)
    st, _ = _fit_learned(x, y, cfg, 4000)
    mse_full = float(jnp.mean((learned.predict(st.weights, x, cfg, 20.0, 15.0) - y) ** 2))
    assert mse_full < 0.5 * mse_linear, (mse_full, mse_linear)


@pytest.mark.parametrize("kind", ["rls", "learned"])
def test_per_platoon_models_learn_each_drivers_behaviour(kind):
    """Heterogeneous drivers, one model per platoon: the models differ, and each predicts
    its own platoon's held-out accelerations better than its neighbour's model does."""
    cfg = jp.PlatoonConfig(heterogeneous=True, head_noise_std=0.5)
    B = 12
    params = jax.vmap(lambda k: jp.make_params(cfg, key=k))(jax.random.split(jax.random.key(3), B))
    lc = si.LearnedSIConfig(lr=1e-2, buffer=1000, batch=64)
    est = si.make(kind, cfg, per_platoon=True, learned_cfg=lc)
    st, _ = jax.jit(
        lambda k: evaluate.train_online(k, est, params, num_platoons=B, steps=1500, cav_noise=0.3)
    )(jax.random.key(4))
    a = np.asarray(st.theta if kind == "rls" else st.weights["alpha"])  # (B, n_pos, 3)
    assert a.shape == (B, 3, 3)
    assert a.std(axis=0).max() > 0.05
    swapped = jax.tree.map(lambda x: jnp.roll(x, 1, axis=0), st)
    mse = jax.jit(
        lambda s: evaluate.prediction_mse(jax.random.key(9), est, s, params, num_platoons=B)
    )
    own, other = np.asarray(mse(st)), np.asarray(mse(swapped))
    assert (own < other).all(), (own, other)
    assert own.mean() < 0.9 * other.mean()


def test_identification_never_produces_nan_on_constant_data():
    x = jnp.zeros((5000, 3))
    y = jnp.zeros((5000,))

    @jax.jit
    def run_rls():
        def body(st, xy):
            return rls.update(st, xy[0][None], xy[1][None]), None

        st = jax.lax.scan(body, rls.init(), (x, y))[0]
        # and a constant non-zero regressor: singular information in two directions
        xc = jnp.ones((5000, 3))
        return jax.lax.scan(body, st, (xc, jnp.full((5000,), 0.3)))[0]

    st = run_rls()
    assert np.isfinite(np.asarray(st.theta)).all() and np.isfinite(np.asarray(st.P)).all()
    assert float(jnp.trace(st.P)) <= 2 * rls.RLSConfig().p_max
    st_l, losses = _fit_learned(x[:1000], y[:1000], learned.LearnedSIConfig(buffer=1000), 500)
    assert all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree.leaves(st_l.weights))
    assert np.isfinite(np.asarray(losses)).all()


def test_the_bias_mlp_starts_as_flax_default_initialisation_bit_for_bit():
    """The MLP's kernels are drawn flat (faster to compile) yet equal, bit for bit, those of
    the same MLP with flax's own initialisers (lecun normal, and the 0.01 fan-in normal of
    the output layer), alone and vmapped over models as ``stacked_init`` draws them."""
    import flax.linen as nn

    class FlaxDefault(nn.Module):
        @nn.compact
        def __call__(self, x):
            for h in (100, 50):
                x = nn.tanh(nn.Dense(h)(x))
            out = nn.initializers.variance_scaling(0.01, "fan_in", "normal")
            return nn.Dense(1, kernel_init=out)(x)[..., 0]

    x = jnp.zeros((1, 3))
    keys = jax.random.split(jax.random.key(4), 3)
    ours = jax.jit(jax.vmap(lambda k: learned.BiasMLP().init(k, x)))(keys)
    flax_default = jax.jit(jax.vmap(lambda k: FlaxDefault().init(k, x)))(keys)
    leaves = jax.tree.leaves(ours)
    assert len(leaves) == 6 and jax.tree.structure(ours) == jax.tree.structure(flax_default)
    for a, b in zip(leaves, jax.tree.leaves(flax_default), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(ours["params"]["Dense_0"]["kernel"]).std() > 0.1  # a real draw
    with pytest.raises(ValueError, match="distribution must be"):
        initializers.variance_scaling(1.0, "uniform")


def test_replay_ring_buffer_wraps_and_skips_masked_rows():
    buf = replay.replay_init(5, 2)
    add = jax.jit(replay.replay_add)
    buf = add(buf, jnp.array([[1.0, 1], [2, 2], [3, 3]]), jnp.array([True, False, True]))
    assert int(buf.count) == 2 and int(buf.ptr) == 2
    np.testing.assert_array_equal(buf.data[:2, 0], [1.0, 3.0])
    buf = add(buf, jnp.arange(8.0).reshape(4, 2), None)
    assert int(buf.count) == 5 and int(buf.ptr) == 1
    np.testing.assert_array_equal(buf.data[:, 0], [6.0, 3.0, 0.0, 2.0, 4.0])
    with pytest.raises(ValueError, match="capacity"):
        replay.replay_add(buf, jnp.zeros((6, 2)))


def test_estimators_plug_into_the_safety_filter():
    """Each estimator's prediction is what the layer uses: the oracle gives exactly the
    default (true accelerations) policy; every estimator's f_hat changes the executed
    action against a zero prediction while vehicle 3 surges; all values are finite."""
    params = jp.scenario_params(jp.make_params(), jp.surge_behind(vehicle=3))
    zero = si.base.stateless(lambda state, params: jnp.zeros(params.n), 2, False)

    def executed(estimator, state):
        pol = jp.safe_policy("car_following", estimator=estimator, si_state=state, method="exact")
        traj, m = jp.simulate(pol, params, jax.random.key(0), steps=100)
        assert np.isfinite(np.asarray(traj.u)).all() and np.isfinite(m["min_h_cav"]).all()
        return np.asarray(traj.u)

    u_true = np.asarray(
        jp.simulate(
            jp.safe_policy("car_following", method="exact"), params, jax.random.key(0), steps=100
        )[0].u
    )
    u_zero = executed(zero, None)
    assert np.abs(u_true - u_zero).max() > 0.1  # the followers' accelerations matter here
    for kind in si.ESTIMATORS:
        est = si.make(kind)
        u = executed(est, est.init(jax.random.key(0)))
        if kind == "oracle":
            np.testing.assert_array_equal(u, u_true)
        assert np.abs(u - u_zero).max() > 1e-3, kind
    eq = jp.equilibrium(params)
    # the nominal model at equilibrium predicts zero acceleration
    np.testing.assert_allclose(si.make("nominal").predict(None, eq, params), 0.0)
    with pytest.raises(ValueError, match="estimator"):
        si.make("kalman")


def test_per_platoon_learned_memory_at_4096_platoons_is_bounded():
    est = si.make(
        "learned",
        jp.PlatoonConfig(),
        per_platoon=True,
        learned_cfg=si.LearnedSIConfig(buffer=10_000),
    )
    shapes = jax.eval_shape(lambda k: est.init(k, 4096), jax.random.key(0))
    nbytes = sum(np.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(shapes))
    print(f"per-platoon learned SI at 4096 platoons: {nbytes / 2**30:.2f} GiB")
    assert nbytes < 4 * 2**30
