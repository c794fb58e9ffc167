"""The structured (arrowhead) IPM of the safety layer: agreement with the exact oracle and
with the generic dense solver, gradients, layouts, early finishing, robustness."""

import jax
import jax.extend.core
import jax.numpy as jnp
import numpy as np
import pytest

from jaxplatoon import cbf, testing
from jaxplatoon.qp import arrow, solve_qp

N_INSTANCES = 12_000


def _feasible(t):
    return cbf.feasible_surrogate(t)[0]


def _u_arrow(**opts):
    def f(t, u_rl):
        (du, _), _ = arrow.solve(cbf.arrow_form(_feasible(t), u_rl), **opts)
        return u_rl + du

    return f


@pytest.fixture(scope="module")
def instances():
    with jax.enable_x64(True):
        t64, u64, kind = testing.random_cbf_instances(
            jax.random.key(0), N_INSTANCES, dtype=jnp.float64
        )
        t64 = jax.tree.map(np.asarray, t64)
    return t64, np.asarray(u64), np.asarray(kind)


def _oracle(t, u):
    """The float64 exact solution of exactly the given (possibly rounded) data."""
    with jax.enable_x64(True):
        t = jax.tree.map(lambda a: jnp.asarray(np.asarray(a, np.float64)), t)
        u = jnp.asarray(np.asarray(u, np.float64))
        return np.asarray(jax.jit(jax.vmap(lambda t, u: cbf.solve_exact(_feasible(t), u)))(t, u))


def test_float32_agrees_with_exact_float64_oracle(instances):
    t64, u64, kind = instances
    t32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), t64)
    u32 = jnp.asarray(u64, jnp.float32)
    u = np.asarray(jax.jit(jax.vmap(_u_arrow()))(t32, u32), np.float64)
    err = np.abs(u - _oracle(t32, u32))
    for k, name in enumerate(testing.KINDS):
        assert err[kind == k].max() <= 1e-4, (name, err[kind == k].max())


def test_float64_agrees_with_exact_to_1e8(instances):
    t64, u64, kind = instances

    def f(t, u_rl):
        (du, _), info = arrow.solve(cbf.arrow_form(_feasible(t), u_rl))
        return u_rl + du, info.converged

    with jax.enable_x64(True):
        u, converged = jax.jit(jax.vmap(f))(jax.tree.map(jnp.asarray, t64), jnp.asarray(u64))
    err = np.abs(np.asarray(u) - _oracle(t64, u64))
    assert err.max() <= 1e-8, (err.max(), testing.KINDS[kind[np.argmax(err)]])
    assert np.asarray(converged).mean() > 0.99


def _random_arrow_qps(key, batch, p=6, dtype=jnp.float64):
    """Random strictly convex arrowhead QPs with x = 0, y = 0 strictly feasible; a third of
    the rows touch only x (e = 0), and a third of the rows of the rest are scaled so the
    unconstrained minimiser violates them (active rows)."""
    ks = jax.random.split(key, 6)
    q0 = jax.random.uniform(ks[0], (batch,), dtype, 0.5, 3.0)
    d = jax.random.uniform(ks[1], (batch, p), dtype, 0.5, 3.0)
    a = jax.random.normal(ks[2], (batch, p), dtype)
    e = jnp.where(jnp.arange(p) % 3 == 0, 0.0, jax.random.normal(ks[3], (batch, p), dtype))
    h = jax.random.uniform(ks[4], (batch, p), dtype, 0.05, 2.0)
    return arrow.ArrowQP(q0, d, a, e, h)


def _dense(qp: arrow.ArrowQP):
    """``(Q, G)`` of the same QP in dense form."""
    Q = jnp.diag(jnp.concatenate([qp.q0[None], qp.d]))
    G = jnp.concatenate([qp.a[:, None], jnp.diag(qp.e)], axis=1)
    return Q, G


def test_agrees_with_the_generic_dense_solver_on_random_arrowhead_qps():
    """``min 1/2 (w - w0)'Q(w - w0) s.t. G w <= h`` (w0 random, so rows are active) by the
    arrowhead IPM on the shifted variable ``v = w - w0`` against the dense IPM with the
    linear term ``-Q w0``, float64."""
    with jax.enable_x64(True):
        B, p = 3000, 6
        qp = _random_arrow_qps(jax.random.key(3), B, p)
        shift = jax.random.normal(jax.random.key(4), (B, 1 + p), jnp.float64) * 3.0
        w0 = shift

        def arrow_solution(qp, w0):
            moved = qp._replace(h=qp.h - qp.a * w0[0] - qp.e * w0[1:])
            (x, y), info = arrow.solve(moved)
            return jnp.concatenate([x[None], y]) + w0, info.converged

        def dense_solution(qp, w0):
            Q, G = _dense(qp)
            return solve_qp(Q, -Q @ w0, G, qp.h, max_iter=40)

        w_a, conv = jax.jit(jax.vmap(arrow_solution))(qp, w0)
        w_d = jax.jit(jax.vmap(dense_solution))(qp, w0)
        slack = (
            np.asarray(qp.h)
            - np.einsum("bp,b->bp", np.asarray(qp.a), np.asarray(w_a[:, 0]))
            - np.asarray(qp.e) * np.asarray(w_a[:, 1:])
        )
        assert (slack < 1e-7).any(axis=1).mean() > 0.5  # most problems have active rows
        np.testing.assert_allclose(np.asarray(w_a), np.asarray(w_d), atol=1e-7)
        assert np.asarray(conv).all()


def _fd(f, x, eps):
    return (f(x + eps) - f(x - eps)) / (2 * eps)


@pytest.mark.parametrize("polished", [True, False])
def test_gradients_match_finite_differences(polished):
    """d (x, y) / d(q0, d, a, e, h) by the polished closed form and by the KKT VJP against
    central differences of the float64 solution, on an instance with active rows of both
    kinds (one touching only x, one with its private variable)."""
    with jax.enable_x64(True):
        qp = arrow.ArrowQP(
            q0=jnp.float64(2.0),
            d=jnp.array([1.0, 2.0, 1.5, 1.0]),
            a=jnp.array([1.0, -3.0, -0.5, -1.0]),
            e=jnp.array([0.0, -1.0, -1.0, 0.0]),
            h=jnp.array([1.2, -6.0, 0.4, 5.0]),
        )
        rng = np.random.default_rng(0)
        c = jnp.asarray(rng.normal(size=5))

        @jax.jit
        def loss(qp):
            (x, y), _ = arrow.solve(qp, polished=polished, tol=1e-13, max_iter=40)
            return c[0] * x + c[1:] @ y

        (x, y), _ = arrow.solve(qp, tol=1e-13, max_iter=40)
        active = np.asarray(qp.h - qp.a * x - qp.e * y) < 1e-9
        assert active[0] and active[1] and not active[3]  # x-only and private rows active
        g = jax.jit(jax.grad(loss))(qp)
        flat, unravel = jax.flatten_util.ravel_pytree(qp)
        g_flat, _ = jax.flatten_util.ravel_pytree(g)
        structural = jax.flatten_util.ravel_pytree(
            jax.tree.map(jnp.zeros_like, qp)._replace(e=(qp.e == 0).astype(jnp.float64))
        )[0]
        checked = 0
        for i in range(flat.size):
            if structural[i]:  # e_r = 0 marks a row without a private variable: not data
                continue
            e_i = jnp.zeros_like(flat).at[i].set(1.0)
            fd = _fd(lambda s, e_i=e_i: float(loss(unravel(flat + s * e_i))), 0.0, 1e-6)
            np.testing.assert_allclose(float(g_flat[i]), fd, rtol=1e-5, atol=1e-6)
            checked += abs(fd) > 1e-3
        assert checked >= 5  # a_0, h_0 (x on its bound); a_1, e_1, h_1 (the slack y_1)


@pytest.mark.optimised_build  # three programs, one solution bit for bit
def test_rows_first_batches_equal_vmap_and_nested_vmap():
    """Calling the solver on (p, batch) rows-first arrays, vmapping it over problems (the
    custom batching rule, with an unbatched argument) and vmapping twice give the same
    solution."""
    t, u, _ = testing.random_cbf_instances(jax.random.key(7), 64)
    qps = jax.vmap(lambda t, u: cbf.arrow_form(_feasible(t), u))(t, u)
    solve = lambda qp: arrow.solve(qp)[0]  # noqa: E731
    x_v, y_v = jax.jit(jax.vmap(solve))(qps)
    rows_first = arrow.ArrowQP(qps.q0, *(v.T for v in qps[1:]))
    x_r, y_r = jax.jit(solve)(rows_first)
    np.testing.assert_array_equal(np.asarray(x_v), np.asarray(x_r))
    np.testing.assert_array_equal(np.asarray(y_v), np.asarray(y_r.T))
    nested = jax.tree.map(lambda v: v.reshape((8, 8, *v.shape[1:])), qps)
    x_n, _ = jax.jit(jax.vmap(jax.vmap(solve)))(nested)
    np.testing.assert_array_equal(np.asarray(x_n).ravel(), np.asarray(x_v))
    # q0 shared by all problems: an unbatched argument of the batching rule
    in_axes = (arrow.ArrowQP(None, 0, 0, 0, 0),)
    shared = qps._replace(q0=qps.q0[0])
    x_s, _ = jax.jit(jax.vmap(solve, in_axes=in_axes))(shared)
    np.testing.assert_array_equal(np.asarray(x_s), np.asarray(x_v))


def test_large_batches_run_block_by_block_with_the_same_solutions(monkeypatch):
    """Under vmap a batch above ``BLOCK_LANES`` runs as a ``lax.map`` over blocks (as many
    as divide the batch, else padded to whole blocks): the same solutions (to round-off:
    XLA fuses the loop inside the map differently), iteration counts and flags as one
    loop, nested vmaps included."""
    t, u, _ = testing.random_cbf_instances(jax.random.key(8), 203)
    qps = jax.vmap(lambda t, u: cbf.arrow_form(_feasible(t), u))(t, u)

    def solve(qp):
        (x, y), info = arrow.solve(qp)
        return x, y, info.iterations, info.converged

    def scans(fn, *args):  # the lengths of every lax.map (a scan without a carry), nested too
        def walk(jaxpr):
            for e in jaxpr.eqns:
                if e.primitive.name == "scan" and e.params["num_carry"] == 0:
                    yield e.params["length"]
                for v in e.params.values():
                    for sub in v if isinstance(v, tuple | list) else (v,):
                        if isinstance(sub, jax.extend.core.ClosedJaxpr):
                            yield from walk(sub.jaxpr)
                        elif isinstance(sub, jax.extend.core.Jaxpr):
                            yield from walk(sub)

        return list(walk(jax.make_jaxpr(fn)(*args).jaxpr))

    def one():  # a new function each time: jit caches traces per function, not per global
        return jax.vmap(lambda qp: solve(qp))

    whole = jax.jit(one())(qps)
    assert scans(one(), qps) == []  # 203 <= 1024: one loop
    monkeypatch.setattr(arrow, "BLOCK_LANES", 48)
    assert scans(one(), qps) == [7]  # 203 = 7 x 29: 7 blocks, no padding
    head = jax.tree.map(lambda v: v[:199], qps)
    assert scans(one(), head) == [5]  # 199 is prime: 5 blocks of 40, one lane of padding
    assert jax.jit(one())(jax.tree.map(lambda v: v[:0], qps))[0].shape == (0,)  # empty
    runs = [(jax.jit(one())(qps), slice(None)), (jax.jit(one())(head), slice(0, 199))]
    monkeypatch.setattr(arrow, "BLOCK_LANES", 16)  # nested (7, 29): each 29 in 2 blocks of 15
    grid = jax.tree.map(lambda v: v.reshape(7, 29, *v.shape[1:]), qps)
    nested = jax.vmap(one())
    assert scans(nested, grid) == [2]
    flat = [np.asarray(v).reshape(203, *v.shape[2:]) for v in jax.jit(nested)(grid)]
    for got, lanes in (*runs, (flat, slice(None))):
        want = [np.asarray(v)[lanes] for v in whole]
        np.testing.assert_allclose(np.asarray(got[0]), want[0], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(got[1]), want[1], rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(got[2]), want[2])
        np.testing.assert_array_equal(np.asarray(got[3]), want[3])
    assert np.asarray(whole[3]).all() and len(set(np.asarray(whole[2]).tolist())) > 1


def test_finishing_early_returns_the_same_solution_in_fewer_iterations(instances):
    t64, u64, _ = instances
    t = jax.tree.map(lambda a: jnp.asarray(a[:4096], jnp.float32), t64)
    u = jnp.asarray(u64[:4096], jnp.float32)

    def run(finish_early):
        def f(t, u):
            (du, _), info = arrow.solve(cbf.arrow_form(_feasible(t), u), finish_early=finish_early)
            return u + du, info.iterations

        return jax.jit(jax.vmap(f))(t, u)

    u_early, it_early = run(True)
    u_full, it_full = run(False)
    np.testing.assert_allclose(np.asarray(u_early), np.asarray(u_full), atol=2e-5)
    assert (np.asarray(it_early) <= np.asarray(it_full)).all()
    assert np.asarray(it_early).mean() < np.asarray(it_full).mean()


def test_no_nan_in_values_or_gradients_on_hard_float32_instances():
    """Values and gradients finite on 100,000 float32 instances, the six generator kinds and
    the same pushed to extremes (:func:`jaxplatoon.testing.harder_instances`)."""
    f = jax.jit(jax.vmap(_u_arrow()))
    grad_f = jax.jit(jax.vmap(jax.grad(_u_arrow(), argnums=(0, 1))))
    for i, hard in enumerate((False, True)):
        t, u, _ = testing.random_cbf_instances(jax.random.key(100 + i), 50_000)
        if hard:
            t, u = testing.harder_instances(t, u, jax.random.key(200))
        assert np.isfinite(np.asarray(f(t, u))).all()
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(grad_f(t, u)))
