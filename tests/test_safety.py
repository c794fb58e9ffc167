"""The safety filter: agreement, gradients, the infeasible case, forward invariance."""

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import cbf, safety, testing

# the paper's barrier (h_c = s_c - tau v_c): these tests check its rows; the default is robust
PAPER = jp.PlatoonConfig(barrier="paper")
PARAMS = jp.make_params(PAPER)
NF = 2


def _state(s_c=12.0, v_c=16.0, v_f=(17.0, 15.5), s_f=(9.0, 14.0), dtype=jnp.float32):
    eq = jp.equilibrium(PARAMS)
    s = eq.s.at[2].set(s_c).at[3].set(s_f[0]).at[4].set(s_f[1])
    v = eq.v.at[2].set(v_c).at[3].set(v_f[0]).at[4].set(v_f[1])
    return eq.replace(s=s.astype(dtype), v=v.astype(dtype))


def test_gain_reparameterisation():
    theta = cbf.init_cbf_params(NF, 0.1)
    k = cbf.gains(theta, 0.1)
    np.testing.assert_allclose(k.k_cav, 1.0, rtol=1e-5)
    np.testing.assert_allclose(k.k_followers, [1.0, 1.0], rtol=1e-5)
    np.testing.assert_allclose(k.k_feas, 10.0, rtol=1e-5)
    extreme = cbf.CBFParams(jnp.float32(80.0), jnp.array([-80.0, 0.0]), jnp.float32(-80.0))
    k = cbf.gains(extreme, 0.1)
    assert 0 < float(k.k_cav) <= 10.0 and float(k.k_followers.min()) > 0
    assert float(k.k_feas) > 0
    with pytest.raises(ValueError, match="k_cbf"):
        cbf.init_cbf_params(NF, 0.1, k_cbf=20.0)


@pytest.mark.parametrize("method", ["ipm", "qpax"])
def test_methods_agree_on_environment_states(method):
    keys = jax.random.split(jax.random.key(0), 512)
    s = 20.0 + 8.0 * jax.random.normal(keys[0], (512, 5))
    v = 15.0 + 3.0 * jax.random.normal(keys[1], (512, 5))
    u_rl = 4.0 * jax.random.normal(keys[2], (512,))
    f_hat = jax.random.normal(keys[3], (512, 5))
    k = cbf.gains(cbf.init_cbf_params(NF), 0.1)

    def f(s, v, u, fh, method):
        st = jp.EnvState(s=jnp.maximum(s, 1.0), v=jnp.maximum(v, 0.0), t=jnp.int32(0))
        return safety.safety_filter(u, st, fh, k, PARAMS, method=method)

    u_m, info = jax.jit(jax.vmap(lambda *a: f(*a, method)))(s, v, u_rl, f_hat)
    u_e, _ = jax.jit(jax.vmap(lambda *a: f(*a, "exact")))(s, v, u_rl, f_hat)
    tol = 1e-4 if method == "ipm" else 2e-3
    np.testing.assert_allclose(u_m, u_e, atol=tol)
    # every hard constraint holds at the returned action where the QP was feasible
    feas = ~np.asarray(info.infeasible)
    hard = np.asarray(info.margins)[:, [0, NF + 1, NF + 2, NF + 3]]
    assert hard[feas].min() >= -1e-3


def test_gradients_match_finite_differences_of_the_exact_solution():
    """d u / d(u_rl, theta_cbf, state) by the IPM layer against central differences of the
    structured exact solution, float64, at points inside one active-set region."""
    with jax.enable_x64(True):
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), PARAMS)
        cases = [
            # (state, u_rl): CAV CBF active; follower slack active; interior
            (_state(s_c=6.0, v_c=16.0, dtype=jnp.float64), 3.0),
            (
                _state(s_c=25.0, v_c=15.0, v_f=(21.0, 15.0), s_f=(20.0, 20.0), dtype=jnp.float64),
                -1.0,
            ),
            (_state(s_c=20.0, v_c=15.0, dtype=jnp.float64), 0.5),
        ]
        theta = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), cbf.init_cbf_params(NF))
        f_hat = jnp.array([0.0, 0.3, 0.0, 0.8, -0.2])

        def u_of(u_rl, theta, s, v, method):
            st = jp.EnvState(s=s, v=v, t=jnp.int32(0))
            return safety.safety_filter(
                u_rl, st, f_hat, cbf.gains(theta, params.dt), params, method=method
            )[0]

        grad_ipm = jax.jit(jax.grad(lambda *a: u_of(*a, "ipm"), argnums=(0, 1, 2, 3)))
        exact = jax.jit(lambda *a: u_of(*a, "exact"))
        n_nonzero = 0
        for st, u_rl in cases:
            args = [jnp.float64(u_rl), theta, st.s, st.v]
            g = grad_ipm(*args)
            flat_args, unravel = jax.flatten_util.ravel_pytree(args)
            flat_g, _ = jax.flatten_util.ravel_pytree(list(g))

            def fe(x, unravel=unravel):
                return float(exact(*unravel(x)))

            for i in range(flat_args.size):
                e = jnp.zeros_like(flat_args).at[i].set(1.0)
                fd1 = (fe(flat_args + 1e-6 * e) - fe(flat_args - 1e-6 * e)) / 2e-6
                fd2 = (fe(flat_args + 1e-5 * e) - fe(flat_args - 1e-5 * e)) / 2e-5
                if abs(fd1 - fd2) > 1e-6:  # an active-set switch within the stencil
                    continue
                np.testing.assert_allclose(float(flat_g[i]), fd1, atol=1e-6)
                n_nonzero += abs(fd1) > 1e-3
        assert n_nonzero >= 10  # the comparison covered real sensitivities


def test_infeasible_gives_full_braking_a_flag_and_zero_gradient():
    # closing at 15 m/s on a gap barely above tau v: no u >= a_min satisfies the CAV CBF
    st = _state(s_c=0.3 * 30.0 + 0.05, v_c=30.0)
    st = st.replace(v=st.v.at[1].set(15.0))
    theta = cbf.init_cbf_params(NF)

    def f(u_rl, theta, method):
        k = cbf.gains(theta, PARAMS.dt)
        return safety.safety_filter(u_rl, st, jnp.zeros(5), k, PARAMS, method=method)

    for method in ("ipm", "qpax", "exact"):  # value and gradient from one compilation
        (u, info), (g_u, g_th) = jax.jit(
            jax.value_and_grad(lambda u, th, m=method: f(u, th, m), argnums=(0, 1), has_aux=True)
        )(2.0, theta)
        assert bool(info.infeasible)
        assert float(u) == -5.0
        assert float(g_u) == 0.0
        assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g_th))


ADVERSARIES = ("full_throttle", "bang_bang", "random")


def _adversarial(code):
    """Policy ``code`` (traced): 0 full throttle, 1 bang-bang every second, 2 uniform random."""

    def policy(key, obs, state, params):
        del obs, params
        bang = jnp.where((state.t // 10) % 2 == 0, 5.0, -5.0)
        rand = jax.random.uniform(key, (), minval=-5.0, maxval=5.0)
        return jnp.select([code == 0, code == 1], [5.0, bang], rand), {}

    return policy


def test_forward_invariance_of_the_cav_safe_set():
    """With the true HDV model in the CBFs, an adversarial CAV (full throttle, bang-bang,
    random) behind the IPM filter keeps h_c >= 0 at every step that follows a feasible QP,
    across S1 braking of the head or HDV 1 at 1..5 m/s^2 for 1..8 s windows; no episode
    without infeasible steps collides."""
    mags = jnp.linspace(1.0, 5.0, 9)
    durs = jnp.linspace(1.0, 8.0, 15)
    V, M, D, K = jnp.meshgrid(jnp.array([0, 1]), mags, durs, jnp.arange(3), indexing="ij")
    dist = jax.vmap(jp.grid_cell, in_axes=(0, 0, 0, None))(V.ravel(), M.ravel(), D.ravel(), -1.0)
    B = V.size
    base = jp.scenario_params(PARAMS, jp.no_disturbance())
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (B, *jnp.shape(x))), base)
    params = params.replace(disturbance=dist)

    @jax.jit
    def run(keys, params, codes):
        def one(k, p, code):
            return jp.rollout(jp.safe_policy(_adversarial(code)), k, p, 400)

        return jax.vmap(one)(keys, params, codes)

    traj = run(jax.random.split(jax.random.key(1), B), params, K.ravel())
    h_c = np.asarray(traj.s[:, :, 2] - 0.3 * traj.v[:, :, 2])  # (B, T+1)
    infeasible = np.asarray(traj.extras["infeasible"])  # (B, T)
    feasible_so_far = np.cumsum(infeasible, axis=1) == 0
    collided = (np.asarray(traj.s)[:, :, 1:] <= 0).any(axis=(1, 2))
    assert h_c[:, 0].min() > 0
    assert h_c[:, 1:][feasible_so_far].min() >= -1e-4
    assert not collided[infeasible.sum(1) == 0].any()
    # not vacuous: every adversary drives the filter, which overrides it in most episodes,
    # and full throttle holds the CAV on the safe set's boundary (h_c near 0)
    acted = (np.abs(np.asarray(traj.extras["u_safe"])) > 1e-2).any(axis=1)
    for code, name in enumerate(ADVERSARIES):
        sel = np.asarray(K.ravel()) == code
        print(
            f"{name}: {sel.sum()} episodes, filter acted in {acted[sel].mean():.0%}, "
            f"{int(infeasible[sel].sum())} infeasible steps, min h_c {h_c[sel].min():.4f}"
        )
        assert acted[sel].mean() > 0.5, name
    assert h_c[np.asarray(K.ravel()) == 0][:, 1:].min() < 0.05


def test_follower_cbfs_raise_the_minimum_follower_spacing_in_s2():
    surge = jax.vmap(jp.surge_behind, in_axes=(None, 0))(3, jnp.linspace(0.5, 2.0, 8))
    base = jp.scenario_params(PARAMS, jp.no_disturbance())
    params = jax.tree.map(lambda x: jnp.broadcast_to(x, (8, *jnp.shape(x))), base)
    params = params.replace(disturbance=surge)
    out = {}
    for followers in (True, False):
        pol = jp.safe_policy("car_following", followers=followers)
        _, m = jp.simulate(pol, params, jax.random.key(0), num_platoons=8, batched_params=True)
        out[followers] = np.asarray(m["min_spacing"][:, 2])  # vehicle 3's gap to the CAV
    assert (out[True] >= out[False] - 1e-4).all()
    assert (out[True] - out[False]).mean() > 1.0


def _oracle_u(t, u_rl):
    """Independent float64 NumPy oracle: every clipped stationary point of the slack
    patterns, the one of least objective value (no float32 ties in float64)."""
    c = np.asarray(t.c_followers, np.float64)
    u_rl = np.asarray(u_rl, np.float64)
    tau, a_min, a_max = 0.3, -5.0, 5.0
    hi = np.maximum(
        np.minimum(np.minimum(np.asarray(t.ub_cbf, np.float64), np.asarray(t.ub_feas)), a_max),
        a_min,
    )
    nf = c.shape[-1]
    masks = np.array([[(a >> j) & 1 for j in range(nf)] for a in range(2**nf)], np.float64)
    cand = (u_rl[:, None] - tau * c @ masks.T) / (1.0 + tau**2 * masks.sum(1))
    cand = np.clip(cand, a_min, hi[:, None])
    sig = np.maximum(0.0, -(c[:, None, :] + tau * cand[:, :, None]))
    cost = (cand - u_rl[:, None]) ** 2 + (sig**2).sum(-1)
    return cand[np.arange(len(u_rl)), cost.argmin(1)], hi


@pytest.fixture(scope="module")
def float32_instances():
    t, u_rl, _ = testing.random_cbf_instances(jax.random.key(11), 6 * 2048)
    u_rl = jnp.clip(u_rl, -10.0, 10.0)
    feasible = ~np.asarray(jax.vmap(cbf.is_infeasible)(t))
    u_star, hi = _oracle_u(t, u_rl)
    c = np.asarray(t.c_followers, np.float64)
    ub_cbf = np.asarray(t.ub_cbf, np.float64)
    binds = {
        "CAV CBF": np.isclose(u_star, ub_cbf, atol=1e-6) & (hi < 5.0),
        "follower slack": ((c + 0.3 * u_star[:, None]) < -1e-6).any(1),
        "actuator bound": np.isclose(np.abs(u_star), 5.0, atol=1e-6),
        "nothing (u = u_rl)": np.isclose(u_star, np.asarray(u_rl), atol=1e-6),
    }
    shares = {k: float(v[feasible].mean()) for k, v in binds.items()}
    print("binding shares among feasible instances:", shares, "feasible", feasible.mean())
    return t, u_rl, feasible, u_star, shares


@pytest.mark.parametrize("method", ["exact", "ipm", "qpax"])
def test_float32_filter_agrees_with_a_float64_oracle(method, float32_instances):
    """float32 exact, IPM and qpax (implicit backend, the default) within 1e-4 m/s^2 of an
    independent float64 oracle, on instances where every kind of constraint binds."""
    t, u_rl, feasible, u_star, shares = float32_instances
    assert all(s >= 0.05 for s in shares.values()), shares

    def solve(t, u):
        if method == "exact":
            return cbf.solve_exact(t, u)
        Q, q, G, h = cbf.qp_matrices(t, u)
        return u + jp.solve_qp(Q, q, G, h, method=method)[0]

    u = np.asarray(jax.jit(jax.vmap(solve))(t, u_rl), np.float64)
    err = np.abs(u - u_star)[feasible]
    assert err.max() <= 1e-4, (method, err.max(), np.quantile(err, 0.999))


def test_qpax_default_backend_gradients_are_finite_and_match_the_exact_ones():
    """The qpax path's du/du_rl against the exact solution's, away from kinks."""
    t, u_rl, _ = testing.random_cbf_instances(jax.random.key(12), 6 * 256)
    u_rl = jnp.clip(u_rl, -10.0, 10.0)
    feasible = ~np.asarray(jax.vmap(cbf.is_infeasible)(t))

    def u_of(method):
        def f(t, u):
            Q, q, G, h = cbf.qp_matrices(t, u)
            return u + jp.solve_qp(Q, q, G, h, method=method)[0]

        return f if method != "exact" else cbf.solve_exact

    g_q = np.asarray(jax.jit(jax.vmap(jax.grad(u_of("qpax"), argnums=1)))(t, u_rl))
    g_e = np.asarray(jax.jit(jax.vmap(jax.grad(u_of("exact"), argnums=1)))(t, u_rl))
    assert np.isfinite(g_q[feasible]).all()
    # away from kinks (where the active set changes within +-1e-2) the gradients agree
    u_lo = np.asarray(jax.vmap(cbf.solve_exact)(t, u_rl - 1e-2))
    u_hi = np.asarray(jax.vmap(cbf.solve_exact)(t, u_rl + 1e-2))
    smooth = feasible & np.isclose((u_hi - u_lo) / 2e-2, g_e, atol=1e-3)
    assert smooth.mean() > 0.5
    err = np.abs(g_q[smooth] - g_e[smooth])
    print(
        f"qpax gradient error: max {err.max():.3g}, p99 {np.quantile(err, 0.99):.3g}, "
        f"share > 1e-2: {(err > 1e-2).mean():.4f} of {smooth.sum()}"
    )
    # an interior-point solution is smooth across a kink: a few lanes near one differ
    # (measured: max 0.13, p99 0.025, 1.6 % of lanes beyond 1e-2)
    assert np.median(err) <= 1e-3 and np.quantile(err, 0.99) <= 5e-2 and err.max() <= 0.2


@pytest.mark.parametrize("method", ["exact", "ipm", "qpax"])
def test_the_follower_slack_weight_sets_how_much_of_a_violation_u_corrects(method):
    """A follower CBF violated by V at u_rl (a braking CAV, a fast follower): the QP moves u
    by b tau V / (1 + b tau^2), so only b tau^2 / (1 + b tau^2) of the violation is
    corrected through u (8.3 % at the paper's b = 1) and the slack keeps V / (1 + b tau^2).
    The weight is traced: one compiled filter, vmapped over b."""
    st = jp.equilibrium(PARAMS)
    st = st.replace(v=st.v.at[3].set(st.v[3] + 2.0))  # HDV 3 closes in on the CAV
    k = cbf.gains(cbf.init_cbf_params(NF), PARAMS.dt)
    f_hat, u_rl, tau = jnp.zeros(5), -3.0, float(PARAMS.tau)
    t = cbf.cbf_terms(st.s, st.v, f_hat, k, PARAMS.cav, PARAMS.tau, PARAMS.a_min, PARAMS.a_max)
    violation = -(float(t.c_followers[0]) + tau * u_rl)
    assert violation > 3.0 and float(t.c_followers[1]) + tau * u_rl > 0  # follower 3 only
    b = jnp.array([1.0, 3.0, 10.0])
    u, info = jax.jit(
        jax.vmap(
            lambda w: safety.safety_filter(
                u_rl, st, f_hat, k, PARAMS, method=method, slack_weight=w
            )
        )
    )(b)
    want = b * tau * violation / (1 + b * tau**2)
    assert float(jnp.max(u)) < min(float(PARAMS.a_max), float(t.ub_feas))  # no bound binds
    np.testing.assert_allclose(u - u_rl, want, rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(info.slack[:, 0], violation / (1 + b * tau**2), rtol=2e-5, atol=2e-5)
    np.testing.assert_allclose(float(want[0]) * tau / violation, 0.09 / 1.09, rtol=1e-6)
    with pytest.raises(ValueError, match="slack_weight must be > 0"):
        safety.safety_filter(u_rl, st, f_hat, k, PARAMS, method=method, slack_weight=0.0)


def test_a_far_off_follower_row_does_not_loosen_the_cav_row():
    """A state the falsifier found (jaxplatoon.falsify.guarantee): the CAV on its CBF's
    boundary under full throttle, a follower's gap at -696 m after a collision behind it.
    The polish's feasibility check once scaled with the largest |h| of all rows, accepted
    u = a_max 0.007 m/s^2 above the CAV's bound, and h_c left the safe set."""
    s = jnp.array([20.0, -132.7425, 6.1482, 14.7255, -696.373])
    v = jnp.array([6.0, 21.9916, 20.4938, 8.3725, 45.3999])
    st = jp.EnvState(s=s, v=v, t=jnp.int32(0))
    k = cbf.gains(cbf.init_cbf_params(NF), PARAMS.dt)
    f_hat = jp.true_accelerations(st, PARAMS)
    u, info = jax.jit(lambda: safety.safety_filter(5.0, st, f_hat, k, PARAMS))()
    u_exact, _ = safety.safety_filter(5.0, st, f_hat, k, PARAMS, method="exact")
    t = cbf.cbf_terms(s, v, f_hat, k, 2, PARAMS.tau, PARAMS.a_min, PARAMS.a_max)
    assert float(t.ub_cbf) < 5.0 - 1e-3  # the CAV's row binds, not the actuator's
    assert not bool(info.infeasible)
    assert float(u) <= float(t.ub_cbf) + 1e-5
    np.testing.assert_allclose(float(u), float(u_exact), atol=1e-5)


def test_mean_then_sample_is_the_layer_at_the_mean_then_at_the_sample():
    """The two solves of :func:`safety.mean_then_sample` (one traced layer, two scan trips)
    equal two calls of the layer, under jit and vmap, on states where the rows bind."""
    action = safety.make_safe_action("ipm")
    theta = safety.initial_theta(PARAMS)
    states = [_state(s_c=s_c) for s_c in (4.0, 8.0, 12.0, 30.0)]
    st = jax.tree.map(lambda *x: jnp.stack(x), *states)
    mu = jnp.array([3.0, -1.0, 2.5, 0.5])
    noise = jnp.array([0.4, -0.2, 1.5, -3.0])
    f_hat = jnp.zeros((4, PARAMS.n))

    def both(mu, z, st, f):
        return safety.mean_then_sample(action, theta, mu, lambda m: m + z, st, f, PARAMS)

    mu_s, info_mean, a, u, info = jax.jit(jax.vmap(both))(mu, noise, st, f_hat)

    def two_calls(mu, z, st, f):
        m_s, i_m = action(theta, mu, st, f, PARAMS)
        u, i = action(theta, m_s + z, st, f, PARAMS)
        return m_s, i_m, m_s + z, u, i

    want = jax.jit(jax.vmap(two_calls))(mu, noise, st, f_hat)
    mine = jax.tree.leaves((mu_s, info_mean, a, u, info))
    for got, ref in zip(mine, jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    assert bool(jnp.any(jnp.abs(u - a) > 1e-2))  # the layer corrected some sample
