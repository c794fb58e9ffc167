"""End-to-end training throughput: environment steps per second and wall-clock to the
paper's budget (200,000 steps per agent) for each learning controller, 1 and 8 seeds, on 1
and N host devices (N = the cores), in the same run.

The paper preset: 4 platoons x 512 steps = 2048 transitions per update, 10 epochs of
minibatch 64, SI (for safe_rl_si) updated every environment step. Compile time is
measured apart (ahead-of-time ``lower().compile()``); the wall-clock is the compiled
update chunks run to the full budget, at the rate of the fastest chunk (this machine's
speed moves by tens of percent between runs of one program). Several seeds train as one sweep
(:func:`jaxplatoon.ppo.sweep.sweep_job`), vmapped or mapped, their members split over the
devices where there are several (as ``sweep`` and ``reproduce`` do by default); one seed
of safe_rl_si splits its SI models over them (as ``train`` does), the others run on one.
The steps per second count all seeds. The reference is the authors' PyTorch code on this
class of machine (spec section 9): about 30 steps/s with the safety layer and SI, about
1,600 without; those are quoted, not measured here.

Run: ``python benchmarks/train_throughput.py`` (``make bench``); ``--updates N`` runs only N
updates and extrapolates, marked as such.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

AUTHORS_STEPS_PER_S = {"ppo": 1600.0, "safe_rl": 30.0, "safe_rl_si": 30.0}


def bench(controller: str, seeds: int, qp: str, updates: int | None, batching: str):
    import jax

    from jaxplatoon.ppo import PRESETS, make_trainer
    from jax.sharding import NamedSharding, PartitionSpec

    from jaxplatoon.ppo.sharding import (
        member_mesh,
        model_mesh,
        model_sharding,
        place,
        splits_models,
    )
    from jaxplatoon.ppo.sweep import Sweep, sweep_job

    cfg = PRESETS["paper"].replace(controller=controller, qp_method=qp)
    chunk = cfg.updates_per_chunk
    total = cfg.num_updates if updates is None else min(updates, cfg.num_updates)
    if seeds == 1:  # as train does: the SI models split over the devices where it can
        split = jax.device_count() > 1 and splits_models(cfg) and batching != "unsplit"
        mesh = model_mesh() if split else None
        init, update = make_trainer(cfg, model_sharding(cfg, mesh) if split else None)
        runner = jax.jit(init)(jax.random.key(0))
        if split:
            runner = place(runner, NamedSharding(mesh, PartitionSpec()))
        chunk_fn = jax.jit(lambda r, n: jax.lax.scan(lambda r, _: update(r), r, None, chunk))
    else:
        mesh = member_mesh() if jax.device_count() > 1 else None
        job = sweep_job(Sweep(cfg, seeds=tuple(range(seeds)), batching=batching), mesh=mesh)
        runner = jax.jit(job.init)()
        if mesh is not None:
            runner = place(runner, job.shardings(jax.eval_shape(job.init), mesh))
        chunk_fn = jax.jit(job.chunk)
    t0 = time.perf_counter()
    compiled = chunk_fn.lower(runner, chunk).compile()
    compile_s = time.perf_counter() - t0
    n_chunks = max(1, total // chunk)
    times = []
    for _ in range(n_chunks):
        t0 = time.perf_counter()
        runner, m = compiled(runner, chunk)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    rate = chunk * cfg.batch_size * seeds / min(times)  # the best chunk: the least noise
    budget = 200_000 * seeds / rate
    return {
        "controller": controller,
        "qp": qp if controller != "ppo" else "-",
        "seeds": seeds,
        "devices": jax.device_count(),
        "batching": batching,
        "updates_run": n_chunks * chunk,
        "env_steps_per_s": rate,
        "ratio_to_authors": rate / AUTHORS_STEPS_PER_S[controller],
        "paper_budget_s": budget,
        "s_per_seed_budget": budget / seeds,
        "extrapolated": n_chunks * chunk < cfg.num_updates,
        "compile_s": compile_s,
        "wall_s": sum(times),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--updates", type=int, default=None, help="updates per run (default: all)")
    ap.add_argument("--seeds", default="1,8")
    ap.add_argument("--controllers", default="ppo,safe_rl,safe_rl_si")
    ap.add_argument("--batchings", default="vmap,map", help="how several seeds are batched")
    ap.add_argument("--qp", default="ipm", help="QP method of the safety layer")
    ap.add_argument("--out", default="train_throughput", help="name of the result files")
    ap.add_argument("--one", nargs=3, metavar=("CONTROLLER", "SEEDS", "BATCHING"),
                    help=argparse.SUPPRESS)  # fmt: skip
    args = ap.parse_args()
    if args.one:  # one configuration, in its own process
        c, seeds, batching = args.one
        print(json.dumps(bench(c, int(seeds), args.qp, args.updates, batching)))
        return
    from _common import machine
    from jaxplatoon.process import cores

    meta = machine()
    rows = []
    for controller in args.controllers.split(","):
        for seeds in [int(s) for s in args.seeds.split(",")]:
            for batching in args.batchings.split(",") if seeds > 1 else ["-"]:
                for devices in sorted({1, cores()}):
                    rows.append(one(controller, seeds, batching, devices, args))
                    write(meta, rows, args.out)  # after every row: an interrupted run keeps it
            if seeds == 1 and controller == "safe_rl_si" and cores() > 1:
                # N devices, the models not split: what the split itself gives
                rows.append(one(controller, 1, "unsplit", cores(), args))
                write(meta, rows, args.out)


def one(controller, seeds, batching, devices, args) -> dict:
    """One configuration in a fresh process: its own compile and device count."""
    cmd = [sys.executable, __file__, "--one", controller, str(seeds), batching, "--qp", args.qp]
    if args.updates is not None:
        cmd += ["--updates", str(args.updates)]
    env = dict(os.environ, JAX_NUM_CPU_DEVICES=str(devices))
    env.pop("XLA_FLAGS", None)
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env).stdout
    row = json.loads(out.strip().splitlines()[-1])
    print(row, flush=True)
    return row


def write(meta, rows, name="train_throughput"):
    from _common import save

    for r in rows:  # against the same configuration on one device, measured in this run
        batching = "-" if r["batching"] == "unsplit" else r["batching"]
        ones = [
            o["env_steps_per_s"]
            for o in rows
            if o["devices"] == 1
            and o["batching"] == batching
            and all(o[k] == r[k] for k in ("controller", "seeds", "qp"))
        ]
        r["ratio_to_1_device"] = r["env_steps_per_s"] / ones[0] if ones else None
    save(
        name,
        meta,
        rows,
        [
            "controller",
            "qp",
            "seeds",
            "devices",
            "batching",
            "updates_run",
            "env_steps_per_s",
            "ratio_to_1_device",
            "ratio_to_authors",
            "paper_budget_s",
            "s_per_seed_budget",
            "extrapolated",
            "compile_s",
        ],
        notes=(
            "Paper preset: 4 platoons x 512 steps per update, 10 epochs, minibatch 64; "
            "devices = CPU devices JAX had (several seeds split over them; one seed of "
            "safe_rl_si splits its SI models, the others run on one); paper_budget_s = "
            "seconds to 200,000 environment steps for every seed of the run (compile "
            "excluded), s_per_seed_budget the same divided by the seeds; "
            "extrapolated from updates_run of the 97 updates where marked, at the rate of the "
            "fastest chunk of 8 updates. "
            "batching: of several seeds; for one seed, unsplit = the SI models not split over "
            "the devices. ratio_to_1_device: against the same row on one device, in this run. "
            "ratio_to_authors: against the authors' PyTorch figures quoted in the spec (30 "
            "steps/s with safety layer and SI, 1,600 without), not measured here."
        ),
    )


if __name__ == "__main__":
    main()
