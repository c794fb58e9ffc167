"""Peak memory of training with learned SI against the number of platoons.

For every size: XLA's memory estimate of the compiled training chunk
(``jaxplatoon.ppo.memory.program_bytes``: runner state in and out, temporaries, code),
which is what ``train`` checks before it starts. For the smaller sizes also the measured
peak resident memory (``ru_maxrss``) of a fresh process that compiles and runs one update;
it includes Python, JAX's runtime and the compiler, so it sits above the estimate by a
roughly constant amount. Then the largest number of platoons whose estimate fits in the
memory budget (default 24 GiB), found by bisection on the estimate.

Two layouts of the learned SI (the paper's defaults: buffer 10,000, batch 256):
shared (one model per identified HDV position, fed by every platoon; a step adds one row
per platoon, so above 10,000 platoons the buffer is raised to the number of platoons,
which ``TrainConfig`` requires) and per-platoon
(heterogeneous drivers, one model per platoon and position, ``--heterogeneous``).
safe_rl_si with the IPM and the fast preset's rollout (128 steps, 8 minibatches, 4 epochs),
one update per chunk.

Run: ``python benchmarks/memory.py [--sizes 64,...] [--measure 64,256] [--budget-gib 24]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys

import jax
from _common import machine, save

from jaxplatoon.config import PlatoonConfig
from jaxplatoon.ppo import PRESETS, make_chunk, make_trainer
from jaxplatoon.ppo.memory import GIB, program_bytes

LAYOUTS = {"shared": False, "per-platoon": True}


def config(platoons: int, heterogeneous: bool):
    """safe_rl_si at ``platoons``; shared models above 10,000 platoons get a buffer of one
    row per platoon (a step adds that many), the paper's 10,000 below."""
    base = PRESETS["fast"].replace(controller="safe_rl_si", updates_per_chunk=1)
    if not heterogeneous and platoons > base.learned_si.buffer:
        base = base.replace(learned_si=dataclasses.replace(base.learned_si, buffer=platoons))
    return base.replace(
        num_envs=platoons,
        total_timesteps=platoons * base.num_steps,
        platoon=PlatoonConfig(heterogeneous=heterogeneous),
    )


def estimate(cfg) -> dict:
    init, update = make_trainer(cfg)
    abstract = jax.eval_shape(init, jax.random.key(0))
    return program_bytes(jax.jit(make_chunk(update, 1)).lower(abstract, 1).compile())


MEASURE = """
import resource, sys, jax
sys.path.insert(0, {here!r})
from memory import config
from jaxplatoon.ppo import make_chunk, make_trainer
init, update = make_trainer(config({b}, {het}))
runner = jax.jit(init)(jax.random.key(0))
runner, m = jax.jit(make_chunk(update, 1))(runner, 1)
jax.block_until_ready(m)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)
"""


def measured_peak(b: int, het: bool) -> int:
    from pathlib import Path

    code = MEASURE.format(here=str(Path(__file__).resolve().parent), b=b, het=het)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(r.stdout.strip().splitlines()[-1])


def largest_fit(het: bool, budget: int, lo: int, hi: int) -> tuple[int, dict]:
    """Bisection on the estimate over multiples of 8 platoons, to within 1/64 of the size:
    the largest size found below ``hi`` whose peak fits ``budget`` (``lo`` must fit)."""
    best = (lo, estimate(config(lo, het)))
    while hi - lo > max(8, lo // 64):
        mid = (lo + hi) // 16 * 8
        est = estimate(config(mid, het))
        if est["peak"] <= budget:
            lo, best = mid, (mid, est)
        else:
            hi = mid
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="64,256,1024,4096,16384,65536")
    ap.add_argument("--measure", default="64,1024")
    ap.add_argument("--budget-gib", type=float, default=24.0)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    measure = {int(s) for s in args.measure.split(",") if s}
    budget = int(args.budget_gib * GIB)
    rows, fits = [], {}
    for layout, het in LAYOUTS.items():
        for b in sizes:
            est = estimate(config(b, het))
            row = {
                "layout": layout,
                "platoons": b,
                "estimate_gib": est["peak"] / GIB,
                "state_gib": est["arguments"] / GIB,
                "temporaries_gib": est["temporaries"] / GIB,
                "measured_peak_rss_gib": measured_peak(b, het) / GIB if b in measure else "",
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
        # bracket the budget (doubling past the sizes estimated if they all fit), then bisect
        peaks = {r["platoons"]: r["estimate_gib"] * GIB for r in rows if r["layout"] == layout}
        under = [b for b, p in peaks.items() if p <= budget]
        over = [b for b, p in peaks.items() if p > budget]
        if not under:
            fits[layout] = None
            continue
        while not over:
            b = 2 * max(under)
            (over if estimate(config(b, het))["peak"] > budget else under).append(b)
        b, est = largest_fit(het, budget, max(under), min(over))
        fits[layout] = {"platoons": b, "estimate_gib": est["peak"] / GIB}
        print(layout, "largest fit", fits[layout], flush=True)
    notes = (
        "safe_rl_si (IPM, learned SI with the paper's buffer 10,000 and batch 256; shared models "
        "above 10,000 platoons get a buffer of one row per platoon), fast-preset "
        "rollout of 128 steps, one update per chunk. `estimate_gib`: XLA's memory analysis of "
        "the compiled chunk (what `train` checks before it starts); `state_gib`: the runner "
        "state alone; `measured_peak_rss_gib`: peak resident memory of a fresh process that "
        "compiles and runs one update (Python, the JAX runtime and the compiler included). "
        f"Largest number of platoons whose estimate fits in {args.budget_gib:g} GiB: "
        + "; ".join(
            f"{k}: {'none of the sizes' if v is None else v['platoons']}"
            + ("" if v is None else f" ({v['estimate_gib']:.2f} GiB)")
            for k, v in fits.items()
        )
        + " (the estimate alone: the process itself adds about 1.1 GiB, the difference between "
        "the measured and the estimated peaks). Command: `python benchmarks/memory.py`."
    )
    cols = ["layout", "platoons", "estimate_gib", "state_gib", "temporaries_gib"]
    save(
        "memory", {**machine(), "largest_fit": fits}, rows, [*cols, "measured_peak_rss_gib"], notes
    )


if __name__ == "__main__":
    main()
