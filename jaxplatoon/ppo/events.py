"""TensorBoard event files of a run or sweep, written by the loop from the same rows as
``metrics.jsonl`` at the same time (``tensorboard --logdir runs``).

The writer is tensorboardX, an optional extra (``pip install 'jaxplatoon[tensorboard]'``,
which ``make`` installs); without it nothing is written. Every metric of a row becomes a
scalar at step ``env_steps`` under a group (:data:`GROUPS`: ``episode/``, ``cbf/`` for the
CBF gains, ``layer/`` for the safety layer's diagnostics, ``platoon/``, ``cost/`` for the
safety cost and ppo_lagrangian's multiplier, ``ppo/``), and the
config becomes the run's hyperparameters (TensorBoard's HPARAMS tab), with the final
return, collisions and correction as its metrics. A run writes its events into its own
directory; a sweep one folder per member, ``members/<label>/`` (the members overlay in
TensorBoard).

``metrics.jsonl`` is the record and the event files a view of it. When the loop starts (a
fresh run, or a resume at update k), :meth:`EventLog.start` writes the rows kept up to k
into a new event file and then removes the older files: a resumed run never holds a step
twice, even when the interrupted process had logged updates beyond its last checkpoint.
"""

from __future__ import annotations

import importlib.util
import os
import time
from pathlib import Path

from jaxplatoon.config import flat_dict

EVENTS_GLOB = "events.out.tfevents.*"
# metric -> group: the first group whose prefixes the name starts with; the rest are ppo/
GROUPS = (
    ("episode", ("mean_return", "episodes", "collisions", "mean_step_reward", "min_h_cav")),
    ("cbf", ("k_",)),
    ("layer", ("active_", "correction_mean", "mean_abs_u_safe", "infeasible", "mu_eq")),
    ("platoon", ("mean_spacing_",)),
    ("cost", ("cost", "episode_cost", "multiplier")),  # the safety cost, ppo_lagrangian's
)
SKIPPED = ("update", "env_steps")  # the step, not a curve
# the hyperparameters' metrics (TensorBoard reads their values from the scalars)
HPARAM_METRICS = ("episode/mean_return", "episode/collisions", "layer/correction_mean")


def available() -> bool:
    """Whether the writer (tensorboardX) is installed."""
    return importlib.util.find_spec("tensorboardX") is not None


def tag(name: str) -> str | None:
    """The TensorBoard tag of the metric ``name`` (None: not logged)."""
    if name in SKIPPED:
        return None
    for group, prefixes in GROUPS:
        if name.startswith(prefixes):
            return f"{group}/{name}"
    return f"ppo/{name}"


def _hparam(v):
    return v if isinstance(v, bool | int | float | str) else str(v)


def flat_hparams(doc: dict) -> dict:
    """A nested config dict as TensorBoard hyperparameters: dotted names, scalar values
    (anything else, e.g. a tuple, as its string)."""
    return {k: _hparam(v) for k, v in flat_dict(doc).items()}


class EventLog:
    """Event files in ``folders``: one per member (a single run has one), each with its
    hyperparameters. Rows are those of ``metrics.jsonl``: scalars, or lists over the
    members."""

    def __init__(self, folders, hparams: list[dict]):
        if len(folders) != len(hparams):
            raise ValueError("EventLog: one hyperparameter dict per folder")
        self.folders = [Path(f) for f in folders]
        self.hparams = hparams
        self._writers = None

    def start(self, rows: list[dict]) -> None:
        """Open new event files holding ``rows`` (those kept by a resume; none for a fresh
        run) and the hyperparameters, then remove the older event files."""
        from tensorboardX import SummaryWriter
        from tensorboardX.summary import hparams as hparam_summaries

        self.close()
        suffix = f".{os.getpid()}.{time.time_ns()}"
        self._writers, older = [], []
        for folder, hp in zip(self.folders, self.hparams, strict=True):
            folder.mkdir(parents=True, exist_ok=True)
            older.append(sorted(folder.glob(EVENTS_GLOB)))
            w = SummaryWriter(str(folder), filename_suffix=suffix, flush_secs=3600)
            for s in hparam_summaries(hp, dict.fromkeys(HPARAM_METRICS, 0.0)):
                w.file_writer.add_summary(s)
            self._writers.append(w)
        self.write(rows)
        for paths in older:
            for p in paths:
                p.unlink(missing_ok=True)

    def write(self, rows: list[dict]) -> None:
        """Append ``rows`` (after ``metrics.jsonl`` holds them) and flush."""
        if self._writers is None:
            raise RuntimeError("EventLog.write before start")
        for r in rows:
            for j, w in enumerate(self._writers):  # member j's values (lists over members)
                row = {k: (x[j] if isinstance(x, list) else x) for k, x in r.items()}
                step = int(row["env_steps"])
                for name, x in row.items():
                    t = tag(name)
                    if t is None or x is None or (name == "mean_return" and not row["episodes"]):
                        continue  # a mean return is logged once an episode has ended
                    w.add_scalar(t, float(x), step)
        for w in self._writers:
            w.flush()

    def close(self) -> None:
        for w in self._writers or ():
            w.close()
        self._writers = None


def member_label(member: dict, names) -> str:
    """A sweep member's folder name with its values of ``names``:
    ``member_03_seed1_lr=0.0003``."""
    values = "".join(f"_{n}={member[n]:g}" if isinstance(member[n], float) else
                     f"_{n}={member[n]}" for n in names if n in member)  # fmt: skip
    return f"member_{member['member']:02d}_seed{member['seed']}{values}"


def run_log(run_dir, config_doc: dict, seed: int) -> EventLog | None:
    """The events of one run into ``run_dir`` (None where tensorboardX is missing)."""
    if not available():
        return None
    return EventLog([Path(run_dir)], [{**flat_hparams(config_doc), "seed": seed}])


def sweep_log(run_dir, base_doc: dict, members: list[dict], names) -> EventLog | None:
    """The events of every sweep member, ``run_dir/members/<label>/`` (:func:`member_label`
    of the swept values that differ between members), each with the base config's
    hyperparameters and its own values and seed."""
    if not available():
        return None
    base = flat_hparams(base_doc)
    varying = [n for n in names if len({str(m.get(n)) for m in members}) > 1]
    folders, hps = [], []
    for m in members:  # named by the values that tell the members apart
        folders.append(Path(run_dir) / "members" / member_label(m, varying))
        hps.append({**base, **{n: _hparam(m[n]) for n in names if n in m}, "seed": m["seed"]})
    return EventLog(folders, hps)
