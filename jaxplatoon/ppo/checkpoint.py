"""Run directories on disk: the config beside step-numbered orbax checkpoints (brax's
``checkpoint.py``), and :func:`load_run`.

Checkpoints live in ``checkpoints/<update>/`` under an orbax ``CheckpointManager``
(``max_to_keep`` newest kept); orbax finalises a step directory only once it is complete.
A checkpoint that fails to restore (damaged on disk) is reported by path and skipped for
the newest one that restores; :func:`set_aside` moves it to ``damaged_checkpoints/`` when a
resumed run is about to write that step again. Nothing is deleted.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import jax

from jaxplatoon.config import config_from_dict, config_to_dict
from jaxplatoon.io import atomic_write_text
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.sharding import uncommitted

MAX_TO_KEEP = 5


# Runner fields a checkpoint leaves out while they are empty, so that the checkpoints of
# runs whose runners have nothing there are those of the code before the field existed
# (``lagrange``: only ppo_lagrangian has a multiplier).
OMITTED_WHEN_EMPTY = ("lagrange",)


def _key_data(runner) -> dict:
    """What is saved: the runner's fields (the key as raw data), the empty ones of
    :data:`OMITTED_WHEN_EMPTY` left out."""
    saved = runner._replace(key=jax.random.key_data(runner.key))._asdict()
    return {k: v for k, v in saved.items() if not (k in OMITTED_WHEN_EMPTY and v == {})}


def _key_wrap(saved: dict, like):
    """The runner (``like``'s type) from what :func:`_key_data` saved."""
    runner = type(like)(**{k: saved.get(k, {}) for k in like._fields})
    return runner._replace(key=jax.random.wrap_key_data(runner.key))


class Checkpoints:
    """Step-numbered orbax checkpoints of a :class:`~jaxplatoon.ppo.train.RunnerState`."""

    def __init__(self, root, *, max_to_keep: int = MAX_TO_KEEP, read_only: bool = False):
        import orbax.checkpoint as ocp

        self.root = Path(root).absolute()
        self._ocp = ocp
        self._mgr = ocp.CheckpointManager(
            self.root,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep,
                step_format_fixed_length=6,
                create=not read_only,
                read_only=read_only,
                enable_async_checkpointing=False,
            ),
        )

    def steps(self) -> list[int]:
        return sorted(self._mgr.all_steps())

    def save(self, step: int, runner) -> None:
        self._mgr.save(step, args=self._ocp.args.StandardSave(_key_data(runner)))
        self._mgr.wait_until_finished()

    def restore(self, step: int, like):
        """The runner saved at ``step``, whole on this process's first device (whatever
        devices or processes wrote it) and not committed to it, as a fresh runner is
        (:func:`~jaxplatoon.ppo.sharding.uncommitted`: a program compiled for the fresh one
        takes it); ``like`` gives its structure, shapes and dtypes: a runner, or an
        abstract one from ``jax.eval_shape`` (nothing is computed)."""
        here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

        def target(x):  # onto this process's first device, whoever wrote the shards
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=here)

        abstract = jax.tree.map(
            lambda x: target(x) if hasattr(x, "shape") else x, jax.eval_shape(_key_data, like)
        )
        saved = self._mgr.restore(step, args=self._ocp.args.StandardRestore(abstract))
        return uncommitted(_key_wrap(saved, like))

    def restore_newest(self, like, report=print):
        """``(step, runner)`` from the newest checkpoint that restores, or ``(0, None)``.

        Damaged ones are reported (by path, with the error) and skipped, not deleted.
        """
        for step in reversed(self.steps()):
            try:
                return step, self.restore(step, like)
            except Exception as err:  # noqa: BLE001 - any failure to read means damage
                path = self.root / f"{step:06d}"
                report(
                    f"checkpoint {path} does not restore ({type(err).__name__}: {err}); "
                    "using an older one"
                )
        return 0, None

    def set_aside(self, newer_than: int, report=print) -> None:
        """Move checkpoints newer than ``newer_than`` (the damaged ones a resume skipped) to
        ``damaged_checkpoints/`` beside this folder, so the steps can be written again."""
        aside = self.root.parent / "damaged_checkpoints"
        for step in self.steps() if jax.process_index() == 0 else ():  # one process moves
            if step > newer_than:
                aside.mkdir(exist_ok=True)
                dest = aside / f"{step:06d}.{time.strftime('%Y%m%dT%H%M%S')}"
                shutil.move(str(self.root / f"{step:06d}"), dest)
                report(f"moved the damaged checkpoint {step} to {dest}")
        self._mgr.reload()


def saved_steps(root) -> list[int]:
    """The steps of the finalised checkpoints under ``root`` (none if it does not exist),
    read from the folder names without opening orbax or creating anything."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())


def read_config(run_dir) -> tuple[TrainConfig, int]:
    """``(config, seed)`` from ``run_dir/config.json``; a clear ``ValueError`` naming the
    file and the field when it is missing, unreadable or invalid."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ValueError(f"{run_dir} is not a run directory (no config.json)")
    try:
        doc = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(doc, dict) or set(doc) != {"seed", "config"}:
        raise ValueError(f"{path}: expected the keys 'seed' and 'config'")
    if not isinstance(doc["seed"], int):
        raise ValueError(f"{path}: seed must be an integer, got {doc['seed']!r}")
    return config_from_dict(TrainConfig, doc["config"], where=str(path)), doc["seed"]


def write_config(run_dir, config: TrainConfig, seed: int) -> None:
    """``run_dir/config.json``, written atomically."""
    doc = {"seed": seed, "config": config_to_dict(config)}
    atomic_write_text(Path(run_dir) / "config.json", json.dumps(doc, indent=2))


def abstract_runner(config: TrainConfig, seed: int):
    """The structure, shapes and dtypes of ``config``'s runner (nothing is computed)."""
    from jaxplatoon.ppo.train import make_trainer

    init, _ = make_trainer(config)
    return jax.eval_shape(init, jax.random.key(seed))


def load_run(run_dir, report=print):
    """``(config, runner)`` from a run directory's config and newest valid checkpoint."""
    config, seed = read_config(run_dir)
    root = Path(run_dir) / "checkpoints"
    ckpts = Checkpoints(root, read_only=True) if root.is_dir() else None
    if ckpts is None or not ckpts.steps():
        raise ValueError(f"{run_dir} has no checkpoint yet")
    _, runner = ckpts.restore_newest(abstract_runner(config, seed), report)
    if runner is None:
        raise ValueError(f"{run_dir}: no checkpoint restores")
    return config, runner
