"""The reproduction's training stage: seed i is ``train --seed i`` bit for bit, and a
reproduction killed in training resumes from its last checkpoint."""

import jax
import numpy as np
import pytest

from jaxplatoon.paper import pipeline as reproduce
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.run import train_run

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


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """``train --seed 1`` of CFG: its runner and metric rows."""
    return train_run(
        CFG, tmp_path_factory.mktemp("train"), seed=1, report=lambda m: None,

    )  # fmt: skip


def test_seed_i_is_train_seed_i_bit_for_bit(tmp_path, single):
    runner, metrics = reproduce._train_one(CFG, 2, tmp_path / "run", lambda m: None)
    one, rows = single
    for a, b in zip(_leaves(_member(runner, 1)), _leaves(one), strict=True):
        np.testing.assert_array_equal(a, b)
    for key in ("mean_return", "policy_loss", "min_h_cav", "correction_mean"):
        np.testing.assert_array_equal(metrics[key][1], [r[key] for r in rows])
    assert metrics["mean_return"].shape == (2, CFG.num_updates)


def test_killed_reproduction_resumes_from_its_last_checkpoint(tmp_path, single):
    run_dir, events = tmp_path / "run", []
    assert reproduce._train_one(CFG, 2, run_dir, events.append, stop_after_updates=2) is None
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir())[-1].endswith("2")
    runner, metrics = reproduce._train_one(CFG, 2, run_dir, events.append)
    assert any("resumed" in e and "update 2/3" in e for e in events), events
    assert not any("superseded" in e for e in events)
    # the resumed run ends where an uninterrupted one does
    for a, b in zip(_leaves(_member(runner, 1)), _leaves(single[0]), strict=True):
        np.testing.assert_array_equal(a, b)
    # a complete run is reused, not retrained
    events.clear()
    again, _ = reproduce._train_one(CFG, 2, run_dir, events.append)
    assert not any("update" in e and "steps/s" in e for e in events), events
    for a, b in zip(_leaves(again), _leaves(runner), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_directory_of_another_configuration_is_set_aside(tmp_path):
    run_dir, events = tmp_path / "run", []
    small = CFG.replace(total_timesteps=CFG.batch_size)
    reproduce._train_one(small, 2, run_dir, events.append)
    reproduce._train_one(small.replace(lr=1e-4), 2, run_dir, events.append)
    aside = [p for p in tmp_path.iterdir() if ".superseded-" in p.name]
    assert len(aside) == 1 and (aside[0] / "sweep.json").exists()
    assert any("a different configuration" in e for e in events)
