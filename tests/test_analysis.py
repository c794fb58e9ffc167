"""The paper's analyses: safety regions against cells run one by one, collision steps,
region summaries, intervals."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxplatoon as jp
from jaxplatoon import analysis


def test_safety_region_agrees_with_the_cells_run_one_by_one():
    """One vmapped call over the grid equals each cell simulated on its own through
    ``simulate``; the grid holds both safe and unsafe cells."""
    base = jp.scenario_params(jp.make_params(), jp.no_disturbance())
    mags, durs = (1.0, 4.0, 6.0), (0.5, 3.0, 8.0)
    pol = jp.controllers.as_policy("zero")
    for vehicle, sign in ((1, -1.0), (3, 1.0)):
        region = np.asarray(
            jax.jit(
                lambda v=vehicle, s=sign: analysis.safety_region(
                    pol, base, jax.random.key(0), vehicle=v, sign=s, magnitudes=mags,
                    durations=durs, steps=200,
                )
            )()
        )  # fmt: skip
        one_by_one = np.zeros_like(region)
        for i, m in enumerate(mags):
            for j, d in enumerate(durs):
                p = base.replace(disturbance=jp.grid_cell(vehicle, m, d, sign))
                _, met = jp.simulate("zero", p, jax.random.key(1), steps=200)
                one_by_one[i, j] = not bool(met["collision"][0])
        np.testing.assert_array_equal(region, one_by_one)
        assert region.any() and not region.all(), (vehicle, region)


def test_collision_step_on_hand_built_and_simulated_trajectories():
    s = jnp.full((6, 3), 20.0).at[4, 2].set(-0.1).at[5, 2].set(-1.0)
    traj = jp.Trajectory(
        s=s,
        v=jnp.full((6, 3), 10.0),
        a=jnp.zeros((5, 3)),
        u=jnp.zeros(5),
        reward=jnp.zeros(5),
        terms={},
        extras={},
    )
    assert int(analysis.collision_step(traj)) == 3  # step 3 produced state 4
    assert int(analysis.collision_step(traj._replace(s=jnp.full((6, 3), 20.0)))) == -1
    # the CAV does nothing while HDV 1 brakes to a stop: the step where its gap closes
    p = jp.scenario_params(jp.make_params(), jp.brake_ahead(vehicle=1, decel=5.0))
    traj = jp.rollout(jp.controllers.as_policy("zero"), jax.random.key(0), p, 200)
    first = int(np.argmax((np.asarray(traj.s)[1:, 1:] <= 0).any(axis=1)))
    assert int(analysis.collision_step(traj)) == first > 0


def test_region_summary_and_safe_durations_on_a_hand_built_map():
    durs = (0.0, 0.1, 0.2, 0.3)
    safe = np.array([[1, 1, 1, 1], [1, 1, 0, 1], [0, 1, 1, 1]], bool)
    np.testing.assert_allclose(analysis.safe_durations(safe, durs), [0.3, 0.1, 0.0])
    summary = analysis.region_summary(safe, durs)
    assert summary["safe_cells"] == 10 and summary["cells"] == 12
    np.testing.assert_allclose(summary["safe_percent"], 100 * 10 / 12)


def test_mean_ci_is_the_student_t_interval():
    m, h = analysis.mean_ci([1.0, 2.0, 3.0])
    np.testing.assert_allclose([m, h], [2.0, 4.303 / np.sqrt(3)], rtol=1e-4)
    m, h = analysis.mean_ci(np.array([[1.0, 5.0], [3.0, 5.0]]))
    np.testing.assert_allclose(m, [2.0, 5.0])
    np.testing.assert_allclose(h, [12.706 * np.sqrt(2) / np.sqrt(2), 0.0], rtol=1e-4)
    assert np.isnan(analysis.mean_ci([4.0])[1])
