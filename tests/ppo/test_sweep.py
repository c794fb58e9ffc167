"""Sweeps: every member of the one vmapped program trains as its own config would, the run
directory resumes, ranks the members and holds the best one as a run of its own."""

import json

import jax
import numpy as np
import pytest

from jaxplatoon import cli
from jaxplatoon.ppo import TrainConfig, make_train
from jaxplatoon.ppo.checkpoint import load_run
from jaxplatoon.ppo.events import tag
from jaxplatoon.ppo.sweep import SWEEPABLE, Sweep, member_config, summarize, sweep_run
from jaxplatoon.testing import event_scalars

BASE = TrainConfig(
    controller="safe_rl",
    num_envs=4,
    num_steps=32,
    total_timesteps=4 * 32 * 2,
    update_epochs=1,
    num_minibatches=2,
    qp_method="exact",
    updates_per_chunk=1,
)
# two values of lr and tau, and one value away from the base for every other field, so
# that every swept field is traced data in the program
GRID = (
    ("lr", (3e-4, 1e-3)),
    ("tau", (0.3, 0.5)),
    ("ent_coef", (0.05,)),
    ("clip_eps", (0.1,)),
    ("vf_coef", (1.0,)),
    ("init_log_std", (-0.5,)),
    ("init_k_cbf", (2.0,)),
    ("init_k_cav", (3.0,)),
    ("init_k_feas", (5.0,)),
    ("slack_weight", (3.0,)),
    ("coupling", ("mean_penalty",)),  # a name: its numbers are traced like the rest
    ("correction_weight", (2.0,)),
    ("cost_limit", (5.0,)),  # ppo_lagrangian's: traced, unread by safe_rl
    ("multiplier_lr", (0.01,)),
)
QUIET = {"report": lambda s: None}


def test_a_sweep_resumed_through_the_cli_trains_each_member_as_its_own_config(
    tmp_path, capsys, monkeypatch
):
    """Eight members, every swept field traced: interrupted after one update (API), resumed
    to the end through the CLI; the last member equals its own config trained alone; the
    summary ranks every member, and the best one is a run directory of its own."""
    assert {n for n, _ in GRID} == set(SWEEPABLE)
    sweep = Sweep(BASE, GRID, seeds=(0, 1))
    members = sweep.members()
    assert len(members) == 8 and [m["seed"] for m in members[:2]] == [0, 1]
    monkeypatch.chdir(tmp_path)
    _, part, none = sweep_run(sweep, "s", stop_after_updates=1, **QUIET)
    assert none is None and len(part) == 1 and not (tmp_path / "s" / "status.json").exists()
    args = ["sweep", "--controller", "safe_rl", "--qp", "exact", "--total-timesteps", "256"]
    args += ["--num-envs", "4", "--num-steps", "32", "--update-epochs", "1"]
    args += ["--num-minibatches", "2", "--updates-per-chunk", "1", "--seeds", "2"]
    for name, values in GRID:
        args += ["--grid", f"{name}=" + ",".join(str(v) for v in values)]
    assert cli.main([*args, "--run-dir", "s"]) == 0
    out = capsys.readouterr().out
    assert "8 members" in out and "resumed s at update 1/2" in out and "done: s" in out
    rows = [json.loads(line) for line in (tmp_path / "s" / "metrics.jsonl").open()]
    assert len(rows) == 2 and all(len(r["mean_return"]) == 8 for r in rows)
    # the last member (lr 1e-3, tau 0.5, seed 1) against its config trained on its own
    last = members[-1]
    own = member_config(BASE, {k: v for k, v in last.items() if k not in ("member", "seed")})
    assert own.platoon.tau == 0.5 and own.init_k_cbf == 2.0 and own.lr == 1e-3
    assert own.slack_weight == 3.0
    alone, m_alone = jax.jit(make_train(own))(jax.random.key(last["seed"]))
    for k in ("mean_step_reward", "min_h_cav", "k_cav", "entropy"):
        np.testing.assert_allclose(
            [r[k][-1] for r in rows], np.asarray(m_alone[k]), rtol=1e-4, atol=1e-5, err_msg=k
        )
    # the grid's values matter: members differing only in tau or only in lr differ
    assert [(m["lr"], m["tau"], m["seed"]) for m in (members[0], members[2], members[4])] == [
        (3e-4, 0.3, 0),
        (3e-4, 0.5, 0),
        (1e-3, 0.3, 0),
    ]
    reward = np.array([r["mean_step_reward"] for r in rows])
    assert reward[-1, 0] != reward[-1, 2] and reward[-1, 0] != reward[-1, 4]
    # each member's TensorBoard events hold its own column once per update, and its values
    folders = sorted((tmp_path / "s" / "members").iterdir())
    assert len(folders) == 8 and folders[-1].name == "member_07_seed1_lr=0.001_tau=0.5"
    scalars, hparams = event_scalars(folders[-1])
    for k in ("mean_step_reward", "min_h_cav", "k_cav"):
        got = scalars[tag(k)]
        assert [s for s, _ in got] == [r["env_steps"][-1] for r in rows], k
        np.testing.assert_allclose([x for _, x in got], [r[k][-1] for r in rows], rtol=1e-6)
    assert hparams["lr"] == pytest.approx(1e-3) and hparams["tau"] == pytest.approx(0.5)
    assert hparams["seed"] == 1 and hparams["controller"] == "safe_rl"
    # the summary ranks every member by collisions, then return; best/ is the first
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert sorted(e["member"] for e in summary) == list(range(8))
    keys = [(e["final_collisions"], -e["final_return"]) for e in summary]
    assert keys == sorted(keys) and [e["rank"] for e in summary] == list(range(1, 9))
    best = summary[0]
    cfg, restored = load_run(tmp_path / "s" / "best")
    assert cfg.lr == best["lr"] and cfg.platoon.tau == best["tau"] and int(restored.update) == 2
    assert float(restored.env_params.tau) == np.float32(best["tau"])
    for name in ("eval.md", "training_curve.png", "status.json", "metrics.jsonl"):
        assert (tmp_path / "s" / "best" / name).stat().st_size > 0, name
    assert "| rank |" in (tmp_path / "s" / "summary.md").read_text()
    # complete: the CLI prints the summary instead of training again
    assert cli.main([*args, "--run-dir", "s"]) == 0 and "is complete" in capsys.readouterr().out
    # another sweep in the same directory is refused
    with pytest.raises(ValueError, match="different sweep"):
        sweep_run(Sweep(BASE, (("lr", (1e-4,)),)), "s", **QUIET)


def test_a_hand_built_summary_ranks_safety_before_return():
    sweep = Sweep(BASE, (("lr", (1e-4, 2e-4, 3e-4)),))
    row = {
        "update": 1,
        "episodes": [2, 2, 0],
        "mean_return": [-10.0, -5.0, 0.0],  # member 1 best return but one collision
        "collisions": [0, 1, 0],
        "infeasible": [0, 0, 3],
        "min_h_cav": [0.5, -0.1, 0.2],
    }
    s = summarize(sweep, [row])
    assert [e["member"] for e in s] == [0, 2, 1]  # member 2: no episode, so no return
    assert s[0]["final_return"] == -10.0 and np.isnan(s[1]["final_return"])
    assert s[2]["final_collisions"] == 1 and s[2]["final_min_h_cav"] == -0.1


@pytest.mark.parametrize(
    ("grid", "seeds", "match"),
    [
        ((("num_envs", (4.0,)),), (0,), "cannot sweep 'num_envs'"),
        ((("lr", ()),), (0,), "no values"),
        ((("lr", (1e-4,)), ("lr", (2e-4,))), (0,), "appears twice"),
        ((("lr", (-1.0,)),), (0,), "lr"),
        ((("init_k_cbf", (20.0,)),), (0,), "init_k_cbf"),
        ((("tau", (0.0,)),), (0,), "tau"),
        ((), (0, 0), "seeds repeat"),
        ((), (), "seeds must be"),
    ],
)
def test_bad_sweeps_are_refused_with_a_message_naming_the_problem(grid, seeds, match):
    with pytest.raises(ValueError, match=match):
        Sweep(BASE, grid, seeds)


def test_cli_sweep_bad_grid_gives_one_line_and_exit_code_2(capsys):
    assert cli.main(["sweep", "--grid", "lr"]) == 2
    assert "expected NAME=V1,V2" in capsys.readouterr().err
    assert cli.main(["sweep", "--grid", "gamma=0.9"]) == 2
    assert "cannot sweep 'gamma'" in capsys.readouterr().err
