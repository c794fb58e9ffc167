"""The reproduction (``jaxplatoon.paper``): every stage at the smoke budget (a reproduction
killed in training resumes from its last checkpoint; seed i is ``train --seed i`` bit for
bit; complete runs are reused, untrusted ones set aside), and the report's refusal of
incomplete inputs."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from jaxplatoon.paper import ablation, claims
from jaxplatoon.paper import pipeline as reproduce
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.run import train_run
from jaxplatoon.ppo.sweep import set_aside_stale

CFG = TrainConfig(
    controller="safe_rl_si",
    num_envs=4,
    num_steps=16,
    total_timesteps=3 * 4 * 16,
    update_epochs=1,
    num_minibatches=2,
    updates_per_chunk=1,
)


def _leaves(tree):
    def host(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return [host(x) for x in jax.tree.leaves(tree)]


def _member(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_a_directory_of_another_configuration_is_set_aside(tmp_path):
    from jaxplatoon.ppo.sweep import Sweep

    run_dir, events = tmp_path / "run", []
    run_dir.mkdir()
    other = Sweep(CFG.replace(lr=1e-4), seeds=(0, 1), batching="map")
    (run_dir / "sweep.json").write_text(json.dumps(other.to_dict()))
    mine = Sweep(CFG, seeds=(0, 1), batching="map")
    set_aside_stale(run_dir, mine, events.append)
    aside = [p for p in tmp_path.iterdir() if ".superseded-" in p.name]
    assert not run_dir.exists() and len(aside) == 1 and (aside[0] / "sweep.json").exists()
    assert any("a different configuration" in e for e in events)
    run_dir.mkdir()  # its own sweep stays where it is
    (run_dir / "sweep.json").write_text(json.dumps(mine.to_dict()))
    set_aside_stale(run_dir, mine, events.append)
    assert (
        run_dir.exists() and len([p for p in tmp_path.iterdir() if ".superseded-" in p.name]) == 1
    )


def test_the_report_refuses_incomplete_inputs_and_writes_nothing(tmp_path):
    with pytest.raises(ValueError, match="lacks \\['machine'"):
        reproduce.write_report({}, tmp_path)
    partial = {k: {} for k in claims.REQUIRED}
    with pytest.raises(ValueError, match="curves lack 'ppo'"):
        reproduce.write_report(partial, tmp_path)
    assert not (tmp_path / "REPORT.md").exists()


# The two tests below share one smoke reproduction (the robust stage's paper rows are its
# runs), so they run on one test worker (``--dist loadgroup``). Each compiles dozens of
# programs: their limit is above the suite's 600 s, for slower machines than this one.
IN_SMOKE_GROUP = pytest.mark.xdist_group("smoke_reproduction")
SMOKE_LIMIT = pytest.mark.timeout(1800)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """``make reproduce ARGS=--smoke`` without the robust stage, killed in training after
    its first chunk of updates (as an interruption would) and run again: ``(folder,
    ReproduceConfig, metrics, log)``."""
    out, log = tmp_path_factory.mktemp("smoke"), []
    rc = dataclasses.replace(reproduce.SMOKE, barriers=(), baselines=())
    si_cfg = rc.train.replace(controller="safe_rl_si")
    si_dir = out / "runs" / "safe_rl_si"
    assert reproduce._train_one(si_cfg, rc.seeds, si_dir, log.append, stop_after_updates=3) is None
    metrics = reproduce.reproduce(out, rc, report=log.append)
    return out, rc, metrics, log


@IN_SMOKE_GROUP
@SMOKE_LIMIT
def test_smoke_reproduction_writes_every_figure_and_claim_and_reuses_runs(smoke):
    """``make reproduce ARGS=--smoke``: every stage at a tiny budget. A reproduction killed
    in training resumes from its last checkpoint, and a second run reuses the trained
    controllers instead of training them again. (Its seeds are ``train --seed i`` bit for
    bit: the test below, in the optimised build.)"""
    tmp_path, rc, metrics, log = smoke
    log = list(log)
    assert any("resumed" in line and "update 3/6" in line for line in log), log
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
    assert "robust" not in metrics and "## Robust to the car ahead" not in report
    assert "baselines" not in metrics and "## Against shielding" not in report
    # the coupling ablation: a row per variant, with PPO of the same reward as baseline
    abl = metrics["ablation"]
    assert "## Coupling ablation" in report and abl["chosen"] in abl["variants"]
    assert len(abl["variants"]) == len(reproduce.SMOKE.ablation)
    for name, row in abl["variants"].items():
        assert name in report and len(row["return"]) == reproduce.SMOKE.seeds
        assert set(row["verdict"]) == {*ablation.SAFETY, "return", "correction"}
    # the worst case: every controller, vehicle and norm, one entry per seed
    wc = metrics["worst_case"]["by_controller"]
    assert set(wc) == {"car_following", *claims.TRAINED} and "## Worst case" in report
    for name, per in wc.items():
        assert set(per) == {"head", "HDV 1", "HDV 3", "HDV 4"}
        seeds = 1 if name == "car_following" else reproduce.SMOKE.seeds
        assert all(len(per[v][nm]) == seeds for v in per for nm in ("linf", "l2"))
    assert any("update 6/6" in line for line in log)
    # a second run reuses each complete training run: restored, not retrained
    log.clear()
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


@pytest.mark.optimised_build  # a sweep's member and a run of its own, bit for bit
def test_a_reproductions_seed_killed_and_resumed_is_train_seed_bit_for_bit(tmp_path):
    """The training stage's safe_rl_si seeds at the smoke budget (one sweep, its members one
    after another), killed after the first chunk and run again: seed 1 is ``train --seed 1``
    bit for bit, its runner and its rows."""
    cfg, log = reproduce.SMOKE.train.replace(controller="safe_rl_si"), []
    run_dir = tmp_path / "safe_rl_si"
    assert reproduce._train_one(cfg, 2, run_dir, log.append, stop_after_updates=3) is None
    runner, m = reproduce._train_one(cfg, 2, run_dir, log.append)
    assert any("resumed" in line and "update 3/6" in line for line in log), log
    alone, rows = train_run(cfg, tmp_path / "alone", seed=1, report=lambda s: None)
    for a, b in zip(_leaves(_member(runner, 1)), _leaves(alone), strict=True):
        np.testing.assert_array_equal(a, b)
    for key in ("mean_return", "policy_loss", "min_h_cav", "correction_mean"):
        np.testing.assert_array_equal(m[key][1], [r[key] for r in rows])


@IN_SMOKE_GROUP
@SMOKE_LIMIT
def test_robust_stage_trains_both_barriers_on_the_same_seeds_and_reports_them(smoke):
    """ "Robust to the car ahead" at the smoke budget, added to the smoke reproduction: the
    paper barrier's row is the training stage's own run (reused, not trained again), each
    row has every figure per seed, the robust barrier's guarantee holds, and the section,
    the figure and the choice are written; adding it to a folder without a reproduction is
    refused."""
    from jaxplatoon.paper import figures, report

    tmp_path, rc, log = smoke[0], reproduce.SMOKE, []
    doc = reproduce._robust_stage(tmp_path, rc, log.append)
    names = [f"safe_rl_si / {b.name}" for b in rc.barriers]
    assert list(doc["rows"]) == names
    assert (tmp_path / "runs" / "safe_rl_si" / "status.json").exists()
    assert sum("safe_rl_si: reusing the complete run" in line for line in log) == 1, log
    for name in names:
        row = doc["rows"][name]
        assert len(row["return"]) == rc.seeds and set(row["collided"]) == set(row["collides"])
        for r in ("S1", "S2"):  # a cell where the CAV is at fault is a cell with a collision
            reg = row["regions"][r]
            pairs = zip(reg["safe_cells"], reg["cav_not_at_fault_cells"], strict=True)
            assert all(a <= b for a, b in pairs)
        assert set(row["min_norm"]) == {"head", "HDV 1", "HDV 3", "HDV 4"}
        assert len(row["min_norm_cav_at_fault"]["linf"]) == rc.seeds
    g = doc["rows"]["safe_rl_si / robust, b_lead 5"]["guarantee"]
    assert g["infeasible"] == 0 and g["collided_cav_at_fault"] == 0 and g["started_outside"] == 0
    assert set(doc["verdicts"]) == {"safe_rl_si / robust, b_lead 5"}
    assert doc["chosen"] in names
    text = "\n".join(report.robust_section({"robust": doc}))
    assert "## Robust to the car ahead" in text and all(n in text for n in names)
    assert f"The criteria choose: **{doc['chosen']}**" in text
    figures.robust_figure(doc, tmp_path / "robust.png")
    assert (tmp_path / "robust.png").read_bytes()[:4] == b"\x89PNG"
    # a second stage reuses every run
    log.clear()
    reproduce._robust_stage(tmp_path, dataclasses.replace(rc, barriers=rc.barriers[:1]), log.append)
    assert any("reusing the complete run" in line for line in log), log
    with pytest.raises(ValueError, match="no reproduction to add to"):
        reproduce.reproduce_only("robust", tmp_path / "empty", rc, log.append)


@IN_SMOKE_GROUP
@SMOKE_LIMIT
def test_baselines_stage_scores_the_shield_and_lagrangian_ppo_beside_the_paper(smoke):
    """ "Against shielding and constrained RL" at the smoke budget, added to the smoke
    reproduction: PPO trained with SI beside it has the reproduction's PPO actor bit for
    bit, its shield reads that run (no training of its own), PPO-Lagrangian logs its cost
    and multiplier, every row has every figure per seed, and the section, its reading and
    the figure are written into the reproduction."""
    from jaxplatoon.paper import baselines

    out, rc, log = smoke[0], reproduce.SMOKE, []
    metrics = reproduce.reproduce_only("baselines", out, rc, log.append)
    doc = metrics["baselines"]
    assert list(doc["rows"]) == list(baselines.SMOKE_LEARNERS)
    assert sum("baselines: ppo," in line for line in log) == 1  # the shield trains nothing
    assert doc["rows"]["ppo_shielded"]["run"] == doc["rows"]["ppo"]["run"] == "baselines/ppo"
    si_cfg, _ = baselines.config_of(rc.train, "ppo")
    ppo_si, _ = reproduce._train_one(
        si_cfg, rc.seeds, out / "runs" / "baselines" / "ppo", log.append
    )
    ppo, _ = reproduce._train_one(rc.train.replace(controller="ppo"), rc.seeds,
                                  out / "runs" / "ppo", log.append)  # fmt: skip
    for a, b in zip(_leaves(ppo.agent), _leaves(ppo_si.agent), strict=True):
        np.testing.assert_array_equal(a, b)  # SI beside PPO leaves its actor as it was
    assert ppo_si.si_state is not None and ppo.si_state is None
    rows = [json.loads(line) for line in
            (out / "runs" / "baselines" / "ppo_lagrangian" / "metrics.jsonl").open()]  # fmt: skip
    assert {"cost", "episode_cost", "multiplier", "cost_value_loss"} <= set(rows[-1])
    assert all(np.min(r["multiplier"]) >= 0 for r in rows)
    for name, row in doc["rows"].items():
        assert len(row["return"]) == len(row["cost"]) == rc.seeds, name
        assert set(row["min_norm"]) == {"head", "HDV 1", "HDV 3", "HDV 4"}
        assert all(c >= 0 for c in row["cost"]) and "s1_region_gain_percent" in row
    assert max(doc["rows"]["ppo"]["layer_acts"]) == 0.0  # no layer, nothing to act
    assert doc["rows"]["ppo"]["s1_region_gain_percent"] == [0.0] * rc.seeds
    assert doc["reading"]["safest_vs_falsifier"] in doc["rows"]
    text = (out / "REPORT.md").read_text()
    assert "## Against shielding and constrained RL" in text and "Safest against" in text
    assert "figures/baselines.png" in metrics["figures"] and "baselines" in metrics["stages"]
    assert (out / "figures" / "baselines.png").read_bytes()[:4] == b"\x89PNG"


@IN_SMOKE_GROUP
@SMOKE_LIMIT
def test_sumo_stage_is_in_the_smoke_reproduction(smoke):
    """ "In SUMO" at the smoke budget: the two simulators' IDM agree with SUMO's update and
    differ with ours, the car-following CAV's episodes in both worlds, the section and its
    figure; without SUMO the section says why it is skipped."""
    from jaxplatoon.sumo import available

    out, _, metrics, _ = smoke
    doc, text = metrics["sumo"], (out / "REPORT.md").read_text()
    assert "## In SUMO" in text and "figures/sumo.png" in metrics["figures"]
    assert (out / "figures" / "sumo.png").read_bytes()[:4] == b"\x89PNG"
    if not available():
        assert "skipped" in doc and "pip install" in text
        return
    by_update = {a["position_update"]: a for a in doc["agreement"]}
    assert by_update["semi_implicit"]["max_gap_error"] < 1e-3
    assert by_update["explicit"]["max_gap_error"] > 0.5  # dt times HDV 1's 10 m/s
    eps = doc["rows"]["car_following"]["episodes"]
    assert set(eps) == {"training 0", "S1_hdv1_brakes"}
    assert all(set(e) == {"ours", "idm"} and e["idm"]["steps"] == 120 for e in eps.values())
    assert set(doc["reading"]["car_following"]["collisions"]) == {"ours", "idm"}
    assert "car-following" in text and "collisions in ours" in text


@IN_SMOKE_GROUP
@SMOKE_LIMIT
def test_platoons_stage_is_in_the_smoke_reproduction(smoke):
    """ "Several CAVs in longer platoons" at the smoke budget: the trained CAVs and the
    all-human platoon scored per seed (with their minimum-norm collisions), the section
    with its table and its figure."""
    out, rc, metrics, _ = smoke
    doc, text = metrics["platoons"], (out / "REPORT.md").read_text()
    assert (
        "## Several CAVs in longer platoons" in text
        and "figures/platoons.png" in metrics["figures"]
    )
    assert (out / "figures" / "platoons.png").read_bytes()[:4] == b"\x89PNG"
    row = doc["rows"]["2,5"]
    assert row["cavs"] == [2, 5] and set(row["learners"]) == {"all_human", "safe_rl_si"}
    scored = row["learners"]["safe_rl_si"]
    assert len(scored["return"]) == len(scored["collision"]) == rc.seeds
    assert "HDV 4 brakes ahead of CAV 5" in scored["cases"]
    # the minimum-norm collisions of the drivers ahead of a CAV, per seed
    for x in row["learners"].values():
        assert set(x["min_norm"]) == {"HDV 1", "HDV 4"}
        assert all(len(v) == rc.seeds for v in x["min_norm"].values())
        assert all(n is None or 0 < n <= 6.0 for v in x["min_norm"].values() for n in v)
    assert "min-norm collision" in text
    assert (out / "runs" / "platoons" / "safe_rl_si_cavs2,5" / "status.json").exists()
