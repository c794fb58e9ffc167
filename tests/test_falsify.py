"""The falsifier: profiles reproduce the paper's disturbances, a planted blind spot is
found, the searchers beat random search, the CAV CBF holds against the adversary, and the
CLI writes its report."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import cli, falsify
from jaxplatoon.scenarios import Profile

# the paper's barrier (h_c = s_c - tau v_c): these tests check its rows; the default is robust
PAPER = jp.PlatoonConfig(barrier="paper")
PARAMS = jp.make_params(PAPER)


def _as_profile(d, n=5):
    """A paper disturbance as a :class:`Profile` with 1-step segments: its value for the
    active steps, then 0 for the holding ones."""
    k_a = round(float(d.t_active) / 0.1)
    k_h = round(float(d.t_hold) / 0.1)
    values = np.zeros((n, k_a + k_h), np.float32)
    values[int(d.vehicle), :k_a] = float(d.accel)
    on = np.arange(n) == int(d.vehicle)
    return Profile(jnp.asarray(on), jnp.asarray(values), 1)


@pytest.mark.optimised_build  # two programs, one trajectory bit for bit
@pytest.mark.parametrize("key", ["S1_head_brakes", "S1_hdv1_brakes", "S2_hdv3_surges"])
def test_a_profile_reproduces_the_papers_disturbance_exactly(key):
    """The paper's case studies are profiles too: HDVs return to their model after the
    window, the head recovers to v* at the profile's L-infinity norm."""
    d = jp.scenarios.case_studies()[key]
    a = jp.scenario_params(PARAMS, d)
    b = jp.scenario_params(PARAMS, _as_profile(d))
    ta, _ = jp.simulate("car_following", a, jax.random.key(0), steps=200)
    tb, _ = jp.simulate("car_following", b, jax.random.key(0), steps=200)
    np.testing.assert_array_equal(np.asarray(ta.s), np.asarray(tb.s))
    np.testing.assert_array_equal(np.asarray(ta.v), np.asarray(tb.v))


def test_search_space_and_problem_refuse_bad_input():
    with pytest.raises(ValueError, match="accel"):
        falsify.SearchSpace(accel=(6.0, -6.0))
    with pytest.raises(ValueError, match="segment_s"):
        falsify.SearchSpace(segment_s=0.0)
    with pytest.raises(ValueError, match="init_speed"):
        falsify.SearchSpace(init_speed=float("nan"))
    with pytest.raises(ValueError, match="other than the CAV"):
        falsify.problem("zero", PARAMS, space=falsify.SearchSpace(vehicles=(2,)))
    with pytest.raises(ValueError, match="IDM"):
        idm = jp.PlatoonConfig(model="idm")
        falsify.problem("zero", jp.make_params(idm), idm)
    with pytest.raises(ValueError, match="searcher"):
        prob = falsify.problem("zero", PARAMS, steps=10)
        falsify.search(prob, "grid", jax.random.key(0), None, 8)


def test_the_planted_blind_spot_is_found_no_larger_than_the_known_surge():
    """A CAV that ignores HDV 3 (u = 0) collides under the paper's S2 surge (HDV 3 at
    +1 m/s^2 for 4 s, then holding 4 s: L-infinity 1, L2 2 m/s^1.5). The minimum-norm
    search finds a collision with HDV 3 no larger in either norm; HDV 1 braking, which a
    cruising CAV also ignores, is found as well."""
    surge = jp.surge_behind(3, 1.0)
    _, m = jp.simulate("zero", jp.scenario_params(PARAMS, surge), jax.random.key(0), steps=150)
    assert bool(m["collision"][0])  # the planted counterexample is real
    prob = falsify.problem("zero", PARAMS, space=falsify.SearchSpace(window_s=8.0), steps=150)
    found = falsify.min_norm(prob, jax.random.key(0), vehicles=(1, 3), radii=6, budget=128)
    linf, l2 = found[3]["linf"], found[3]["l2"]
    assert linf is not None and linf.norm <= 1.0 + 1e-6
    assert l2 is not None and l2.norm <= 2.0 + 1e-6
    assert found[1]["linf"] is not None
    # what was found is a real collision: re-simulated, a spacing reaches 0
    t = falsify.task(prob.lay, 5, targets=(2, 3, 4), vehicles=(3,), perturb=False, norm="linf")
    tr = falsify.trace(prob, linf.y, t)
    assert tr["collision_step"] >= 0 and tr["s"][1:, 3].min() <= 0


def test_gradient_and_es_beat_random_search_on_the_same_budget():
    """The CAV's h_c under car-following: both searchers reach lower than 256 random
    samples, on the same 256 episodes each."""
    prob = falsify.problem("car_following", PARAMS, steps=100)
    tasks = falsify.stack([falsify.objectives(prob)["h_cav"]])
    value = {
        s: float(falsify.search(prob, s, jax.random.key(0), tasks, 256).value[0])
        for s in falsify.SEARCHERS
    }
    assert value["gradient"] < value["random"] - 1.0, value
    assert value["es"] < value["random"] - 1.0, value


def test_the_cav_cbf_holds_against_the_adversary():
    """A small version of the benchmark's million episodes: the CAV's command and every
    disturbance adversarial, the oracle layer; no feasible step leaves the safe set, and
    the adversary is not idle (it drives h_c to the boundary and makes QPs infeasible)."""
    r = falsify.guarantee(PARAMS, jax.random.key(0), episodes=512, batch=256, steps=100)
    assert r["episodes"] == 512 and r["checked"] > 0.5 * 512 * 100
    assert r["violations"] == 0 and not r["violation_examples"]
    assert r["min_h_cav_checked"] >= -1e-4
    assert r["infeasible"] > 0 and r["infeasible_examples"]
    ex = r["infeasible_examples"][0]
    assert len(ex["s"]) == 5 and ex["min_h_cav"] == min(
        e["min_h_cav"] for e in r["infeasible_examples"]
    )


def test_robust_guarantee_holds_where_the_paper_barrier_fails_under_the_same_adversary():
    """The robust barrier against the adversary that keeps HDV 1 within [-b_lead, a_max]
    (everything else, the CAV's command included, adversarial): no infeasible step, no
    step leaving the safe set and no CAV-at-fault collision, while the adversary causes
    collisions it may (the followers into the CAV, HDV 1 into the head). The paper's
    barrier under the same adversary has infeasible steps."""
    out = {}
    for barrier in ("robust", "paper"):
        pc = jp.PlatoonConfig(barrier=barrier, b_lead=5.0)
        space = falsify.bounded_lead_space(pc)
        assert space.lead_accel == (-5.0, 5.0) and space.accel == (-6.0, 6.0)
        out[barrier] = falsify.guarantee(
            jp.make_params(pc), jax.random.key(0), platoon=pc, space=space, episodes=1024,
            batch=512, steps=150,
        )  # fmt: skip
    r = out["robust"]
    assert r["barrier"] == "robust" and r["started_outside"] == 0
    assert r["infeasible"] == 0 and r["violations"] == 0 and r["collided_cav_at_fault"] == 0
    assert r["checked"] == 1024 * 150 and r["min_h_cav_checked"] >= -1e-4
    assert r["collided_cav_rear_ended"] + r["collided_other"] > 0  # the adversary is not idle
    assert r["min_h_cav"] < 1.0  # it drives h_r towards the boundary
    assert out["paper"]["infeasible"] > 0


def test_a_bounded_lead_bounds_only_the_car_ahead_of_the_cav():
    pc = jp.PlatoonConfig()
    prob = falsify.problem("zero", PARAMS, pc, falsify.SearchSpace(lead_accel=(-5.0, 5.0)))
    lay = prob.lay
    a, b = lay.parts["accel"]
    lo = lay.lo[a:b].reshape(len(lay.vehicles), lay.segments)
    assert lay.vehicles == (0, 1, 3, 4)
    np.testing.assert_array_equal(lo[:, 0], [-6.0, -5.0, -6.0, -6.0])
    for bad in ((1.0, 1.0), (float("nan"), 1.0)):
        with pytest.raises(ValueError, match="lead_accel"):
            falsify.SearchSpace(lead_accel=bad)


def test_cli_falsify_writes_its_report(tmp_path, capsys):
    out = tmp_path / "f"
    argv = ["falsify", "--controller", "zero", "--budget", "64", "--min-norm-budget", "32"]
    rc = cli.main([*argv, "--steps", "60", "--out", str(out)])
    assert rc == 0
    res = json.loads((out / "falsify.json").read_text())
    assert set(res["worst_case"]) == {"h_cav", "spacing_2", "spacing_3", "spacing_4"}
    assert set(res["worst_case"]["h_cav"]["by_searcher"]) == set(falsify.SEARCHERS)
    assert set(res["min_norm"]["by_vehicle"]) == {"head", "HDV 1", "HDV 3", "HDV 4"}
    assert (out / "falsify_worst_case.png").stat().st_size > 0
    assert "Minimum-norm collisions" in (out / "falsify.md").read_text()
    capsys.readouterr()
    assert cli.main(["falsify"]) == 2
    assert "one of --run-dir, --pretrained or --controller" in capsys.readouterr().err
    assert cli.main(["falsify", "--controller", "zero", "--budget", "0"]) == 2
    assert "--budget must be >= 1" in capsys.readouterr().err
    assert cli.main(["falsify", "--controller", "ppo"]) == 2
    assert "unknown controller" in capsys.readouterr().err
