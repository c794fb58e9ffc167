"""The paper's analyses: safety regions against cells run one by one, collision steps,
region summaries, intervals, and the reproduction pipeline (smoke budget) and its report."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import analysis
from jaxplatoon.paper import ablation, claims
from jaxplatoon.paper import pipeline as reproduce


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


def test_the_report_refuses_incomplete_inputs_and_writes_nothing(tmp_path):
    with pytest.raises(ValueError, match="lacks \\['machine'"):
        reproduce.write_report({}, tmp_path)
    partial = {k: {} for k in claims.REQUIRED}
    with pytest.raises(ValueError, match="curves lack 'ppo'"):
        reproduce.write_report(partial, tmp_path)
    assert not (tmp_path / "REPORT.md").exists()


def test_smoke_reproduction_writes_every_figure_and_claim_and_reuses_runs(tmp_path):
    """``make reproduce ARGS=--smoke``: every stage at a tiny budget; a second run reuses
    the trained controllers instead of training them again."""
    log = []
    metrics = reproduce.reproduce(tmp_path, reproduce.SMOKE, report=log.append)
    figures = {
        "training_reward.png",
        "si_vs_rls.png",
        "safety_region_S1.png",
        "safety_region_S2.png",
        "cbf_S1.png",
        "cbf_S2.png",
        "states_S1_hdv1_brakes.png",
        "states_S2_hdv3_surges.png",
        "states_S2_hdv4_surges.png",
        "ablation.png",
    }
    for name in figures:
        assert (tmp_path / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert set(json.loads((tmp_path / "metrics.json").read_text())) >= set(claims.REQUIRED)
    report = (tmp_path / "REPORT.md").read_text()
    rows = claims.table(metrics)
    assert len(rows) == 9 and all(r["holds"] in ("yes", "no", "direction only") for r in rows)
    for r in rows:
        assert r["claim"] in report
    for stage in ("train", "ablation", "analyses", "figures"):
        assert f"{stage} " in report
    # the coupling ablation: a row per variant, with PPO of the same reward as baseline
    abl = metrics["ablation"]
    assert "## Coupling ablation" in report and abl["chosen"] in abl["variants"]
    assert len(abl["variants"]) == len(reproduce.SMOKE.ablation)
    for name, row in abl["variants"].items():
        assert name in report and len(row["return"]) == reproduce.SMOKE.seeds
        assert set(row["verdict"]) == {*ablation.SAFETY, "return", "correction"}
    assert any("update 6/6" in line for line in log)
    # a second run reuses each complete training run: restored, not retrained
    log.clear()
    rc = reproduce.SMOKE
    for name in reproduce.TRAINED:
        cfg = rc.train.replace(controller=name)
        runner, m = reproduce._train_one(cfg, rc.seeds, tmp_path / "runs" / name, log.append)
        ret = np.where(m["episodes"] > 0, m["mean_return"], np.nan)
        np.testing.assert_array_equal(ret, metrics["curves"][name]["mean_return"])
        assert jax.tree.leaves(runner.agent)[0].shape[0] == rc.seeds
    assert sum("reusing the complete run" in line for line in log) == 3
    assert not any("update" in line and "steps/s" in line for line in log)
    # a run that cannot be trusted (damaged spec) is set aside, kept, and trained again
    (tmp_path / "runs" / "ppo" / "sweep.json").write_text("{damaged")
    log.clear()
    ppo_dir = tmp_path / "runs" / "ppo"
    reproduce._train_one(rc.train.replace(controller="ppo"), rc.seeds, ppo_dir, log.append)
    aside = list((tmp_path / "runs").glob("ppo.superseded-*"))
    assert len(aside) == 1 and (aside[0] / "metrics.jsonl").exists(), log
    assert any("unreadable sweep.json" in line and "moved it to" in line for line in log), log
    assert (ppo_dir / "status.json").exists() and any("update 6/6" in line for line in log)
