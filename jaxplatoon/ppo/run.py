"""One seed trained on disk (``python -m jaxplatoon train``), by the loop of
:mod:`jaxplatoon.ppo.loop`.

A run directory holds
- ``config.json``: the :class:`TrainConfig` and the seed;
- ``metrics.jsonl``: one JSON object per PPO update;
- ``events.out.tfevents.*``: the same rows for TensorBoard (:mod:`jaxplatoon.ppo.events`);
- ``checkpoints/<update>/``: orbax checkpoints of the whole runner state
  (:mod:`jaxplatoon.ppo.checkpoint`);
- what ``finish`` writes at the end (the CLI: ``training_curve.png``, ``eval.json``,
  ``eval.md``, :mod:`jaxplatoon.runs`);
- ``status.json``: ``{"complete": true, ...}`` once everything above is in place.

The loop writes every file atomically, checks the memory before it allocates and resumes
from the newest checkpoint that restores, ending with the parameters and metrics of an
uninterrupted run.
"""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import jax
from jax.sharding import NamedSharding, PartitionSpec

from jaxplatoon.config import config_to_dict
from jaxplatoon.io import atomic_write_text
from jaxplatoon.ppo.checkpoint import read_config, write_config
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.events import run_log
from jaxplatoon.ppo.loop import Job, run_loop
from jaxplatoon.ppo.sharding import MODELS, fetch, model_sharding, runner_shardings
from jaxplatoon.ppo.train import make_trainer


def train_run(
    config: TrainConfig,
    run_dir,
    *,
    seed: int = 0,
    progress=None,
    report=print,
    stop_after_updates: int | None = None,
    finish=None,
    mesh=None,
    tensorboard: bool = True,
):
    """Train (or resume) into ``run_dir``; returns ``(runner, metrics_rows)``. A complete
    run ends with ``status.json``.

    Args:
      progress: ``progress(update, row)`` after every chunk of updates, ``row`` a summary
        of the chunk (:func:`jaxplatoon.ppo.loop.progress_row`).
      report: ``report(message)`` for events (resume, a damaged checkpoint skipped, the
        evaluation table).
      stop_after_updates: end the loop early (as an interruption would), leaving a
        resumable directory.
      finish: ``finish(config, runner, rows, run_dir, report)`` once trained, before
        ``status.json`` is written (the CLI's: :func:`jaxplatoon.runs.finish_run`, the
        training curve and the evaluation); None: nothing more.
      mesh: a :func:`jaxplatoon.ppo.sharding.platoon_mesh` to split the platoons over its
        devices, or a :func:`~jaxplatoon.ppo.sharding.model_mesh` to split the SI models
        (bitwise the one-device run); None: one device. The checkpoints restore on any
        number of devices. After ``jax.distributed.initialize`` a platoon mesh may span
        several processes (hosts): each calls ``train_run`` alike on a shared run
        directory; process 0 writes the files, and every process its checkpoint shards.
      tensorboard: write TensorBoard event files into ``run_dir`` beside
        ``metrics.jsonl`` where tensorboardX is installed (:mod:`jaxplatoon.ppo.events`).
    """
    run_dir = Path(run_dir)
    fresh = not (run_dir / "config.json").exists()
    if not fresh:
        old, old_seed = read_config(run_dir)
        if old != config or old_seed != seed:
            raise ValueError(
                f"{run_dir} holds a run with a different configuration; choose another --run-dir"
            )

    def write_spec(d):
        if fresh:
            write_config(d, config, seed)

    split_models = mesh is not None and mesh.axis_names == (MODELS,)
    if split_models:  # the runner on every device, each training its own SI models
        init, update = make_trainer(config, model_sharding(config, mesh))
        shardings = lambda abstract, mesh: NamedSharding(mesh, PartitionSpec())  # noqa: E731
    else:
        init, update = make_trainer(config)
        shardings = lambda abstract, mesh: runner_shardings(config, mesh, abstract)  # noqa: E731
    job = Job(
        config,
        partial(init, jax.random.key(seed)),
        update,
        f"training {config.controller} on {config.num_envs} platoons",
        write_spec,
        shardings=shardings,
    )
    events = run_log(run_dir, config_to_dict(config), seed) if tensorboard else None
    runner, rows, seconds = run_loop(
        job, run_dir, progress=progress, report=report,
        stop_after_updates=stop_after_updates, mesh=mesh, events=events,
    )  # fmt: skip
    if len(rows) == config.num_updates:
        host = fetch(runner) if finish else None  # every process takes part in a fetch
        if jax.process_index() == 0:
            if finish is not None:
                finish(config, host, rows, run_dir, report)
            write_status(run_dir, config, len(rows), seconds)
    return runner, rows


def write_status(run_dir, config: TrainConfig, updates: int, wall_s=None, **extra) -> None:
    """``status.json``: the run is complete (written last, atomically)."""
    doc = {"complete": True, "updates": updates, "env_steps": updates * config.batch_size}
    doc = {**doc, **extra, "wall_s": wall_s}
    atomic_write_text(Path(run_dir) / "status.json", json.dumps(doc, indent=2))
