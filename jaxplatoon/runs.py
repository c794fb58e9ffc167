"""What a finished run directory holds beyond the trainer's files: the training curve and
the evaluation of the trained controller beside car-following (``training_curve.png``,
``eval.json``, ``eval.md``). The CLI passes :func:`finish_run` to ``train_run`` and
``sweep_run``; the trainer itself draws nothing."""

from __future__ import annotations

import json
from pathlib import Path

import jax

from jaxplatoon import background
from jaxplatoon.evaluation import WithParts, compile_ahead, eval_markdown, evaluate_controllers
from jaxplatoon.figures import training_curve
from jaxplatoon.io import atomic_write_text
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.policy import PolicyParts, policy_of_parts
from jaxplatoon.ppo.sharding import uncommitted

EVAL_KEY = 1234  # the evaluation's key: every run is evaluated on the same platoons
_AHEAD: dict = {}  # config -> the Future of its evaluation compiled ahead (prepare_finish)


def _controllers(config: TrainConfig, parts) -> dict:
    """What :func:`finish_run` evaluates: the trained controller beside car-following."""
    return {config.controller: WithParts(policy_of_parts(config), parts),
            "car_following": "car_following"}  # fmt: skip


def prepare_finish(config: TrainConfig) -> None:
    """Start compiling :func:`finish_run`'s evaluation of ``config`` on a background thread
    (:mod:`jaxplatoon.background`) while the run trains, once its trainer is compiled;
    the evaluation then finds its programs compiled. Nothing to do for several CAVs."""
    if config.platoon.cavs or config in _AHEAD:
        return

    def ahead():
        from jaxplatoon.ppo.train import make_trainer

        runner = jax.eval_shape(make_trainer(config)[0], jax.random.key(0))
        plain = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)  # noqa: E731 - host arrays
        parts = jax.tree.map(plain, PolicyParts(runner.agent, runner.si_state))
        compile_ahead(_controllers(config, parts), config.platoon, jax.random.key(EVAL_KEY))

    _AHEAD[config] = background.after_release(ahead)  # once the trainer is compiled


def finish_run(config: TrainConfig, runner, rows, run_dir, report=print) -> dict:
    """The training curve and the evaluation of ``runner`` beside car-following into
    ``run_dir``; returns the evaluation (also reported as markdown). Several CAVs are
    evaluated by :func:`jaxplatoon.multi.evaluate.evaluate_run`."""
    run_dir = Path(run_dir)
    training_curve(rows, run_dir / "training_curve.png", title=config.controller)
    if config.platoon.cavs:
        from jaxplatoon.multi.evaluate import evaluate_run

        ev, md = evaluate_run(config, runner)
    else:
        ahead = _AHEAD.pop(config, None)
        if ahead is not None:  # compiled ahead, or it failed: then the evaluation compiles
            background.release()  # (started already, unless the run trained nothing)
            ahead.exception()
        # uncommitted, as the program was compiled ahead for (a sweep's member is a slice
        # of its runner, committed to the devices it was split over)
        parts = uncommitted(PolicyParts(runner.agent, runner.si_state))
        ev = evaluate_controllers(
            _controllers(config, parts), config.platoon, jax.random.key(EVAL_KEY)
        )
        md = eval_markdown(ev)
    atomic_write_text(run_dir / "eval.json", json.dumps(ev, indent=2))
    atomic_write_text(run_dir / "eval.md", md)
    report(md)
    return ev
