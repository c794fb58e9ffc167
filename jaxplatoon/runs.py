"""What a finished run directory holds beyond the trainer's files: the training curve and
the evaluation of the trained controller beside car-following (``training_curve.png``,
``eval.json``, ``eval.md``). The CLI passes :func:`finish_run` to ``train_run`` and
``sweep_run``; the trainer itself draws nothing."""

from __future__ import annotations

import json
from pathlib import Path

import jax

from jaxplatoon.evaluation import eval_markdown, evaluate_controllers
from jaxplatoon.figures import training_curve
from jaxplatoon.io import atomic_write_text
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.policy import trained_policy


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
        ev = evaluate_controllers(
            {config.controller: trained_policy(runner, config), "car_following": "car_following"},
            config.platoon,
            jax.random.key(1234),
        )
        md = eval_markdown(ev)
    atomic_write_text(run_dir / "eval.json", json.dumps(ev, indent=2))
    atomic_write_text(run_dir / "eval.md", md)
    report(md)
    return ev
