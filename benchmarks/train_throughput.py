"""End-to-end training throughput: environment steps per second and wall-clock to the
paper's budget (200,000 steps per agent) for each learning controller, 1 and 8 seeds.

The paper preset: 4 platoons x 512 steps = 2048 transitions per update, 10 epochs of
minibatch 64, SI (for safe_rl_si) updated every environment step. Compile time is
measured apart (ahead-of-time ``lower().compile()``); the wall-clock is the compiled
update chunks run to the full budget. With 8 seeds, ``jax.vmap`` trains them at once and
the steps per second count all seeds. The reference is the authors' PyTorch code on this
class of machine (spec section 9): about 30 steps/s with the safety layer and SI, about
1,600 without; those are quoted, not measured here.

Run: ``python benchmarks/train_throughput.py`` (``make bench``); ``--updates N`` runs only N
updates and extrapolates, marked as such.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import jax
from _common import machine, save

from jaxplatoon.ppo import PRESETS, make_trainer

AUTHORS_STEPS_PER_S = {"ppo": 1600.0, "safe_rl": 30.0, "safe_rl_si": 30.0}


def bench(controller: str, seeds: int, qp: str, updates: int | None):
    cfg = PRESETS["paper"].replace(controller=controller, qp_method=qp)
    init, update = make_trainer(cfg)
    chunk = cfg.updates_per_chunk
    total = cfg.num_updates if updates is None else min(updates, cfg.num_updates)

    def run_chunk(runner):
        return jax.lax.scan(lambda r, _: update(r), runner, None, chunk)

    keys = jax.random.split(jax.random.key(0), seeds)
    if seeds == 1:
        init_fn, chunk_fn, arg = jax.jit(init), jax.jit(run_chunk), keys[0]
    else:
        init_fn, chunk_fn, arg = jax.jit(jax.vmap(init)), jax.jit(jax.vmap(run_chunk)), keys
    runner = init_fn(arg)
    t0 = time.perf_counter()
    compiled = chunk_fn.lower(runner).compile()
    compile_s = time.perf_counter() - t0
    n_chunks = max(1, total // chunk)
    t0 = time.perf_counter()
    for _ in range(n_chunks):
        runner, m = compiled(runner)
    jax.block_until_ready(m)
    wall = time.perf_counter() - t0
    steps = n_chunks * chunk * cfg.batch_size * seeds
    rate = steps / wall
    budget = 200_000 * seeds / rate
    return {
        "controller": controller,
        "qp": qp if controller != "ppo" else "-",
        "seeds": seeds,
        "updates_run": n_chunks * chunk,
        "env_steps_per_s": rate,
        "ratio_to_authors": rate / AUTHORS_STEPS_PER_S[controller],
        "paper_budget_s": budget,
        "s_per_seed_budget": budget / seeds,
        "extrapolated": n_chunks * chunk < cfg.num_updates,
        "compile_s": compile_s,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--updates", type=int, default=None, help="updates per run (default: all)")
    ap.add_argument("--seeds", default="1,8")
    ap.add_argument("--qp", default="ipm", help="QP method of the safety layer")
    ap.add_argument("--one", nargs=2, metavar=("CONTROLLER", "SEEDS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:  # one configuration, in its own process
        print(json.dumps(bench(args.one[0], int(args.one[1]), args.qp, args.updates)))
        return
    meta = machine()
    rows = []
    for controller in ("ppo", "safe_rl", "safe_rl_si"):
        for seeds in [int(s) for s in args.seeds.split(",")]:
            # each configuration runs in a fresh process: its own compile, no shared state
            cmd = [sys.executable, __file__, "--one", controller, str(seeds), "--qp", args.qp]
            if args.updates is not None:
                cmd += ["--updates", str(args.updates)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            row = json.loads(out.strip().splitlines()[-1])
            rows.append(row)
            print(row, flush=True)
            write(meta, rows)  # after every row, so an interrupted run keeps its table


def write(meta, rows):
    save(
        "train_throughput",
        meta,
        rows,
        [
            "controller",
            "qp",
            "seeds",
            "updates_run",
            "env_steps_per_s",
            "ratio_to_authors",
            "paper_budget_s",
            "s_per_seed_budget",
            "extrapolated",
            "compile_s",
        ],
        notes=(
            "Paper preset: 4 platoons x 512 steps per update, 10 epochs, minibatch 64; "
            "paper_budget_s = seconds to 200,000 environment steps for every seed of the run "
            "(compile excluded), s_per_seed_budget the same divided by the seeds; "
            "extrapolated from updates_run of the 97 updates where marked. "
            "ratio_to_authors: against the authors' PyTorch figures quoted in the spec (30 "
            "steps/s with safety layer and SI, 1,600 without), not measured here."
        ),
    )


if __name__ == "__main__":
    main()
