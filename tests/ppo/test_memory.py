"""Memory known before a run: XLA's estimate of the training chunk holds the runner state
exactly, and a run that cannot fit fails before it allocates or writes anything, with the
estimate (API and CLI; sweeps run the same check). How the estimate grows with the
platoons is measured in ``benchmarks/memory.py``."""

import jax
import numpy as np
import pytest

from jaxplatoon import cli
from jaxplatoon.ppo import TrainConfig, make_chunk, make_trainer, memory
from jaxplatoon.ppo.checkpoint import _key_data
from jaxplatoon.ppo.run import train_run

CFG = TrainConfig(
    controller="ppo",
    num_envs=8,
    num_steps=16,
    total_timesteps=8 * 16 * 2,
    update_epochs=1,
    num_minibatches=2,
    updates_per_chunk=2,
)


def _estimate(cfg):
    init, update = make_trainer(cfg)
    abstract = jax.eval_shape(init, jax.random.key(0))
    state = sum(
        int(np.prod(x.shape)) * x.dtype.itemsize
        for x in jax.tree.leaves(jax.eval_shape(_key_data, abstract))
    )
    chunk = jax.jit(make_chunk(update, cfg.updates_per_chunk))
    return memory.program_bytes(chunk.lower(abstract, 2).compile()), state


def test_a_run_that_cannot_fit_fails_before_it_starts_with_the_estimate(
    tmp_path, monkeypatch, capsys
):
    est, state = _estimate(CFG)
    # the arguments are the runner state and the int32 update count, byte for byte; the
    # outputs hold the next state (and the metric rows); the peak is their sum
    assert est["arguments"] == state + 4 and est["outputs"] >= state
    parts = est["arguments"] + est["outputs"] + est["temporaries"] + est["code"]
    assert est["peak"] == parts - est["aliased"] and est["temporaries"] > 0
    monkeypatch.setattr(memory, "available_bytes", lambda device=None: 2**10)  # 1 KiB left
    with pytest.raises(ValueError, match=r"training ppo on 8 platoons needs an estimated .* GiB"):
        train_run(CFG, tmp_path / "run", report=lambda s: None)
    assert not (tmp_path / "run").exists()
    monkeypatch.chdir(tmp_path)
    args = ["train", "--controller", "ppo", "--num-envs", "8", "--num-steps", "16"]
    args += ["--total-timesteps", "256", "--update-epochs", "1", "--num-minibatches", "2"]
    args += ["--updates-per-chunk", "2"]
    assert cli._config(cli.build_parser().parse_args(args)) == CFG  # the same program
    assert cli.main([*args, "--run-dir", "cli"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "needs an estimated" in err, err
    assert not (tmp_path / "cli").exists()
    # with the memory there, the same run reports its estimate and trains
    monkeypatch.setattr(memory, "available_bytes", lambda device=None: 2**40)
    log = []
    _, rows = train_run(CFG, tmp_path / "run", report=log.append)
    assert len(rows) == 2 and any(line.startswith("memory: an estimated") for line in log)
