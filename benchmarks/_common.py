"""Shared helpers for the benchmarks: machine description, timing, result files."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax

from jaxplatoon.io import format_cell, markdown_table
from jaxplatoon.io import machine as machine  # re-exported for the benchmarks

RESULTS = Path(__file__).resolve().parent / "results"


def timeit(fn, *args, repeats: int = 3, min_time: float = 0.2):
    """Best wall-clock seconds per call of ``fn(*args)`` (blocked), after one warm-up call.

    Returns ``(compile_plus_first_call_s, best_s)``.
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        while True:
            jax.block_until_ready(fn(*args))
            n += 1
            el = time.perf_counter() - t0
            if el >= min_time:
                break
        best = min(best, el / n)
    return first, best


def save(name: str, meta: dict, rows: list[dict], columns: list[str], notes: str = "") -> None:
    """Write ``results/NAME.json`` and ``results/NAME.md`` and print the table."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / f"{name}.json").write_text(json.dumps({"machine": meta, "rows": rows}, indent=2))
    lines = [
        f"# {name}",
        "",
        f"Machine: {meta['cpu']}, {meta['cores']} cores, jax {meta['jax']} ({meta['backend']}), "
        f"{meta['date']}.",
        "",
    ]
    if notes:
        lines += [notes, ""]
    lines.append(markdown_table(columns, rows, format_cell))
    text = "\n".join(lines) + "\n"
    (RESULTS / f"{name}.md").write_text(text)
    print(text)
