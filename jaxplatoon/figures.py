"""Figures (PNG, matplotlib with the Agg backend), each written atomically."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from jaxplatoon.io import atomic_write_bytes


def _save(fig, path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def training_curve(rows: list[dict], path, title: str = "") -> None:
    """Mean episode return per update against environment steps (paper Fig. "training")."""
    plt = _plt()
    steps = np.array([r["env_steps"] for r in rows if r["episodes"] > 0])
    ret = np.array([r["mean_return"] for r in rows if r["episodes"] > 0])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, ret, marker=".", lw=1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode return")
    ax.set_title(f"Training reward per episode {title}".strip())
    ax.grid(alpha=0.3)
    _save(fig, path)
    plt.close(fig)
