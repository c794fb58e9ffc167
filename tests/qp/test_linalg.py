"""The unrolled small linear algebra against NumPy, under vmap."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon.qp import linalg


def _spd(key, n, k):
    a = jax.random.normal(key, (n, k, k), jnp.float64)
    return a @ jnp.swapaxes(a, 1, 2) + 0.5 * jnp.eye(k)


def test_cholesky_and_solve_agree_with_numpy_under_vmap():
    jax.config.update("jax_enable_x64", True)
    try:
        H = _spd(jax.random.key(0), 64, 4)
        b = jax.random.normal(jax.random.key(1), (64, 4), jnp.float64)

        def one(H, b):
            L = linalg.cholesky(linalg.rows(H, 4, 4))
            return jnp.stack([jnp.stack(r) for r in _dense(L)]), jnp.stack(
                linalg.cho_solve(L, [b[i] for i in range(4)])
            )

        L, x = jax.jit(jax.vmap(one))(H, b)
        np.testing.assert_allclose(L, np.linalg.cholesky(np.asarray(H)), rtol=1e-12, atol=1e-12)
        want = np.linalg.solve(np.asarray(H), np.asarray(b)[..., None])[..., 0]
        np.testing.assert_allclose(x, want, rtol=1e-10, atol=1e-10)
    finally:
        jax.config.update("jax_enable_x64", False)


def _dense(L):
    zero = jnp.zeros_like(L[0][0])
    return [[zero if v is None else v for v in row] for row in L]


def test_a_matrix_that_is_not_positive_definite_is_non_finite_unless_floored():
    H = [[jnp.float32(1.0), jnp.float32(2.0)], [jnp.float32(2.0), jnp.float32(1.0)]]
    plain = linalg.cholesky(H)
    floored = linalg.cholesky(H, floor=True)
    assert not np.isfinite(float(plain[1][1]))
    assert np.isfinite(float(floored[1][1])) and float(floored[1][1]) > 0


def test_normal_matrix_and_products_match_their_definitions():
    rng = np.random.default_rng(0)
    Q, G, w, x = rng.normal(size=(3, 3)), rng.normal(size=(5, 3)), rng.random(5), rng.normal(size=3)
    Qe, Ge = linalg.rows(Q, 3, 3), linalg.rows(G, 5, 3)
    N = np.array([[float(v) for v in row] for row in linalg.normal_matrix(Qe, Ge, list(w))])
    np.testing.assert_allclose(N, Q + G.T @ np.diag(w) @ G, rtol=1e-12)
    np.testing.assert_allclose([float(v) for v in linalg.matvec(Ge, list(x))], G @ x, rtol=1e-12)
    y = rng.normal(size=5)
    np.testing.assert_allclose([float(v) for v in linalg.rmatvec(Ge, list(y))], G.T @ y, rtol=1e-12)
