"""Run comparison: ``python -m jaxplatoon compare RUN_DIR...``.

Reads each run or sweep directory as the trainer left it (``config.json`` or
``sweep.json``, ``metrics.jsonl``, ``eval.json`` where there is one) and writes
``compare.png`` (the training curves overlaid; a sweep's or vmapped seeds' members as the
mean with a 95 % band) and ``compare.md`` (the evaluations side by side and the config
fields that differ between the runs).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxplatoon.config import flat_dict
from jaxplatoon.io import atomic_write_text, markdown_table

EVAL_KEYS = ("mean_return", "collision_rate", "mean_headway", "string_stability", "mean_abs_u_safe")


class Run(NamedTuple):
    """One directory's training record."""

    name: str
    config: dict  # flattened: "platoon.reward.kappa" -> value
    env_steps: np.ndarray  # (updates,)
    returns: np.ndarray  # (members, updates), NaN before a member's first episode
    evaluation: dict | None  # the trained controller's training-scenario metrics


def load(run_dir) -> Run:
    """A run directory (``train``) or a sweep directory (``sweep``; its members are the
    band); a ``ValueError`` names what is missing."""
    d = Path(run_dir)
    rows_path = d / "metrics.jsonl"
    if not rows_path.is_file():
        raise ValueError(f"{d} is not a run directory: it has no metrics.jsonl")
    rows = [json.loads(line) for line in rows_path.read_text().splitlines() if line.strip()]
    if not rows:
        raise ValueError(f"{rows_path} holds no updates yet")
    if (d / "sweep.json").is_file():
        sweep = json.loads((d / "sweep.json").read_text())
        config = {
            **flat_dict(sweep["base"]),
            "seeds": sweep.get("seeds"),
            "grid": sweep.get("grid"),
        }
        ev_dir = d / "best"
    elif (d / "config.json").is_file():
        saved = json.loads((d / "config.json").read_text())
        config = {**flat_dict(saved.get("config", {})), "seed": saved.get("seed")}
        ev_dir = d
    else:
        raise ValueError(f"{d} has neither config.json nor sweep.json")

    def column(key):
        x = np.asarray([r[key] if r[key] is not None else np.nan for r in rows], np.float64)
        return x if x.ndim == 2 else x[:, None]  # (updates, members)

    steps, episodes, ret = column("env_steps"), column("episodes"), column("mean_return")
    returns = np.where(episodes > 0, ret, np.nan).T
    evaluation = None
    if (ev_dir / "eval.json").is_file():
        ev = json.loads((ev_dir / "eval.json").read_text())
        controller = config.get("controller")
        if controller in ev:
            evaluation = ev[controller]["training scenario"]
    return Run(d.name, config, steps[:, 0], returns, evaluation)


def config_diff(runs: list[Run]) -> dict:
    """The config fields whose values differ between the runs: ``{field: [value per run]}``."""
    keys = sorted(set().union(*(r.config for r in runs)))
    out = {}
    for k in keys:
        values = [r.config.get(k) for r in runs]
        if any(json.dumps(v) != json.dumps(values[0]) for v in values[1:]):
            out[k] = values
    return out


def figure(runs: list[Run], path) -> None:
    """The mean episode return against environment steps, one line (and band) per run."""
    from jaxplatoon.figures import mean_band, pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in runs:
        label = r.name if r.returns.shape[0] == 1 else f"{r.name} ({r.returns.shape[0]} members)"
        mean_band(ax, r.env_steps, r.returns, label)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, path)
    plt.close(fig)


def markdown(runs: list[Run]) -> str:
    """The final returns, the evaluations side by side and the differing config fields."""
    names = [r.name for r in runs]

    def last(r):
        final = r.returns[:, -1]
        ok = final[~np.isnan(final)]
        return (
            "-" if not ok.size else f"{ok.mean():.1f}" + (f" (n={ok.size})" if ok.size > 1 else "")
        )

    rows = [["final mean return (training)", *map(last, runs)]]
    for k in EVAL_KEYS:
        cells = []
        for r in runs:
            v = None if r.evaluation is None else r.evaluation.get(k)
            cells.append("-" if v is None else f"{v:.4g}")
        rows.append([f"eval: {k}", *cells])
    diff = config_diff(runs)
    diff_rows = [[k, *(json.dumps(v) for v in vs)] for k, vs in diff.items()]
    lines = [
        "# Run comparison",
        "",
        "![training curves](compare.png)",
        "",
        "Evaluation: the trained controller on the training scenario (`eval.json`; a "
        "sweep's from its best member).",
        "",
        markdown_table(["", *names], rows),
        "",
        "## Config fields that differ",
        "",
        markdown_table(["field", *names], diff_rows) if diff_rows else "None: the same config.",
        "",
    ]
    return "\n".join(lines)


def compare(run_dirs, out) -> list[Run]:
    """``compare.png`` and ``compare.md`` of ``run_dirs`` (at least two) into ``out``."""
    if len(run_dirs) < 2:
        raise ValueError(f"compare needs at least two run directories, got {len(run_dirs)}")
    runs = [load(d) for d in run_dirs]
    out = Path(out)
    figure(runs, out / "compare.png")
    atomic_write_text(out / "compare.md", markdown(runs))
    return runs
