"""Pretrained controllers shipped with the package: ``ppo`` and ``safe_rl_si``, each the
paper preset with the default coupling, seed 0, trained by ``python -m jaxplatoon train``.

Each lives in a folder of this package, ``<name>/``:

- ``config.json``: the run's :class:`~jaxplatoon.ppo.config.TrainConfig` and seed, as a run
  directory holds it;
- ``policy.npz``: what :func:`~jaxplatoon.ppo.policy.trained_policy` reads (a
  :class:`~jaxplatoon.ppo.policy.PolicyParts`): the agent (actor, critic, log-std, CBF
  gains) and the identification state, leaf by leaf under its tree path. The online
  learner's memory (the learned SI's replay buffer and Adam state) is left out: the
  policy predicts with the final weights and never reads it. Restored, those leaves are
  zero, as in a fresh model;
- ``eval.json``: the restored controller's evaluation
  (:func:`jaxplatoon.evaluation.evaluate_controllers`, key 1234), recorded when it was
  exported; the tests check that a restore reproduces it;
- ``meta.json``: the format version, the command that trained it and the package version.

:func:`load_pretrained` restores one against the current code. Where the code no longer
matches what was shipped (a format or default change), it raises a ``ValueError`` naming
:data:`REGENERATE`, which retrains and exports both (a few minutes on 2 cores).

Example:
  >>> import jaxplatoon as jp
  >>> ctrl = jp.load_pretrained("safe_rl_si")
  >>> ctrl.config.controller, ctrl.seed
  ('safe_rl_si', 0)
"""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import jax
import numpy as np

FORMAT = 1
HERE = Path(__file__).parent
NAMES = ("ppo", "safe_rl_si")
SEED = 0
PRESET = "paper"
REGENERATE = "python -m jaxplatoon.pretrained"
# state the policy never reads: the online learner's memory (jaxplatoon.si.learned)
LEFT_OUT = ("replay", "opt_state")


def train_command(name: str) -> str:
    return f"python -m jaxplatoon train --preset {PRESET} --controller {name} --seed {SEED}"


@dataclasses.dataclass(frozen=True)
class Pretrained:
    """A shipped controller: its config and seed, the parts :func:`~jaxplatoon.ppo.train.
    trained_policy` reads, and the evaluation recorded when it was exported."""

    name: str
    config: object  # TrainConfig
    seed: int
    parts: object  # PolicyParts
    evaluation: dict
    meta: dict

    @property
    def policy(self):
        """The controller for :func:`jaxplatoon.simulate` (the mean action through the
        safety layer where it has one)."""
        from jaxplatoon.ppo.policy import trained_policy

        return trained_policy(self.parts, self.config)


def _path(keypath) -> str:
    return jax.tree_util.keystr(keypath)


def _kept(path: str) -> bool:
    return not any(f".{name}" in path for name in LEFT_OUT)


def policy_arrays(parts) -> dict[str, np.ndarray]:
    """The leaves of ``parts`` (a PolicyParts) that are shipped, by tree path."""
    leaves = jax.tree_util.tree_leaves_with_path(parts)
    return {_path(p): np.asarray(x) for p, x in leaves if _kept(_path(p))}


def _abstract_parts(config, seed: int):
    from jaxplatoon.ppo.checkpoint import abstract_runner
    from jaxplatoon.ppo.policy import PolicyParts

    runner = abstract_runner(config, seed)
    return PolicyParts(runner.agent, runner.si_state)


def restore_parts(config, seed: int, arrays: dict, where: str = "policy.npz"):
    """A PolicyParts of the structure the current code trains for ``config``, its shipped
    leaves from ``arrays`` and the left-out ones zero; a ``ValueError`` names the first
    leaf that is missing, unexpected, or of another shape or dtype."""
    abstract = _abstract_parts(config, seed)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    out, wanted = [], set()
    for p, like in leaves:
        path = _path(p)
        if not _kept(path):
            out.append(np.zeros(like.shape, like.dtype))
            continue
        wanted.add(path)
        if path not in arrays:
            raise ValueError(f"{where}: no array for {path}")
        x = arrays[path]
        if x.shape != like.shape or x.dtype != like.dtype:
            raise ValueError(
                f"{where}: {path} is {x.dtype}{list(x.shape)}, the code expects "
                f"{like.dtype}{list(like.shape)}"
            )
        out.append(x)
    extra = sorted(set(arrays) - wanted)
    if extra:
        raise ValueError(f"{where}: unexpected array {extra[0]}")
    return jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(x) for x in out])


def load_pretrained(name: str, root=None) -> Pretrained:
    """The shipped controller ``name`` (one of :data:`NAMES`), restored against the current
    code. ``root``: a folder holding ``<name>/`` (default: the package's own)."""
    from jaxplatoon.ppo.checkpoint import read_config

    if name not in NAMES:
        raise ValueError(f"no pretrained controller {name!r}; shipped: {', '.join(NAMES)}")
    folder = Path(root or HERE) / name
    try:
        meta = json.loads((folder / "meta.json").read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"format {meta.get('format')!r}, the code reads {FORMAT}")
        config, seed = read_config(folder)
        with np.load(folder / "policy.npz", allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        parts = restore_parts(config, seed, arrays, str(folder / "policy.npz"))
        evaluation = json.loads((folder / "eval.json").read_text())
    except (OSError, ValueError, KeyError) as err:
        raise ValueError(
            f"the pretrained controller {name!r} ({folder}) does not restore with this code: "
            f"{err}. Regenerate the shipped controllers with `{REGENERATE}`"
        ) from None
    return Pretrained(name, config, seed, parts, evaluation, meta)


def evaluate(ctrl: Pretrained) -> dict:
    """The evaluation that :func:`export` records: the controller alone, key 1234."""
    from jaxplatoon.evaluation import evaluate_controllers

    return evaluate_controllers({ctrl.name: ctrl.policy}, ctrl.config.platoon, jax.random.key(1234))


def export(run_dir, name: str, root=None, report=print) -> Pretrained:
    """Ship the run in ``run_dir`` (its newest checkpoint) as the pretrained ``name`` under
    ``root`` (default: the package's folder): written beside, then renamed into place. The
    run must be what :func:`train_command` trains (a ``ValueError`` says what differs).
    The recorded evaluation is that of the restored (shipped) parts."""
    import shutil

    from jaxplatoon import __version__
    from jaxplatoon.io import atomic_write_bytes, atomic_write_text
    from jaxplatoon.ppo import PRESETS
    from jaxplatoon.ppo.checkpoint import load_run, read_config, write_config
    from jaxplatoon.ppo.policy import PolicyParts

    config, seed = read_config(run_dir)
    if config != PRESETS[PRESET].replace(controller=name) or seed != SEED:
        raise ValueError(
            f"{run_dir} is not what `{train_command(name)}` trains; the shipped {name!r} must be"
        )
    config, runner = load_run(run_dir, report=report)
    root = Path(root or HERE)
    tmp = root / f".{name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write_config(tmp, config, seed)
    buf = io.BytesIO()
    np.savez_compressed(buf, **policy_arrays(PolicyParts(runner.agent, runner.si_state)))
    atomic_write_bytes(tmp / "policy.npz", buf.getvalue())
    meta = {"format": FORMAT, "trained_by": train_command(name), "version": __version__}
    atomic_write_text(tmp / "meta.json", json.dumps(meta, indent=2))
    with np.load(tmp / "policy.npz", allow_pickle=False) as z:
        parts = restore_parts(config, seed, {k: z[k] for k in z.files})
    ctrl = Pretrained(name, config, seed, parts, {}, meta)
    ev = evaluate(ctrl)
    atomic_write_text(tmp / "eval.json", json.dumps(ev, indent=2))
    dest = root / name
    if dest.exists():
        shutil.rmtree(dest)
    tmp.rename(dest)
    return dataclasses.replace(ctrl, evaluation=ev)
