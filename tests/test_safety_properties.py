"""Property-based tests of the safety layer (hypothesis): over finite inputs, including
extreme states (spacings at or below 0, speeds of 0 or far above v_max), the action is
finite and within [a_min, a_max], the CAV's CBF holds wherever the QP is feasible, and the
gradients are finite; any non-finite input gives the flagged fallback, never a NaN."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxplatoon as jp
from jaxplatoon import cbf, safety

# the paper's barrier (h_c = s_c - tau v_c): these tests check its rows; the default is robust
PAPER = jp.PlatoonConfig(barrier="paper")
PARAMS = jp.make_params(PAPER)
N, NF = 5, 2
SETTINGS = settings(
    max_examples=150, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)


def _floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, width=32)


def _inputs():
    return st.tuples(
        _floats(-1e3, 1e3),  # u_rl
        st.lists(_floats(-50.0, 200.0), min_size=N, max_size=N),  # spacings
        st.lists(_floats(0.0, 60.0), min_size=N, max_size=N),  # speeds
        st.lists(_floats(-20.0, 20.0), min_size=N, max_size=N),  # f_hat
        st.lists(_floats(-8.0, 8.0), min_size=NF + 2, max_size=NF + 2),  # raw CBF gains
    )


def _theta(raw):
    raw = jnp.asarray(raw, jnp.float32)
    return cbf.CBFParams(raw[0], raw[1 : 1 + NF], raw[-1])


@pytest.fixture(scope="module", params=["ipm", "exact"])
def layer(request):
    method = request.param

    def f(u_rl, s, v, f_hat, theta):
        state = jp.EnvState(s=s, v=v, t=jnp.int32(0))
        return safety.safe_action(theta, u_rl, state, f_hat, PARAMS, method)

    def grads(u_rl, s, v, f_hat, theta):
        return jax.grad(lambda *a: f(*a)[0], argnums=(0, 1, 2, 3, 4))(u_rl, s, v, f_hat, theta)

    return jax.jit(f), jax.jit(grads)


def _call(fn, u_rl, s, v, f_hat, raw):
    args = (jnp.float32(u_rl), jnp.asarray(s, jnp.float32), jnp.asarray(v, jnp.float32))
    return fn(*args, jnp.asarray(f_hat, jnp.float32), _theta(raw))


@SETTINGS
@given(_inputs())
def test_finite_inputs_give_a_bounded_action_the_cav_cbf_and_finite_gradients(layer, x):
    f, grads = layer
    u, info = _call(f, *x)
    u = float(u)
    assert np.isfinite(u) and -5.0 - 1e-5 <= u <= 5.0 + 1e-5
    assert not bool(info.invalid)
    if not bool(info.infeasible):
        # the CAV row: tau u <= v_{c-1} - v_c + k_c h_c, to the float32 round-off of its terms
        _, s, v, _, raw = x
        k = cbf.gains(_theta(raw), PARAMS.dt)
        rhs = v[1] - v[2] + float(k.k_cav) * (s[2] - 0.3 * v[2])
        scale = 1.0 + abs(v[1]) + abs(v[2]) + float(k.k_cav) * (abs(s[2]) + 0.3 * abs(v[2]))
        assert 0.3 * u <= rhs + 1e-5 * scale, (0.3 * u, rhs)
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(_call(grads, *x)))


@SETTINGS
@given(_inputs(), st.integers(0, 3 * N), st.sampled_from([np.nan, np.inf, -np.inf]))
def test_a_non_finite_input_gives_the_flagged_fallback(layer, x, where, bad):
    f, grads = layer
    u_rl, s, v, f_hat, raw = (list(p) if isinstance(p, list) else p for p in x)
    if where == 0:
        u_rl = bad
    elif where <= N:
        s[where - 1] = bad
    elif where <= 2 * N:
        v[where - 1 - N] = bad
    else:
        f_hat[where - 1 - 2 * N] = bad
    u, info = _call(f, u_rl, s, v, f_hat, raw)
    assert float(u) == -5.0
    assert bool(info.invalid) and bool(info.infeasible)
    assert all(np.isfinite(np.asarray(leaf)).all() for leaf in jax.tree.leaves(info))
    g = _call(grads, u_rl, s, v, f_hat, raw)
    assert all((np.asarray(leaf) == 0).all() for leaf in jax.tree.leaves(g))


def test_safe_policy_falls_back_on_a_nan_observation_and_a_nan_command():
    """A policy that answers NaN (here: from a NaN in its observation) behind the layer
    executes a_min, flagged, and the rollout stays finite; the unfiltered identity layer
    (PPO's) does the same for a non-finite command."""

    def broken(obs):
        return jnp.sum(obs) * jnp.nan

    state = jp.equilibrium(PARAMS)
    obs = jp.observation(state, PARAMS).at[0].set(jnp.nan)
    u, extras = jax.jit(jp.safe_policy(broken))(jax.random.key(0), obs, state, PARAMS)
    assert float(u) == -5.0 and bool(extras["infeasible"])
    traj, m = jp.simulate(jp.safe_policy(broken), PARAMS, jax.random.key(0), steps=50)
    assert np.isfinite(np.asarray(traj.s)).all() and int(m["infeasible"][0]) == 50
    u, info = safety.no_safety_layer(None, jnp.inf, state, None, PARAMS)
    assert float(u) == -5.0 and bool(info.invalid) and np.isfinite(float(info.u_safe))
