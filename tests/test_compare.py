"""Run comparison: two real runs' curves, their config difference, and clear errors."""

import json

import numpy as np
import pytest

from jaxplatoon import cli
from jaxplatoon.compare import compare, config_diff, load
from jaxplatoon.ppo import TrainConfig
from jaxplatoon.ppo.run import train_run

TINY = TrainConfig(
    controller="ppo", num_envs=4, num_steps=50, total_timesteps=4 * 50 * 10, update_epochs=1,
    num_minibatches=2, updates_per_chunk=5,
)  # fmt: skip


def test_compare_overlays_two_runs_and_names_what_differs(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    train_run(TINY, a, seed=0, report=lambda s: None)
    train_run(TINY.replace(lr=1e-3), b, seed=1, report=lambda s: None, tensorboard=False)
    # TensorBoard events where asked (the default, tensorboardX being a dev dependency)
    assert len(list(a.glob("events.out.tfevents.*"))) == 1
    assert not list(b.glob("events.out.tfevents.*"))
    run = load(a)
    rows = [json.loads(line) for line in (a / "metrics.jsonl").read_text().splitlines()]
    expected = [r["mean_return"] if r["episodes"] > 0 else np.nan for r in rows]
    np.testing.assert_array_equal(run.returns[0], expected)
    assert np.isfinite(run.returns).any()  # episodes ended within the run
    np.testing.assert_array_equal(run.env_steps, [r["env_steps"] for r in rows])
    diff = config_diff([run, load(b)])
    assert set(diff) == {"lr", "seed"} and diff["seed"] == [0, 1]
    out = tmp_path / "cmp"
    assert cli.main(["compare", str(a), str(b), "--out", str(out)]) == 0
    assert (out / "compare.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "compare.md").read_text()
    assert "| a | b |" in md and "| lr | 0.0003 | 0.001 |" in md
    capsys.readouterr()
    assert cli.main(["compare", str(a), str(tmp_path / "missing")]) == 2
    assert "no metrics.jsonl" in capsys.readouterr().err
    with pytest.raises(ValueError, match="at least two"):
        compare([a], out)
