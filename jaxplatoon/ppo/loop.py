"""The one training loop on disk, under ``train``, ``sweep`` and the reproduction.

:func:`run_loop` takes a :class:`Job` (pure ``init``/``update`` and how to place them) and
a run directory, and does everything around the updates:

1. **preflight**: the chunk is compiled and XLA's memory estimate checked against the
   device's before anything is allocated or written (:mod:`jaxplatoon.ppo.memory`);
2. **spec**: the job writes what it trains (``config.json`` or ``sweep.json``);
3. **resume**: the newest checkpoint that restores, with the metric rows up to it
   (damaged newer checkpoints set aside);
4. **chunks** of ``updates_per_chunk`` jitted updates; after each, the metric rows
   (``metrics.jsonl``, one object per update), a checkpoint and a progress row.

Every file is replaced atomically and orbax finalises a checkpoint only once complete, so a
run killed anywhere resumes and ends with the parameters and rows of an uninterrupted one.

A job trains one seed (rows of scalars) or several members stacked on a leading axis
(rows of lists over the members). Members run one after another by ``jax.lax.map`` or at
once by ``jax.vmap`` (:data:`BATCHINGS`). Mapped, each member computes exactly what
``train --seed`` computes for it, bit for bit (vmapped matrix products round differently),
and a mesh splits the members over devices, each device mapping its own (members that do
not split evenly are padded: :func:`member_job`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from jaxplatoon import background
from jaxplatoon.io import atomic_write_text
from jaxplatoon.ppo.checkpoint import Checkpoints, saved_steps
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.memory import preflight
from jaxplatoon.ppo.sharding import abstract_on, fetch, place
from jaxplatoon.ppo.train import make_chunk

# how the members of a several-member job are batched (see the module docstring)
BATCHINGS = ("vmap", "map")


class Job(NamedTuple):
    """What :func:`run_loop` trains.

    ``init() -> runner`` and ``update(runner) -> (runner, metrics)`` are pure and unjitted;
    with ``members`` set, every leaf of both has a leading axis of that size (see
    :func:`member_job`). ``shardings(abstract, mesh)`` places a runner on a mesh;
    ``write_spec(run_dir)`` records what is trained (called once, before the first update,
    on process 0)."""

    config: TrainConfig
    init: Callable
    update: Callable
    what: str
    write_spec: Callable[[Path], None]
    members: int | None = None
    shardings: Callable | None = None
    chunk: Callable | None = None  # default: make_chunk(update), jitted


def member_job(config, init, update, keys, h, axes, *, batching, what, write_spec, mesh=None):
    """A job over stacked members: ``init(key, h)`` and ``update(runner)`` are the
    trainer's (:func:`~jaxplatoon.ppo.train.make_trainer`), ``keys`` the members' PRNG keys
    and ``h`` their :class:`~jaxplatoon.ppo.train.Hyper`, a field with ``axes`` 0 one value
    per member (kept in each member's runner), with None one for all. ``batching`` is one
    of :data:`BATCHINGS`.

    On a ``mesh`` the members are split over its devices (a mapped job maps each device's
    own). Where they do not split evenly, each chunk pads them with copies of the first
    members and drops the copies' results; the runner between chunks (and on disk) then
    holds the real members only, replicated on the devices."""
    if batching not in BATCHINGS:
        raise ValueError(f"batching must be one of {BATCHINGS}, got {batching!r}")
    members, size = len(keys), config.updates_per_chunk
    if batching == "vmap":
        init_all = lambda: jax.vmap(init, in_axes=(0, axes))(keys, h)  # noqa: E731
        update_all = jax.vmap(update)
        chunk = make_chunk(update_all, size)
    else:
        per = {f: getattr(h, f) for f in h._fields if getattr(axes, f) == 0}
        init_all = lambda: jax.lax.map(lambda a: init(a[0], h._replace(**a[1])), (keys, per))  # noqa: E731
        update_all = lambda r: jax.lax.map(update, r)  # noqa: E731
        chunk = _mapped_chunk(make_chunk(update, size), mesh)
    shardings = None
    if mesh is not None:
        chunk, shardings = _split_members(chunk, members, mesh)
    return Job(config, init_all, update_all, what, write_spec, members, shardings, chunk)


def _mapped_chunk(one, mesh):
    """``one`` (a chunk of one member) mapped over the members, each device mapping its
    own where there is a ``mesh``; the metrics' leaves ``(size, members, ...)`` as a
    vmapped chunk gives them."""

    def chunk(runner, n):
        return jax.lax.map(lambda r: one(r, n), runner)

    if mesh is not None:
        from jax.sharding import PartitionSpec

        spec = PartitionSpec(mesh.axis_names[0])
        chunk = jax.shard_map(
            chunk, mesh=mesh, in_specs=(spec, PartitionSpec()), out_specs=(spec, spec),
            check_vma=False,  # the solvers' while loops carry unvarying counters
        )  # fmt: skip

    def updates_first(runner, n):
        runner, m = chunk(runner, n)
        return runner, jax.tree.map(lambda x: jax.numpy.swapaxes(x, 0, 1), m)

    return updates_first


def padding(members: int, mesh) -> int:
    """The copies that make ``members`` split evenly over ``mesh``'s devices."""
    return -members % mesh.devices.size


def _split_members(chunk, members: int, mesh):
    """``(chunk, shardings(abstract, mesh))`` with the members' axis on the devices, padded
    there by :func:`padding` copies of the first members where uneven."""
    from jax.sharding import NamedSharding, PartitionSpec

    split = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    whole = NamedSharding(mesh, PartitionSpec())
    extra = padding(members, mesh)
    if not extra:
        return chunk, lambda abstract, mesh: split

    def padded(runner, n):
        grow = jax.tree.map(lambda x: jax.numpy.concatenate([x, x[:extra]]), runner)
        runner, m = chunk(jax.lax.with_sharding_constraint(grow, split), n)
        runner = jax.tree.map(lambda x: x[:members], runner)
        m = jax.tree.map(lambda x: x[:, :members], m)
        return jax.lax.with_sharding_constraint((runner, m), whole)

    return padded, lambda abstract, mesh: whole


def read_rows(path: Path, upto: int) -> list[dict]:
    """The metric rows of ``path`` (JSON lines) with update <= ``upto``."""
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line]
    return [r for r in rows if r["update"] <= upto]


def restore_or_init(ckpts: Checkpoints, abstract, init, metrics_path: Path, total: int, report):
    """``(updates done, runner, metric rows)`` to go on from: the newest checkpoint that
    restores (damaged newer ones set aside) with the rows of ``metrics_path`` up to it, or
    ``init()`` (a compiled program's call) with none. ``abstract`` is the runner's
    structure (``jax.eval_shape``)."""
    done, restored = ckpts.restore_newest(abstract, report)
    ckpts.set_aside(done, report)
    if restored is None:
        return 0, init(), []
    report(f"resumed {metrics_path.parent} at update {done}/{total}")
    return done, restored, read_rows(metrics_path, done)


def _rows(m: dict, n: int, members: int | None) -> list[dict]:
    """The first ``n`` rows of a chunk's metrics (leaves ``(size, ...)``) as JSON-ready
    dicts: scalars, or lists over the members (leaves ``(size, members, ...)``)."""
    if members is None:
        rows = [
            {
                k: (float(v[i]) if np.ndim(v[i]) == 0 else np.asarray(v[i]).tolist())
                for k, v in m.items()
            }
            for i in range(n)
        ]
    else:
        rows = [{k: np.asarray(v[i]).tolist() for k, v in m.items()} for i in range(n)]
    for r in rows:
        r["update"] = int(np.asarray(r["update"]).flat[0])
    return rows


def progress_row(rows, new_rows, done: int, config: TrainConfig, members, seconds) -> dict:
    """The summary of a chunk given to ``progress``: updates and steps (per member) done,
    episodes so far, the chunk's mean return (mean over the members, and the best member's;
    None before an episode ends), collisions and infeasible QPs in the chunk (all members),
    and steps per second (all members) in the chunk and since the loop started."""
    k = 1 if members is None else members
    eps = np.sum([np.reshape(r["episodes"], k) for r in new_rows], axis=0)
    ret = np.sum([np.multiply(r["mean_return"], r["episodes"]) for r in new_rows], axis=0)
    ret = np.where(eps > 0, np.reshape(ret, k) / np.maximum(eps, 1), np.nan)
    chunk_s, run_s, run_steps = seconds
    n = len(new_rows)
    return {
        "num_updates": config.num_updates,
        "env_steps": done * config.batch_size,
        "members": k,
        "episodes": int(sum(np.sum(r["episodes"]) for r in rows)),
        "mean_return": float(np.nanmean(ret)) if np.any(eps > 0) else None,
        "best_return": float(np.nanmax(ret)) if np.any(eps > 0) else None,
        "collisions": int(sum(np.sum(r["collisions"]) for r in new_rows)),
        "infeasible": int(sum(np.sum(r["infeasible"]) for r in new_rows)),
        "steps_per_s_chunk": n * config.batch_size * k / chunk_s,
        "steps_per_s_run": run_steps * k / run_s,
        "elapsed_s": run_s,
    }


def progress_line(update: int, row: dict) -> str:
    """One line per chunk of :func:`progress_row` (the CLI's); with several members the
    return is their mean and the best one's, the rates are over all of them."""

    def num(x):
        return f"{'-':>9}" if x is None else f"{x:9.1f}"

    ret = f"return {num(row['mean_return'])}"
    if row["members"] > 1:
        ret = f"return mean {num(row['mean_return'])} best {num(row['best_return'])}"
    return (
        f"update {update:4d}/{row['num_updates']}  steps {row['env_steps']:8d}  "
        f"episodes {row['episodes']:5d}  {ret}  "
        f"collisions {row['collisions']:3d}  infeasible {row['infeasible']:3d}  "
        f"{row['steps_per_s_chunk']:8.0f} steps/s (chunk)  "
        f"{row['steps_per_s_run']:8.0f} steps/s (run)"
    )


def _placed(job: Job, mesh):
    """``(abstract runner, runner -> placed runner)`` for ``job`` on ``mesh``."""
    abstract = jax.eval_shape(job.init)
    if mesh is None:
        return abstract, abstract, lambda r: r
    shardings = job.shardings(abstract, mesh)
    return abstract, abstract_on(abstract, shardings), lambda r: place(r, shardings)


def run_loop(
    job: Job, run_dir, mesh=None, *, progress=None, report=print, stop_after_updates=None,
    events=None,
):  # fmt: skip
    """Train (or resume) ``job`` into ``run_dir``; returns ``(runner, rows, seconds)``,
    ``seconds`` the time spent in updates by this call.

    Args:
      progress: ``progress(update, row)`` after every chunk, ``row`` from
        :func:`progress_row`.
      report: ``report(message)`` for events (resume, a damaged checkpoint skipped).
      stop_after_updates: end early (as an interruption would), leaving a resumable run.
      mesh: split the runner over these devices (``job.shardings`` says how; a mapped
        job must have been built for the same mesh).
      events: a :class:`jaxplatoon.ppo.events.EventLog` given the same rows as
        ``metrics.jsonl`` (started with the rows a resume keeps); None: no event files.
    """
    run_dir = Path(run_dir)
    config, total = job.config, job.config.num_updates
    size = config.updates_per_chunk
    chunk = job.chunk if job.chunk is not None else make_chunk(job.update, size)
    run_chunk = jax.jit(chunk)
    abstract, placed, put = _placed(job, mesh)
    saved = saved_steps(run_dir / "checkpoints")
    init = jax.jit(job.init)
    if not saved:  # the initial state compiles beside the chunk (jaxplatoon.background)
        init_ahead = background.start(lambda: init.lower().compile())
        init = lambda: init_ahead.result()()  # noqa: E731
    if max(saved, default=0) < total:
        preflight(run_chunk, placed, size, job.what, report, mesh)
    background.release()  # what waits for the trainer's compile (jaxplatoon.runs)
    main = jax.process_index() == 0  # with several processes, one writes the files
    run_dir.mkdir(parents=True, exist_ok=True)
    if main:
        job.write_spec(run_dir)
    ckpts = Checkpoints(run_dir / "checkpoints")
    metrics_path = run_dir / "metrics.jsonl"
    done, runner, rows = restore_or_init(ckpts, abstract, init, metrics_path, total, report)
    runner = put(runner)
    events = events if main else None
    if events is not None:
        events.start(rows)
    t_start, start, seconds = time.perf_counter(), done, 0.0
    try:
        while done < total:
            if stop_after_updates is not None and done >= stop_after_updates:
                break
            n = min(size, total - done)
            t0 = time.perf_counter()
            runner, m = run_chunk(runner, n)
            m = fetch(m)  # rows n onwards of a short last chunk are unused
            dt = time.perf_counter() - t0
            seconds += dt
            new_rows = _rows(m, n, job.members)
            rows += new_rows
            done += n
            if main:
                atomic_write_text(metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
            if events is not None:
                events.write(new_rows)
            ckpts.save(done, runner)  # every process writes its own shards
            if progress is not None:
                run_s = time.perf_counter() - t_start
                timing = (dt, run_s, (done - start) * config.batch_size)
                progress(done, progress_row(rows, new_rows, done, config, job.members, timing))
    finally:
        if events is not None:
            events.close()
    return runner, rows, seconds
