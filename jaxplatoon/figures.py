"""Figures (PNG, matplotlib with the Agg backend), each written atomically: a run's
training curve, the helpers the reproduction's figures (:mod:`jaxplatoon.paper.figures`)
share, and animations of rollouts (:func:`animate`, :func:`animate_controllers`, from
:mod:`jaxplatoon.animation`)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from jaxplatoon.animation import animate, animate_controllers  # noqa: F401 (figures.animate)
from jaxplatoon.controllers import CONTROLLERS
from jaxplatoon.io import atomic_write_bytes


def save_figure(fig, path) -> None:
    """``fig`` as a PNG at ``path``, written atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())


def pyplot():
    """matplotlib.pyplot on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def training_curve(rows: list[dict], path, title: str = "") -> None:
    """Mean episode return per update against environment steps (paper Fig. "training")."""
    plt = pyplot()
    steps = np.array([r["env_steps"] for r in rows if r["episodes"] > 0])
    ret = np.array([r["mean_return"] for r in rows if r["episodes"] > 0])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, ret, marker=".", lw=1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode return")
    ax.set_title(f"Training reward per episode {title}".strip())
    ax.grid(alpha=0.3)
    save_figure(fig, path)
    plt.close(fig)


LABELS = {name: c.label for name, c in CONTROLLERS.items()}


def mean_band(ax, x, ys, label):
    """The mean over seeds (rows of ``ys``) with its 95 % interval as a band."""
    from jaxplatoon.analysis import mean_ci

    ys = np.asarray(ys, np.float64)
    ok = ~np.isnan(ys).any(axis=0)
    m, h = mean_ci(ys[:, ok])
    (line,) = ax.plot(np.asarray(x)[ok], m, lw=1.2, label=label)
    if not np.isnan(h).all():
        ax.fill_between(np.asarray(x)[ok], m - h, m + h, color=line.get_color(), alpha=0.2)
