"""The robust CAV barrier (jaxplatoon.barriers): its braking distance against an explicit
simulation, feasibility of braking and one-step invariance in discrete time for every
acceleration of the car ahead within its bound (hypothesis, through the simulator's own
transition), agreement of the layer's solvers, gradients, the random-braking regression
against the shipped safe_rl_si, and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxplatoon as jp
from jaxplatoon import barriers, cbf, cli, env, safety
from jaxplatoon.scenarios import Profile

SETTINGS = settings(
    max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
TOL = 1e-3  # m: float32 round-off of h_r (terms of ~100 m), far below the standstill gap


def _params(b_lead=5.0, **kw):
    return jp.make_params(jp.PlatoonConfig(barrier="robust", b_lead=b_lead, **kw))


def _euler_braking_distance(v, decel, dt):
    """The oracle: the simulator's update x += dt v, v = max(0, v - dt decel), step by step
    in float64, until the vehicle stands."""
    x, v = 0.0, float(v)
    while v > 0:
        x, v = x + dt * v, max(0.0, v - dt * decel)
    return x


def test_braking_distance_is_the_simulated_one_and_its_inverse_the_largest_speed():
    rng = np.random.default_rng(0)
    speeds = np.concatenate([rng.uniform(0, 40, 300), np.arange(0, 31) * 0.5, [0.0, 1e-3]])
    for decel in (3.0, 5.0, 8.0):
        dist = jax.vmap(barriers.braking_distance, in_axes=(0, None, None))
        d = np.asarray(dist(speeds, decel, 0.1))
        want = [_euler_braking_distance(v, decel, 0.1) for v in speeds]
        np.testing.assert_allclose(d, want, rtol=2e-6, atol=2e-5)
        inv = jax.vmap(barriers.max_speed_for, in_axes=(0, None, None))
        v_max = np.asarray(inv(jnp.asarray(d, jnp.float32), decel, 0.1))
        np.testing.assert_allclose(v_max, speeds, atol=2e-4)
        # the largest speed: within it the distance fits, just above it it does not
        assert (np.asarray(dist(v_max, decel, 0.1)) <= d + 1e-4).all()
        assert (np.asarray(dist(v_max + 1e-2, decel, 0.1)) > d).all()
    assert float(barriers.max_speed_for(0.0, 5.0, 0.1)) == 0.0


def _floats(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, width=32)


def _case():
    """A state (spacings, speeds of n = 5 within [0, 30]), the RL command, the CAV's raw
    gain, the car ahead's acceleration as a share of [-b_lead, a_max + 5] (beyond a_max
    too: only its braking is bounded) and b_lead."""
    return st.tuples(
        st.lists(_floats(0.5, 90.0), min_size=5, max_size=5),
        st.lists(_floats(0.0, 30.0), min_size=5, max_size=5),
        _floats(-50.0, 50.0),
        _floats(-8.0, 8.0),
        st.one_of(st.just(0.0), _floats(0.0, 1.0)),
        st.sampled_from([5.0, 6.0, 8.0, 3.0]),
    )


@pytest.fixture(scope="module")
def one_step():
    """The layer at a state, then the simulator's transition (explicit Euler, speed floor,
    the CAV's command saturated) with the car ahead (HDV 1) overridden to ``a_lead``."""

    def run(s, v, u_rl, raw_cav, share, b_lead):
        p = _params().replace(b_lead=b_lead)
        theta = cbf.init_cbf_params(2).replace(raw_cav=raw_cav)
        state = jp.EnvState(s=s, v=v, t=jnp.int32(0))
        u, info = safety.safe_action(theta, u_rl, state, jnp.zeros(5), p)
        terms = barriers.robust_terms(s, v, jnp.zeros(5), cbf.gains(theta, p.dt), p)
        a_lead = -b_lead + share * (b_lead + p.a_max + 5.0)
        lead = Profile(jnp.arange(5) == 1, jnp.full((5, 1), a_lead), 1000)
        nxt, _ = env.transition(state, u, 0.0, p.replace(disturbance=lead))
        gamma = cbf.gains(theta, p.dt).k_cav * p.dt
        return {
            "h": info.h_cav,
            "h_next": barriers.robust_h(nxt.s, nxt.v, p),
            "target": barriers.robust_target(info.h_cav, gamma),
            "infeasible": info.infeasible,
            "lower_bound": jnp.minimum(terms.ub_cbf, terms.ub_feas),
            "s_next": nxt.s[2],
        }

    return jax.jit(run)


@given(_case())
@SETTINGS
def test_robust_barrier_is_feasible_and_invariant_for_every_lead_braking_within_bound(one_step, c):
    """Anywhere (inside S or not) braking at a_min meets the hard rows, and the next h_r is
    at least the rows' target T(h_r) (>= 0 from inside S; outside it, no worse)."""
    s, v, u_rl, raw, share, b_lead = c
    f = jnp.float32
    out = one_step(jnp.asarray(s, f), jnp.asarray(v, f), f(u_rl), f(raw), f(share), f(b_lead))
    assert not bool(out["infeasible"])  # braking at a_min meets every hard row
    assert float(out["lower_bound"]) >= -5.0  # a_min = -5 itself is admissible
    assert float(out["h_next"]) >= float(out["target"]) - TOL
    if float(out["h"]) >= 0:  # from inside the safe set
        assert float(out["h_next"]) >= -TOL and float(out["s_next"]) >= 2.0 - TOL
        assert float(out["target"]) >= min(float(out["h"]), barriers.MARGIN) - 1e-6


def test_invariance_is_not_vacuous_on_the_boundary_the_layer_holds(one_step):
    """From a state on the safe set's boundary with the car ahead braking at its bound, the
    layer must brake (hard), and then h_r stays at the boundary, not above it."""
    p = _params()
    eq = jp.equilibrium(p)
    # put the CAV where h_r = 0: spacing = D_B(v_c) - D_b(v_l) + d0 with v_c > v_l
    v = eq.v.at[2].set(20.0)
    s_c = float(
        barriers.braking_distance(20.0, 5.0, 0.1) - barriers.braking_distance(15.0, 5.0, 0.1)
    )
    s = eq.s.at[2].set(s_c + 2.0)
    out = one_step(s, v, jnp.float32(3.0), jnp.float32(0.0), jnp.float32(0.0), jnp.float32(5.0))
    assert abs(float(out["h"])) < 1e-4
    assert float(out["lower_bound"]) == pytest.approx(-5.0, abs=1e-3)
    assert float(out["h_next"]) == pytest.approx(0.0, abs=TOL)


def test_round_off_at_standstill_leaves_the_layer_feasible():
    """The CAV standing d0 behind a stopped car ahead, a float32 ulp inside or outside the
    safe set (the state the guarantee's adversary reached): braking is admissible, not an
    infeasible QP. Outside S by a real shortfall (0.3 m/s there: the CAV will stop 3 cm
    inside d0) the rows ask only that h_r not fall, which braking at -3 m/s^2 meets."""
    p = _params()
    k = cbf.gains(cbf.init_cbf_params(2), p.dt)
    stopped = jnp.zeros(5, jnp.float32)
    for gap in (2.0, np.nextafter(np.float32(2.0), np.float32(3.0)),
                np.nextafter(np.float32(2.0), np.float32(0.0))):  # fmt: skip
        s = jnp.full(5, 20.0, jnp.float32).at[2].set(gap)
        t = barriers.robust_terms(s, stopped, stopped, k, p)
        assert not bool(cbf.is_infeasible(t)), gap
        assert float(cbf.upper_bound(t)) >= -5.0
    s = jnp.full(5, 20.0, jnp.float32).at[2].set(2.0)
    t = barriers.robust_terms(s, stopped.at[2].set(0.3), stopped, k, p)
    assert float(t.h_cav) == pytest.approx(-0.03, abs=1e-5)
    assert not bool(cbf.is_infeasible(t))
    assert float(cbf.upper_bound(t)) == pytest.approx(-3.0, abs=1e-4)


def test_the_rows_hold_a_margin_against_round_off_once_there():
    """Above MARGIN the CAV row is the discrete-time CBF of h_r - MARGIN: a state at h_r =
    MARGIN riding the worst case (car ahead at -b_lead, the command at a_max) stays at
    MARGIN step after step, so float32 round-off (~1e-5 m a step) never reaches S's edge."""
    p = _params()
    theta = safety.initial_theta(p)
    k = cbf.gains(theta, p.dt)
    v = jnp.full(5, 25.0, jnp.float32)
    gap = barriers.MARGIN + 2.0  # h_r = MARGIN at equal speeds
    state = jp.EnvState(s=jnp.full(5, 20.0).at[2].set(gap), v=v, t=jnp.int32(0))
    lead = Profile(jnp.arange(5) == 1, jnp.full((5, 1), -5.0), 1000)
    pd = p.replace(disturbance=lead)

    def step(state, _):
        u, info = safety.safe_action(theta, jnp.float32(5.0), state, jnp.zeros(5), p)
        nxt, _ = env.transition(state, u, 0.0, pd)
        return nxt, (info.h_cav, info.infeasible)

    _, (h, infeasible) = jax.lax.scan(step, state, None, 80)  # to a standstill and on
    assert float(k.k_cav * p.dt) > 0.99 and not bool(np.any(infeasible))
    np.testing.assert_allclose(np.asarray(h), barriers.MARGIN, atol=1e-4)


# qpax, the third-party solver, stops 0.17 m/s^2 short of the exact solution at one of these
# states in the tests' quick build (tests/conftest.py): its float32 iterates are that close
@pytest.mark.parametrize("method", ["ipm", pytest.param("qpax", marks=pytest.mark.optimised_build)])
def test_solvers_agree_with_the_exact_solution_under_the_robust_barrier(method):
    p = _params(6.0)
    keys = jax.random.split(jax.random.key(2), 4)
    s = 20.0 + 8.0 * jax.random.normal(keys[0], (256, 5))
    v = jnp.clip(15.0 + 3.0 * jax.random.normal(keys[1], (256, 5)), 0.0, 30.0)
    u_rl = 3.0 * jax.random.normal(keys[2], (256,))
    k = cbf.gains(cbf.init_cbf_params(2), p.dt)

    def one(method, s, v, u):
        state = jp.EnvState(s=s, v=v, t=jnp.int32(0))
        return safety.safety_filter(u, state, jnp.zeros(5), k, p, method=method)

    f = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)), static_argnums=0)
    u_exact, info = f("exact", s, v, u_rl)
    u_m, _ = f(method, s, v, u_rl)
    feasible = ~np.asarray(info.infeasible)
    assert feasible.mean() > 0.5
    np.testing.assert_allclose(np.asarray(u_m)[feasible], np.asarray(u_exact)[feasible], atol=2e-3)
    moved = np.abs(np.asarray(info.u_safe)[feasible]) > 1e-2
    assert moved.mean() > 0.2  # the barrier binds in a good share of these states


def test_gradients_of_the_robust_layer_match_finite_differences():
    with jax.enable_x64(True):
        p = jax.tree.map(
            lambda x: x.astype(jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x,
            _params(),
        )
        eq = jp.equilibrium(p)
        s0 = eq.s.astype(jnp.float64).at[2].set(26.0)
        v0 = eq.v.astype(jnp.float64).at[2].set(17.0).at[1].set(14.0)
        theta = jax.tree.map(lambda x: x.astype(jnp.float64), cbf.init_cbf_params(2))

        def u_of(x):
            u_rl, s_c, v_c, v_l, raw = x
            state = jp.EnvState(s=s0.at[2].set(s_c), v=v0.at[2].set(v_c).at[1].set(v_l), t=0)
            th = theta.replace(raw_cav=raw)
            return safety.safe_action(th, u_rl, state, jnp.zeros(5), p, "exact")[0]

        x = jnp.array([2.0, 26.0, 17.23, 14.17, -3.0])  # off the kinks of D (0.5 m/s apart)
        assert -4.9 < float(u_of(x)) < 1.9  # the CAV row binds: the gradient is the barrier's
        g = jax.grad(u_of)(x)
        eps = 1e-6
        fd = [(u_of(x.at[i].add(eps)) - u_of(x.at[i].add(-eps))) / (2 * eps) for i in range(5)]
        np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-5, atol=1e-7)
        assert float(g[0]) == 0.0 and float(g[1]) > 0 and float(g[2]) < 0 and float(g[4]) > 0


def _random_lead_braking(key, episodes: int, b: float = 5.0):
    """HDV 1 in 1-s segments over 12 s, each in [-b, +2] m/s^2 and 30 % of them at -b,
    everyone else nominal (the profile family that broke the paper's barrier)."""
    k1, k2 = jax.random.split(key)
    seg = jax.random.uniform(k1, (episodes, 12), minval=-b, maxval=2.0)
    seg = jnp.where(jax.random.uniform(k2, (episodes, 12)) < 0.3, -b, seg)
    values = jnp.zeros((episodes, 5, 12)).at[:, 1].set(seg)
    return Profile(jnp.broadcast_to(jnp.arange(5) == 1, (episodes, 5)), values, 10)


def test_random_lead_braking_runs_the_shipped_safe_rl_si_into_hdv1_but_not_behind_robust():
    ctrl = jp.load_pretrained("safe_rl_si")
    dist = _random_lead_braking(jax.random.key(5), 256)
    out = {}
    for barrier in ("paper", "robust"):
        base = jp.scenario_params(jp.make_params(ctrl.config.platoon.replace(barrier=barrier)),
                                  jp.no_disturbance())  # fmt: skip
        params = jax.tree.map(lambda x: jnp.broadcast_to(x, (256, *jnp.shape(x))), base)
        params = params.replace(disturbance=dist)
        _, m = jp.simulate(ctrl.policy, params, jax.random.key(0), num_platoons=256,
                           steps=200, batched_params=True)  # fmt: skip
        out[barrier] = {k: int(np.sum(m[k])) for k in ("collision_cav_at_fault", "infeasible")}
    assert out["paper"]["collision_cav_at_fault"] >= 10, out  # the failure is there
    assert out["robust"] == {"collision_cav_at_fault": 0, "infeasible": 0}, out


def test_equilibrium_lies_in_the_safe_set_for_the_swept_bounds_and_bad_bounds_are_refused():
    for b in (5.0, 6.0, 8.0):
        assert barriers.equilibrium_margin(jp.PlatoonConfig(barrier="robust", b_lead=b)) > 0
    for bad, match in ((0.0, "> 0"), (-1.0, "> 0"), (float("nan"), "finite"),
                       (float("inf"), "finite"), (60.0, "safe set")):  # fmt: skip
        with pytest.raises(ValueError, match=f"b_lead.*{match}|{match}.*b_lead"):
            jp.PlatoonConfig(barrier="robust", b_lead=bad)
    with pytest.raises(ValueError, match="a_min"):
        jp.PlatoonConfig(barrier="robust", a_min=0.0)
    with pytest.raises(ValueError, match="barrier"):
        jp.PlatoonConfig(barrier="rss")
    with pytest.raises(ValueError, match="standstill_gap"):
        jp.PlatoonConfig(barrier="robust", standstill_gap=0.0)


def test_cli_refuses_a_bad_b_lead_in_one_line_with_exit_code_2(capsys):
    assert cli.main(["train", "--barrier", "robust", "--b-lead", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "b_lead" in err[0]
    assert cli.main(["train", "--barrier", "robust", "--b-lead", "nan"]) == 2
    with pytest.raises(SystemExit) as e:
        cli.main(["train", "--barrier", "rss"])
    assert e.value.code == 2
    capsys.readouterr()
    # a shipped controller evaluated behind the robust barrier instead of its own
    assert cli.main(["evaluate", "--pretrained", "safe_rl_si", "--barrier", "robust"]) == 0
    out = capsys.readouterr().out
    assert "who ran into whom" in out and "CAV at fault / rear-ended / other" in out
