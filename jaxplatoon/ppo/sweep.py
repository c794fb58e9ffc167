"""Hyperparameter sweeps: a grid of seeds and hyperparameters trained as one vmapped,
jitted program (``python -m jaxplatoon sweep``).

The members of a :class:`Sweep` are every combination of the grid's values, each with
every seed. They share the static configuration (controller, QP method, estimator, batch
and network sizes), so one compiled program trains them all: the swept values are
:class:`~jaxplatoon.ppo.train.Hyper` arrays with a leading member axis, the runner states
are stacked on the same axis, and ``jax.vmap`` maps the trainer's ``init`` and ``update``
over both. A member trains as ``train_run`` would train its own config and seed (to float
round-off: the batched matrix products may round differently).

A sweep directory holds
- ``sweep.json``: the base config, the grid and the seeds; ``members.json``: every
  member's seed and values;
- ``metrics.jsonl``: one object per update, each metric a list over the members;
- ``checkpoints/<update>/``: the stacked runner states (resumed like ``train``);
- ``members/<label>/``: each member's TensorBoard event files (:mod:`jaxplatoon.ppo.events`);
- ``summary.json``, ``summary.md``: the members ranked by :func:`summarize`;
- ``best/``: the best member as a complete run directory of its own (``config.json``, its
  checkpoint, ``metrics.jsonl``, training curve, ``eval.json``, ``eval.md``,
  ``status.json``), which ``evaluate --run-dir`` and :func:`~jaxplatoon.ppo.checkpoint.
  load_run` read;
- ``status.json`` once all of the above is in place.

Example (two learning rates x two entropy coefficients x two seeds, one program)::

    sweep = Sweep(base, grid=(("lr", (1e-4, 3e-4)), ("ent_coef", (0.0, 0.01))), seeds=(0, 1))
    runner, rows, summary = sweep_run(sweep, "runs/sweep")
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxplatoon.config import config_from_dict, config_to_dict
from jaxplatoon.io import atomic_write_text, markdown_table
from jaxplatoon.ppo.checkpoint import Checkpoints, write_config
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.events import sweep_log
from jaxplatoon.ppo.loop import BATCHINGS, member_job, padding, run_loop
from jaxplatoon.ppo.run import write_status
from jaxplatoon.ppo.train import Hyper, hyper, make_trainer

# the TrainConfig values a sweep may vary (each becomes Hyper data, see member_hyper);
# ``coupling`` takes names (COUPLINGS), the others numbers
SWEEPABLE = (
    "lr",
    "ent_coef",
    "clip_eps",
    "vf_coef",
    "init_log_std",
    "init_k_cbf",
    "init_k_cav",
    "init_k_feas",
    "tau",
    "slack_weight",
    "coupling",
    "correction_weight",
    "cost_limit",
    "multiplier_lr",
)
CATEGORICAL = ("coupling",)


def _value(name: str, v):
    """A grid value: a name for a categorical field, else a float."""
    return str(v) if name in CATEGORICAL else float(v)


def format_value(v) -> str:
    return v if isinstance(v, str) else f"{v:g}"


def member_config(base: TrainConfig, values: dict) -> TrainConfig:
    """``base`` with a member's values (``tau`` is the platoon's CBF time headway)."""
    values = dict(values)
    cfg = base
    if "tau" in values:
        cfg = cfg.replace(platoon=cfg.platoon.replace(tau=values.pop("tau")))
    return cfg.replace(**values)


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A grid over :data:`SWEEPABLE` hyperparameters, crossed with seeds. Validated when
    built: every member's config must be valid (the error names the member's values)."""

    base: TrainConfig
    grid: tuple = ()  # ((name, (value, ...)), ...) in order; members vary the last fastest
    seeds: tuple = (0,)
    # instead of a grid, an explicit list of points: (((name, value), ...), ...), e.g. the
    # variants of an ablation that are no product (a coupling with or without a weight)
    point_list: tuple = ()
    # how the members are batched (jaxplatoon.ppo.loop.BATCHINGS): "map", one after
    # another (each device its own), each member bit for bit its own `train --seed` on any
    # number of devices; or "vmap", at once, which rounds differently (benchmarks/results/
    # train_throughput.md: map is the faster on 2 host devices for SI runs)
    batching: str = "map"

    def __post_init__(self):
        if self.batching not in BATCHINGS:
            raise ValueError(f"batching must be one of {BATCHINGS}, got {self.batching!r}")
        if self.grid and self.point_list:
            raise ValueError("a sweep takes a grid or a point list, not both")
        named = [n for n, _ in self.grid] + [n for p in self.point_list for n, _ in p]
        for n in named:
            if n not in SWEEPABLE:
                raise ValueError(f"cannot sweep {n!r}: sweepable are {', '.join(SWEEPABLE)}")
        grid = tuple((str(n), tuple(_value(n, v) for v in vs)) for n, vs in self.grid)
        object.__setattr__(self, "grid", grid)
        object.__setattr__(self, "seeds", tuple(self.seeds))
        points = tuple(tuple((str(n), _value(n, v)) for n, v in p) for p in self.point_list)
        object.__setattr__(self, "point_list", points)
        if len(set(points)) != len(points):
            raise ValueError("the point list repeats a point")
        names = [n for n, _ in grid]
        for n, vs in grid:
            if not vs:
                raise ValueError(f"the grid gives {n!r} no values")
        if len(set(names)) != len(names):
            raise ValueError(f"a hyperparameter appears twice in the grid: {names}")
        if not self.seeds or not all(isinstance(s, int) for s in self.seeds):
            raise ValueError(f"seeds must be one or more integers, got {self.seeds!r}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds repeat: {self.seeds}")
        for values in self.points():
            try:
                member_config(self.base, values)
            except ValueError as err:
                raise ValueError(f"sweep member {values}: {err}") from None

    @property
    def names(self) -> list[str]:
        """The swept names, in order (grid order, or first use in the point list)."""
        if self.point_list:
            return list(dict.fromkeys(n for p in self.point_list for n, _ in p))
        return [n for n, _ in self.grid]

    def points(self) -> list[dict]:
        """Every combination of the grid's values (or the point list)."""
        if self.point_list:
            return [dict(p) for p in self.point_list]
        names = [n for n, _ in self.grid]
        return [
            dict(zip(names, p, strict=True)) for p in itertools.product(*dict(self.grid).values())
        ]

    def members(self) -> list[dict]:
        """``{"member", "seed", <values>}`` for every point and seed, seeds fastest."""
        return [
            {"member": i, "seed": seed, **values}
            for i, (values, seed) in enumerate(itertools.product(self.points(), self.seeds))
        ]

    def to_dict(self) -> dict:
        doc = {
            "base": config_to_dict(self.base),
            "grid": [[n, list(vs)] for n, vs in self.grid],
            "seeds": list(self.seeds),
        }
        if self.point_list:
            doc["points"] = [[[n, v] for n, v in p] for p in self.point_list]
        doc["batching"] = self.batching
        return doc

    @classmethod
    def from_dict(cls, doc, where: str = "sweep") -> Sweep:
        keys, optional = {"base", "grid", "seeds"}, {"points", "batching"}
        if not isinstance(doc, dict) or not keys <= set(doc) <= keys | optional:
            raise ValueError(
                f"{where}: expected the keys 'base', 'grid', 'seeds' (and 'points', 'batching')"
            )
        base = config_from_dict(TrainConfig, doc["base"], where=where)
        try:
            points = tuple(tuple((n, v) for n, v in p) for p in doc.get("points", ()))
            grid = tuple((n, tuple(vs)) for n, vs in doc["grid"])
            # a sweep.json without the key was written when vmap was the only batching
            return cls(base, grid, tuple(doc["seeds"]), points, doc.get("batching", "vmap"))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: {err}") from None


def member_hyper(sweep: Sweep) -> tuple[Hyper, Hyper]:
    """``(hyper, in_axes)``: each member's :func:`~jaxplatoon.ppo.train.hyper` of its own
    config; a field that differs between members as a (members,) float32 array (axis 0),
    one they share as the base config's own value (axis None, folded into the program as
    in ``train``). A swept coupling thus becomes its numbers (``store_executed``,
    ``correction_loss``, ``correction_reward``), and members with different couplings
    train in one program."""
    base, names = hyper(sweep.base), sweep.names
    each = [
        hyper(member_config(sweep.base, {n: m[n] for n in names if n in m}))
        for m in sweep.members()
    ]
    values, axes = {}, {}
    for name in Hyper._fields:
        column = [getattr(h, name) for h in each]
        if all(v == getattr(base, name) for v in column):
            values[name], axes[name] = getattr(base, name), None
        else:
            values[name], axes[name] = jnp.asarray(column, jnp.float32), 0
    return Hyper(**values), Hyper(**axes)


def sweep_job(sweep: Sweep, write_spec=lambda d: None, mesh=None):
    """The :class:`~jaxplatoon.ppo.loop.Job` that trains every member of ``sweep`` at once:
    the trainer's ``init`` and ``update`` over the members' keys and :func:`member_hyper`,
    batched by ``sweep.batching``. Every leaf of the runner and the metrics has a leading
    member axis."""
    init, update = make_trainer(sweep.base)
    h, axes = member_hyper(sweep)
    members = sweep.members()
    keys = jnp.stack([jax.random.key(m["seed"]) for m in members])
    return member_job(
        sweep.base, init, update, keys, h, axes,
        batching=sweep.batching,
        what=f"a sweep of {len(members)} members on {sweep.base.num_envs} platoons each",
        write_spec=write_spec,
        mesh=mesh,
    )  # fmt: skip


def make_sweep_trainer(sweep: Sweep):
    """``(init() -> runner, update(runner) -> (runner, metrics))`` over every member at once
    (:func:`sweep_job`)."""
    job = sweep_job(sweep)
    return job.init, job.update


def summarize(sweep: Sweep, rows: list[dict]) -> list[dict]:
    """The members ranked by safety, then return, over the last quarter of the updates
    (at least one): fewest collisions first, then the highest mean episode return (the
    mean over every episode finished in that window), then fewest infeasible QPs. Each
    entry holds the member's seed and values, those figures, its collisions over the whole
    run and its smallest CAV barrier h_c in the window, and its ``rank`` (1 = best)."""
    window = rows[-max(1, len(rows) // 4) :]
    out = []
    for m in sweep.members():
        j = m["member"]
        episodes = sum(r["episodes"][j] for r in window)
        ret = sum(r["mean_return"][j] * r["episodes"][j] for r in window)
        out.append(
            {
                **m,
                "final_return": ret / episodes if episodes else math.nan,
                "final_episodes": int(episodes),
                "final_collisions": int(sum(r["collisions"][j] for r in window)),
                "final_infeasible": int(sum(r["infeasible"][j] for r in window)),
                "final_min_h_cav": float(min(r["min_h_cav"][j] for r in window)),
                "collisions": int(sum(r["collisions"][j] for r in rows)),
            }
        )
    out.sort(
        key=lambda e: (
            e["final_collisions"],
            -e["final_return"] if not math.isnan(e["final_return"]) else math.inf,
            e["final_infeasible"],
            e["member"],
        )
    )
    for rank, e in enumerate(out, 1):
        e["rank"] = rank
    return out


def summary_markdown(sweep: Sweep, summary: list[dict], updates: int) -> str:
    names = sweep.names
    window = max(1, updates // 4)
    cols = ["rank", "member", "seed", *names, "return", "collisions", "infeasible"]
    cols += ["min h_c (m)", "collisions (run)"]
    rows = [
        [
            e["rank"],
            e["member"],
            e["seed"],
            *[format_value(e[n]) if n in e else "" for n in names],
            f"{e['final_return']:.1f}",
            e["final_collisions"],
            e["final_infeasible"],
            f"{e['final_min_h_cav']:.3f}",
            e["collisions"],
        ]
        for e in summary
    ]
    return (
        "\n".join(
            [
                f"# Sweep of {sweep.base.controller}: {len(summary)} members",
                "",
                f"Return, collisions, infeasible QPs and min h_c over the last {window} of "
                f"{updates} updates; ranked by collisions, then return, then infeasible QPs. "
                "The best member is in `best/`.",
                "",
                markdown_table(cols, rows),
            ]
        )
        + "\n"
    )


def _member(tree, j: int):
    return jax.tree.map(lambda x: x[j], tree)


def _write_best(sweep: Sweep, runner, rows, entry, run_dir: Path, finish, report):
    """``run_dir/best``: the best member as a run directory of its own, built beside it and
    then renamed into place (a rerun replaces it with the same content)."""
    j = entry["member"]
    cfg = member_config(sweep.base, {n: entry[n] for n in sweep.names if n in entry})
    member_rows = [{k: (v[j] if isinstance(v, list) else v) for k, v in r.items()} for r in rows]
    tmp = run_dir / "best.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    write_config(tmp, cfg, entry["seed"])
    atomic_write_text(tmp / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in member_rows))
    member_runner = _member(runner, j)._replace(hyper={})  # its config holds its values
    Checkpoints(tmp / "checkpoints").save(len(rows), member_runner)
    if finish is not None:
        finish(cfg, member_runner, member_rows, tmp, report)
    write_status(tmp, cfg, len(rows))
    best = run_dir / "best"
    if best.exists():
        shutil.rmtree(best)
    tmp.rename(best)


def set_aside_stale(run_dir, sweep: Sweep, report=print) -> None:
    """Move ``run_dir`` aside (kept, renamed ``<name>.superseded-<time>``) unless it holds
    ``sweep`` or nothing: for callers that train a sweep into a fixed directory (the
    reproduction) and must not stop at one trained with other options."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        return
    spec = run_dir / "sweep.json"
    try:
        why = "a different configuration"
        if Sweep.from_dict(json.loads(spec.read_text()), where=str(spec)) == sweep:
            return
    except (OSError, ValueError) as err:
        why = f"an unreadable sweep.json ({err})"
    aside = run_dir.with_name(f"{run_dir.name}.superseded-{time.strftime('%Y%m%dT%H%M%S')}")
    run_dir.rename(aside)
    report(f"  {sweep.base.controller}: {run_dir} holds {why}; moved it to {aside}")


def sweep_run(
    sweep: Sweep,
    run_dir,
    *,
    progress=None,
    report=print,
    stop_after_updates: int | None = None,
    finish=None,
    mesh=None,
    tensorboard: bool = True,
):
    """Train (or resume) every member of ``sweep`` into ``run_dir``; returns
    ``(runner, metrics_rows, summary)``, ``runner`` stacked over the members.

    Args:
      progress: ``progress(update, row)`` after every chunk, ``row`` from
        :func:`jaxplatoon.ppo.loop.progress_row` (returns over the members: their mean
        and the best).
      report: ``report(message)`` for events (resume, damaged checkpoints, the summary).
      stop_after_updates: end early, leaving a resumable directory.
      finish: as :func:`~jaxplatoon.ppo.run.train_run`'s, for the best member's ``best/``.
      mesh: a :func:`jaxplatoon.ppo.sharding.member_mesh` to split the members over its
        devices (padded with copies where they do not split evenly:
        :func:`jaxplatoon.ppo.loop.member_job`).
      tensorboard: TensorBoard event files per member in ``run_dir/members/`` where
        tensorboardX is installed (:mod:`jaxplatoon.ppo.events`).
    """
    if jax.process_count() > 1:
        raise ValueError(
            "sweeps run in one process (split the members over its devices with a mesh); "
            "use train for several processes"
        )
    run_dir = Path(run_dir)
    spec_path = run_dir / "sweep.json"
    fresh = not spec_path.exists()
    if not fresh:
        try:
            old = Sweep.from_dict(json.loads(spec_path.read_text()), where=str(spec_path))
        except json.JSONDecodeError as err:
            raise ValueError(f"{spec_path}: not valid JSON ({err})") from None
        if old != sweep:
            raise ValueError(f"{run_dir} holds a different sweep; choose another --run-dir")
    members = sweep.members()

    def write_spec(d):
        if fresh:
            atomic_write_text(spec_path, json.dumps(sweep.to_dict(), indent=2))
        atomic_write_text(d / "members.json", json.dumps(members, indent=2))

    job = sweep_job(sweep, write_spec, mesh)
    if mesh is not None and padding(len(members), mesh):
        report(
            f"{len(members)} members on {mesh.devices.size} devices: each chunk pads them to "
            f"{len(members) + padding(len(members), mesh)} with copies and drops the copies' "
            "results"
        )
    events = None
    if tensorboard:
        events = sweep_log(run_dir, config_to_dict(sweep.base), members, sweep.names)
    runner, rows, seconds = run_loop(
        job, run_dir, progress=progress, report=report,
        stop_after_updates=stop_after_updates, mesh=mesh, events=events,
    )  # fmt: skip
    if len(rows) < sweep.base.num_updates:
        return runner, rows, None
    status = run_dir / "status.json"  # a rerun of a complete sweep keeps its training time
    if status.exists():
        seconds += json.loads(status.read_text()).get("wall_s") or 0.0
    summary = summarize(sweep, rows)
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2))
    md = summary_markdown(sweep, summary, len(rows))
    atomic_write_text(run_dir / "summary.md", md)
    report(md)
    _write_best(sweep, runner, rows, summary[0], run_dir, finish, report)
    write_status(
        run_dir, sweep.base, len(rows), seconds, members=len(members), best=summary[0]["member"]
    )
    return runner, rows, summary
