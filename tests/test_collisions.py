"""Collisions by responsibility: who ran into whom, from hand-built spacings to the metrics,
the evaluation and the case studies."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxplatoon as jp
from jaxplatoon import analysis, collisions, env
from jaxplatoon.evaluation import evaluate_controllers


def _spacings(closing: dict, T=6, n=5):
    """Spacings (T+1, n) at 10 m, with vehicle i's gap at 0 from step ``closing[i]`` on."""
    s = np.full((T + 1, n), 10.0, np.float32)
    for i, step in closing.items():
        s[step + 1 :, i] = -1.0
    return jnp.asarray(s)


def test_first_collision_names_whose_own_gap_closed_and_its_kinds():
    cases = {
        (): (-1, [], {"cav_at_fault": False, "cav_rear_ended": False, "other": False}),
        ((2, 3),): (3, [2], {"cav_at_fault": True, "cav_rear_ended": False, "other": False}),
        ((3, 1), (2, 4)): (1, [3], {"cav_at_fault": False, "cav_rear_ended": True, "other": False}),
        ((1, 2), (4, 2)): (2, [1, 4], {"cav_at_fault": False, "cav_rear_ended": False,
                                       "other": True}),
        ((2, 0), (3, 0)): (0, [2, 3], {"cav_at_fault": True, "cav_rear_ended": True,
                                       "other": False}),
    }  # fmt: skip
    for closing, (step, who, kinds) in cases.items():
        got_step, by = jax.jit(collisions.first_collision)(_spacings(dict(closing)))
        assert int(got_step) == step
        assert np.flatnonzero(np.asarray(by)).tolist() == who
        assert {k: bool(v) for k, v in collisions.kinds(by, 2).items()} == kinds
        # the same on NumPy arrays, with a batch axis
        assert {k: v.tolist() for k, v in collisions.kinds(np.asarray(by)[None], 2).items()} == {
            k: [v] for k, v in kinds.items()
        }
    assert collisions.describe([False, False, True, True, False], 2) == (
        "CAV into HDV 1; HDV 3 into CAV"
    )
    assert collisions.describe(np.zeros(5, bool), 2) is None
    # the CAV at the end of the platoon has no follower: never rear-ended
    assert not bool(collisions.kinds(jnp.array([False, False, False, True]), 3)["cav_rear_ended"])


def test_step_metrics_and_case_study_agree_on_who_ran_into_whom():
    # the CAV cruising while HDV 1 brakes hard: the CAV runs into HDV 1
    p = jp.scenario_params(jp.make_params(), jp.brake_ahead(vehicle=1, decel=6.0))
    traj, m = jp.simulate("zero", p, jax.random.key(0), num_platoons=1, steps=200)
    assert bool(m["collision_cav_at_fault"][0]) and not bool(m["collision_other"][0])
    study = jax.jit(lambda: analysis.case_study(jp.as_policy("zero"), p, jax.random.key(0), 200))()
    step = int(study["collision_step"])
    assert step >= 0 and np.flatnonzero(np.asarray(study["collision_by"])).tolist() == [2]
    np.testing.assert_array_equal(study["collision_by"], m["collision_by"][0])
    # the environment's step reports the same vehicle at that step
    state = jp.EnvState(s=traj.s[0, step], v=traj.v[0, step], t=jnp.int32(step))
    *_, info = env.step_env(jax.random.key(0), state, 0.0, p)
    assert bool(info["collided"])
    assert np.flatnonzero(np.asarray(info["collided_by"])).tolist() == [2]


def test_evaluation_reports_the_kinds_and_who_collided_in_each_case():
    ev = evaluate_controllers({"zero": "zero"}, jp.PlatoonConfig(), jax.random.key(1), 4)
    train = ev["zero"]["training scenario"]
    assert {"cav_at_fault_rate", "cav_rear_ended_rate", "other_rate"} <= set(train)
    surge = ev["zero"]["S2 surge behind (HDV 3, +1 m/s^2, 4 s + 4 s)"]
    assert surge["collision"] and surge["collided"] == "HDV 3 into CAV"
    assert surge["cav_rear_ended"] and not surge["cav_at_fault"]
    for case in ev["zero"].values():
        if "collision" in case:  # a case: collides exactly when some kind does
            assert case["collision"] == any(case[k] for k in collisions.KINDS)
