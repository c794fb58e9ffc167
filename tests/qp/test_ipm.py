"""The QP solvers: agreement with the exact oracle and qpax, KKT, gradients, robustness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplatoon import cbf, testing
from jaxplatoon.qp import ipm, solve_qp

N_INSTANCES = 12_000


def _feasible(t):
    """The surrogate the safety filter solves in infeasible lanes (hard bounds relaxed)."""
    return cbf.feasible_surrogate(t)[0]


def _solve_u(method, **opts):
    def f(t, u_rl):
        t = _feasible(t)
        Q, q, G, h = cbf.qp_matrices(t, u_rl)
        return u_rl + solve_qp(Q, q, G, h, method=method, **opts)[0]

    return jax.jit(jax.vmap(f))


@pytest.fixture(scope="module")
def instances():
    with jax.enable_x64(True):
        t64, u64, kind = testing.random_cbf_instances(
            jax.random.key(0), N_INSTANCES, dtype=jnp.float64
        )
        exact64 = np.asarray(
            jax.jit(jax.vmap(lambda t, u: cbf.solve_exact(_feasible(t), u)))(t64, u64)
        )
        t64 = jax.tree.map(np.asarray, t64)
        u64 = np.asarray(u64)
    return t64, u64, np.asarray(kind), exact64


def test_ipm_float32_agrees_with_exact_float64_oracle(instances):
    t64, u64, kind, exact64 = instances
    t32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), t64)
    # the float32 problem is the float64 one rounded; compare with the oracle of that data
    with jax.enable_x64(True):
        t_r = jax.tree.map(lambda a: jnp.asarray(np.asarray(a, np.float64)), t32)
        u_r = jnp.asarray(np.asarray(jnp.asarray(u64, jnp.float32), np.float64))
        oracle = np.asarray(
            jax.jit(jax.vmap(lambda t, u: cbf.solve_exact(_feasible(t), u)))(t_r, u_r)
        )
    u_ipm = np.asarray(_solve_u("ipm")(t32, jnp.asarray(u64, jnp.float32)), np.float64)
    err = np.abs(u_ipm - oracle)
    for k, name in enumerate(testing.KINDS):
        assert err[kind == k].max() <= 1e-4, (name, err[kind == k].max())
    assert np.isfinite(u_ipm).all()


def test_ipm_float64_agrees_with_exact_to_1e8(instances):
    t64, u64, kind, exact64 = instances
    with jax.enable_x64(True):
        u_ipm = np.asarray(_solve_u("ipm")(jax.tree.map(jnp.asarray, t64), jnp.asarray(u64)))
    err = np.abs(u_ipm - exact64)
    assert err.max() <= 1e-8, (err.max(), testing.KINDS[kind[np.argmax(err)]])


def test_qpax_implicit_agrees_with_exact(instances):
    t64, u64, kind, exact64 = instances
    sub = slice(0, 3000)
    with jax.enable_x64(True):
        t = jax.tree.map(lambda a: jnp.asarray(a[sub]), t64)
        u_qpax = np.asarray(_solve_u("qpax", backend="i")(t, jnp.asarray(u64[sub])))
    err = np.abs(u_qpax - exact64[sub])
    # qpax's own tolerance, loosest on the |u_rl| ~ 1e3 instances
    assert np.quantile(err, 0.99) <= 1e-3 and err.max() < 0.1


def test_ipm_satisfies_kkt_on_random_dense_qps():
    """An oracle-free check on generic problems: primal feasibility, dual feasibility,
    complementarity and stationarity of the returned point and multipliers."""
    with jax.enable_x64(True):
        key = jax.random.key(1)
        k1, k2, k3, k4 = jax.random.split(key, 4)
        B, m, p = 2000, 4, 7
        A = jax.random.normal(k1, (B, m, m))
        Q = A @ jnp.swapaxes(A, 1, 2) + 0.1 * jnp.eye(m)
        q = jax.random.normal(k2, (B, m)) * 3
        G = jax.random.normal(k3, (B, p, m))
        h = jax.random.uniform(k4, (B, p)) + 0.1  # x = 0 strictly feasible
        solve = jax.vmap(lambda *a: solve_qp(*a, return_info=True, max_iter=30))
        x, info = jax.jit(solve)(Q, q, G, h)
        x = np.asarray(x)
        slack = np.asarray(h) - np.einsum("bpm,bm->bp", G, x)
        assert slack.min() >= -1e-9
        # stationarity with the multipliers of the active set recovered by least squares
        grad = np.einsum("bij,bj->bi", Q, x) + np.asarray(q)
        act = slack < 1e-7
        worst = 0.0
        for b in range(B):
            Ga = np.asarray(G[b])[act[b]]
            if Ga.shape[0] == 0:
                worst = max(worst, np.abs(grad[b]).max())
                continue
            lam, *_ = np.linalg.lstsq(Ga.T, -grad[b], rcond=None)
            assert lam.min() >= -1e-6
            worst = max(worst, np.abs(grad[b] + Ga.T @ lam).max())
        assert worst <= 1e-7
        assert float(info.converged.mean()) > 0.99  # the polish finishes the rest


@pytest.fixture(scope="module")
def dense_qps():
    """3,000 random strictly convex QPs (3 variables, 6 rows) with tight rows and degenerate
    vertices, and the enumeration oracle's solutions of them in float64 and of their
    float32 roundings."""
    with jax.enable_x64(True):
        Q, q, G, h, x_star = testing.random_dense_qps(jax.random.key(11), 3000, dtype=jnp.float64)
        data64 = [np.asarray(a) for a in (Q, q, G, h)]
    data32 = [a.astype(np.float32) for a in data64]
    oracle64, viol64, _ = testing.dense_qp_oracle(*data64)
    oracle32, _, _ = testing.dense_qp_oracle(*data32)
    np.testing.assert_allclose(oracle64, np.asarray(x_star), atol=1e-9)  # the oracle is right
    assert viol64.max() < 1e-12
    return data64, data32, oracle64, oracle32


def _rel_err(x, oracle):
    return np.abs(np.asarray(x, np.float64) - oracle).max(1) / (1 + np.abs(oracle).max(1))


def test_generic_defaults_solve_generic_and_degenerate_qps(dense_qps):
    """At its default settings the generic solver reaches 1e-8 relative error in float64 on
    every problem, degenerate vertices included, and 1e-4 in float32 on all but at most one
    in a thousand (a nearly degenerate vertex where float32 round-off of G x cannot tell two
    active sets apart), never worse than 1e-3."""
    data64, data32, oracle64, oracle32 = dense_qps
    solve = jax.jit(jax.vmap(lambda *a: solve_qp(*a)))
    with jax.enable_x64(True):
        err64 = _rel_err(solve(*map(jnp.asarray, data64)), oracle64)
    err32 = _rel_err(solve(*map(jnp.asarray, data32)), oracle32)
    assert err64.max() <= 1e-8, err64.max()
    assert np.mean(err32 > 1e-4) <= 1e-3 and err32.max() <= 1e-3, (
        np.sum(err32 > 1e-4),
        err32.max(),
    )
    degenerate = (np.abs(data64[3] - np.einsum("bpm,bm->bp", data64[2], oracle64)) < 1e-9).sum(
        1
    ) > 3
    assert degenerate.sum() > 100  # the set holds many degenerate vertices


def _fd(f, x, eps):
    return (f(x + eps) - f(x - eps)) / (2 * eps)


@pytest.mark.parametrize("polish", [True, False])
def test_generic_qp_gradients_match_finite_differences(polish):
    """d x / d(Q, q, G, h) by the IPM (polished and custom_vjp paths) against central
    finite differences of the float64 solution."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        m, p = 3, 5
        A = rng.normal(size=(m, m))
        Q = jnp.asarray(A @ A.T + np.eye(m))
        q = jnp.asarray(rng.normal(size=m) * 2)
        G = jnp.asarray(rng.normal(size=(p, m)))
        h = jnp.asarray(rng.uniform(0.1, 1.0, size=p))
        c = jnp.asarray(rng.normal(size=m))

        @jax.jit
        def loss(Q, q, G, h):
            return c @ solve_qp(Q, q, G, h, polish=polish, tol=1e-13)

        grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(Q, q, G, h)
        assert all(np.isfinite(np.asarray(g)).all() for g in grads)
        x, info = solve_qp(Q, q, G, h, return_info=True)
        active = np.asarray(info.s) < 1e-6
        assert 0 < active.sum() < p  # a non-trivial active set
        args = [Q, q, G, h]
        for i, g in enumerate(grads):
            for _ in range(2):  # random directions; symmetric ones for Q
                D = rng.normal(size=args[i].shape)
                if i == 0:
                    D = 0.5 * (D + D.T)

                def f(e, i=i, D=D):
                    a = list(args)
                    a[i] = args[i] + e * jnp.asarray(D)
                    return float(loss(*a))

                np.testing.assert_allclose(
                    float(jnp.sum(g * D)), _fd(f, 0.0, 1e-6), rtol=1e-5, atol=1e-7
                )


def test_ipm_no_nan_on_hard_float32_instances():
    """Values and gradients finite on 100,000 float32 instances: the six generator kinds
    (infeasible lanes through the filter's surrogate) and the same pushed to extremes."""
    f = _solve_u("ipm")
    grad_f = jax.jit(
        jax.vmap(
            jax.grad(
                lambda t, u: jnp.sum(u + solve_qp(*cbf.qp_matrices(_feasible(t), u))[0]),
                argnums=(0, 1),
            )
        )
    )
    for i, hard in enumerate((False, True)):
        t, u, _ = testing.random_cbf_instances(jax.random.key(100 + i), 50_000)
        if hard:
            t, u = testing.harder_instances(t, u, jax.random.key(200))
        assert np.isfinite(np.asarray(f(t, u))).all()
        gt, gu = grad_f(t, u)
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves((gt, gu)))


def test_ipm_freezes_converged_lanes_and_reports_status():
    """A lane that converged within 6 iterations holds exactly the same iterate whether the
    batch stops at 6 iterations or runs on to 60 for slower lanes; the status counts only
    the iterations that moved a lane, and s, z stay interior."""
    t, u, _ = testing.random_cbf_instances(jax.random.key(5), 600)

    def raw(t, u, max_iter):
        Q, q, G, h = cbf.qp_matrices(_feasible(t), u)
        return ipm.ipm_solve(Q, q, G, h, max_iter=max_iter, tol=1e-6, unroll=1)

    x6, i6 = jax.jit(jax.vmap(lambda t, u: raw(t, u, 6)))(t, u)
    x60, i60 = jax.jit(jax.vmap(lambda t, u: raw(t, u, 60)))(t, u)
    early = np.asarray(i6.converged)
    assert 0.2 < early.mean() and np.asarray(i60.iterations).max() > 6  # both kinds exist
    for a, b in ((x6, x60), (i6.s, i60.s), (i6.z, i60.z), (i6.iterations, i60.iterations)):
        np.testing.assert_array_equal(np.asarray(a)[early], np.asarray(b)[early])
    assert (np.asarray(i6.iterations)[early] <= 6).all()
    assert float(i60.converged.mean()) > 0.95
    assert np.asarray(i60.s).min() > 0 and np.asarray(i60.z).min() > 0  # stayed interior


def test_solve_qp_errors_name_the_problem():
    Q, q = jnp.eye(2), jnp.zeros(2)
    with pytest.raises(ValueError, match="shapes"):
        solve_qp(Q, q, jnp.ones((3, 3)), jnp.ones(3))
    with pytest.raises(ValueError, match="method"):
        solve_qp(Q, q, jnp.ones((1, 2)), jnp.ones(1), method="osqp")
    with pytest.raises(ValueError, match="unknown ipm options"):
        solve_qp(Q, q, jnp.ones((1, 2)), jnp.ones(1), tolerance=1e-3)


def test_polish_is_exact_on_a_vertex():
    # min (x-3)^2 + (y-3)^2, x <= 1, y <= 2: solution (1, 2)
    Q = 2 * jnp.eye(2)
    q = jnp.array([-6.0, -6.0])
    G = jnp.eye(2)
    h = jnp.array([1.0, 2.0])
    x, info = solve_qp(Q, q, G, h, return_info=True)
    np.testing.assert_allclose(x, [1.0, 2.0], atol=1e-6)
    xp, valid = ipm.polish(Q, q, G, h, info.z, info.s)
    assert bool(valid)
    np.testing.assert_array_equal(np.asarray(xp), [1.0, 2.0])
