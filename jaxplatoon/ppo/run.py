"""The training loop on disk: chunks of jitted updates, metrics, checkpoints, resume.

A run directory holds
- ``config.json``: the :class:`TrainConfig` and the seed;
- ``metrics.jsonl``: one JSON object per PPO update;
- ``checkpoints/<update>/``: orbax checkpoints of the whole runner state
  (:mod:`jaxplatoon.ppo.checkpoint`);
- ``training_curve.png``, ``eval.json``, ``eval.md``: written at the end;
- ``status.json``: ``{"complete": true, ...}`` once everything above is in place.

Every file is replaced atomically (temporary file, then rename) and orbax finalises a
checkpoint directory only once it is complete, so an interrupted run never leaves a
half-written file. Before anything is allocated, the chunk is compiled and XLA's estimate
of its memory is checked against the device's (:mod:`jaxplatoon.ppo.memory`): a
configuration that cannot fit fails at once, with the estimate. Resuming restores the
newest checkpoint that restores and replays the remaining updates exactly: the run ends
with the parameters and metrics of an uninterrupted one.
"""

from __future__ import annotations

import json
import time
from functools import partial
from pathlib import Path

import jax
import numpy as np

from jaxplatoon.io import atomic_write_text
from jaxplatoon.ppo.checkpoint import Checkpoints, read_config, saved_steps, write_config
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.memory import preflight
from jaxplatoon.ppo.sharding import abstract_on, fetch
from jaxplatoon.ppo.train import make_chunk, make_trainer, trained_policy


def _to_py(tree) -> dict:
    return {k: (float(v) if np.ndim(v) == 0 else np.asarray(v).tolist()) for k, v in tree.items()}


def restore_or_init(ckpts: Checkpoints, abstract, init, metrics_path: Path, total: int, report):
    """``(updates done, runner, metric rows)`` to go on from: the newest checkpoint that
    restores (damaged newer ones set aside) with the rows of ``metrics_path`` up to it, or
    ``init()`` with none. ``abstract`` is the runner's structure (``jax.eval_shape``)."""
    done, restored = ckpts.restore_newest(abstract, report)
    ckpts.set_aside(done, report)
    if restored is None:
        return 0, jax.jit(init)(), []
    rows = []
    if metrics_path.exists():
        rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line]
        rows = [r for r in rows if r["update"] <= done]
    report(f"resumed {metrics_path.parent} at update {done}/{total}")
    return done, restored, rows


def train_run(
    config: TrainConfig,
    run_dir,
    *,
    seed: int = 0,
    progress=None,
    report=print,
    stop_after_updates: int | None = None,
    evaluate_at_end: bool = True,
    mesh=None,
):
    """Train (or resume) into ``run_dir``; returns ``(runner, metrics_rows)``.

    Args:
      progress: ``progress(update, row)`` after every chunk of updates, ``row`` a summary
        of the chunk (env_steps, episodes so far, mean_return, collisions, infeasible,
        steps_per_s_chunk, steps_per_s_run, num_updates).
      report: ``report(message)`` for events (resume, a damaged checkpoint skipped, the
        evaluation table).
      stop_after_updates: end the loop early (as an interruption would), leaving a
        resumable directory.
      mesh: a :func:`jaxplatoon.ppo.sharding.platoon_mesh` to split the platoons over its
        devices (None: one device). The same program runs either way, and the checkpoints
        restore on any number of devices. After ``jax.distributed.initialize`` the mesh may
        span several processes (hosts): each calls ``train_run`` alike on a shared run
        directory; process 0 writes the files, and every process its checkpoint shards.
    """
    run_dir = Path(run_dir)
    fresh = not (run_dir / "config.json").exists()
    if not fresh:
        old, old_seed = read_config(run_dir)
        if old != config or old_seed != seed:
            raise ValueError(
                f"{run_dir} holds a run with a different configuration; choose another --run-dir"
            )

    init, update = make_trainer(config)
    run_chunk = jax.jit(make_chunk(update, config.updates_per_chunk))
    key = jax.random.key(seed)
    abstract = jax.eval_shape(init, key)
    if max(saved_steps(run_dir / "checkpoints"), default=0) < config.num_updates:
        placed = abstract  # checked before anything is allocated or written
        if mesh is not None:
            from jaxplatoon.ppo.sharding import runner_shardings

            placed = abstract_on(abstract, runner_shardings(config, mesh, abstract))
        what = f"training {config.controller} on {config.num_envs} platoons"
        preflight(run_chunk, placed, config.updates_per_chunk, what, report, mesh)
    main = jax.process_index() == 0  # with several processes, one writes the files
    run_dir.mkdir(parents=True, exist_ok=True)
    if fresh and main:
        write_config(run_dir, config, seed)
    ckpts = Checkpoints(run_dir / "checkpoints")
    metrics_path = run_dir / "metrics.jsonl"
    done_updates, runner, rows = restore_or_init(
        ckpts, abstract, partial(init, key), metrics_path, config.num_updates, report
    )
    if mesh is not None:
        from jaxplatoon.ppo.sharding import shard_runner

        runner = shard_runner(runner, config, mesh)

    total = config.num_updates
    t_start, steps_start = time.perf_counter(), done_updates * config.batch_size
    while done_updates < total:
        if stop_after_updates is not None and done_updates >= stop_after_updates:
            return runner, rows
        n = min(config.updates_per_chunk, total - done_updates)
        t0 = time.perf_counter()
        runner, m = run_chunk(runner, n)
        m = fetch(m)  # rows n onwards of a short last chunk are unused
        dt = time.perf_counter() - t0
        new_rows = [_to_py({k: v[i] for k, v in m.items()}) for i in range(n)]
        for r in new_rows:
            r["update"] = int(r["update"])
        rows += new_rows
        done_updates += n
        if main:
            atomic_write_text(metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
        ckpts.save(done_updates, runner)  # every process writes its own shards
        if progress is not None:
            with_eps = [r for r in new_rows if r["episodes"] > 0]
            progress(
                done_updates,
                {
                    "num_updates": total,
                    "env_steps": done_updates * config.batch_size,
                    "episodes": int(sum(r["episodes"] for r in rows)),
                    "mean_return": float(np.mean([r["mean_return"] for r in with_eps]))
                    if with_eps
                    else None,
                    "collisions": int(sum(r["collisions"] for r in new_rows)),
                    "infeasible": int(sum(r["infeasible"] for r in new_rows)),
                    "steps_per_s_chunk": n * config.batch_size / dt,
                    "steps_per_s_run": (done_updates * config.batch_size - steps_start)
                    / (time.perf_counter() - t_start),
                },
            )
    if evaluate_at_end:
        host = fetch(runner)  # every process takes part where the runner spans several
        if main:
            finish_run(config, host, rows, run_dir, report=report)
    return runner, rows


def finish_run(config: TrainConfig, runner, rows, run_dir, *, report=print):
    """Figures, evaluation summary and the completion marker."""
    from jaxplatoon.evaluation import eval_markdown, evaluate_controllers
    from jaxplatoon.figures import training_curve

    run_dir = Path(run_dir)
    training_curve(rows, run_dir / "training_curve.png", title=config.controller)
    ev = evaluate_controllers(
        {config.controller: trained_policy(runner, config), "car_following": "car_following"},
        config.platoon,
        jax.random.key(1234),
    )
    atomic_write_text(run_dir / "eval.json", json.dumps(ev, indent=2))
    md = eval_markdown(ev)
    atomic_write_text(run_dir / "eval.md", md)
    atomic_write_text(
        run_dir / "status.json",
        json.dumps(
            {"complete": True, "updates": len(rows), "env_steps": len(rows) * config.batch_size},
            indent=2,
        ),
    )
    report(md)
    return ev
