"""XLA:CPU compiler options against compile and run time of the safe_rl_si train chunk.

Each option runs in a fresh process (XLA reads ``XLA_FLAGS`` once, when it starts), with
the persistent cache off: the chunk of ``updates_per_chunk`` updates is compiled, run once,
then run ``--runs`` times more (best kept). The rounds alternate the options, so a shared
machine's drift spreads over all of them; per option the best compile and the best run
over ``--rounds`` rounds are kept. ``bitwise`` says whether the trained runner after the
runs is bit for bit the default's (a digest of every leaf's bytes).

Run: ``python benchmarks/compiler_options.py [--preset paper] [--rounds 2]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from _common import machine, save

OPTIONS = {  # name: (XLA_FLAGS, jax_disable_most_optimizations)
    "default": ("", False),
    "llvm expensive passes off": ("--xla_llvm_disable_expensive_passes=true", False),
    "backend optimisation level 0": ("--xla_backend_optimization_level=0", False),
    "fusion emitters off": ("--xla_cpu_use_fusion_emitters=false", False),
    "XNNPACK off": ("--xla_cpu_use_xnnpack=false", False),
    "jax_disable_most_optimizations": ("", True),
    # what the test processes compile (tests/conftest.py QUICK_BUILD)
    "the tests' quick build": (
        "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
        " --xla_llvm_disable_expensive_passes=true",
        False,
    ),
}

CHILD = r"""
import json, sys, time
import jax
jax.config.update("jax_enable_compilation_cache", False)
jax.config.update("jax_disable_most_optimizations", sys.argv[3] == "1")
import jax.numpy as jnp
from bitwise_digests import digest
from jaxplatoon.ppo import PRESETS
from jaxplatoon.ppo import train as T
cfg = PRESETS[sys.argv[1]].replace(controller="safe_rl_si")
init, update = T.make_trainer(cfg)
runner = jax.jit(init)(jax.random.key(0))
n = jnp.int32(cfg.updates_per_chunk)
chunk = jax.jit(T.make_chunk(update, cfg.updates_per_chunk))
t0 = time.perf_counter()
compiled = chunk.lower(runner, n).compile()
compile_s = time.perf_counter() - t0
runner = jax.block_until_ready(compiled(runner, n)[0])
runs = []
for _ in range(int(sys.argv[2])):
    t0 = time.perf_counter()
    runner = jax.block_until_ready(compiled(runner, n)[0])
    runs.append(time.perf_counter() - t0)
print(json.dumps({"compile_s": compile_s, "run_s": min(runs), "digest": digest(runner, "chunk")}))
"""


def measure(flags: str, disable_most: bool, preset: str, runs: int) -> dict:
    here = str(Path(__file__).resolve().parent)  # the child imports bitwise_digests
    path = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
    env = dict(os.environ, XLA_FLAGS=flags, JAX_NUM_CPU_DEVICES="1", PYTHONPATH=path)
    args = [sys.executable, "-c", CHILD, preset, str(runs), "1" if disable_most else "0"]
    out = subprocess.run(args, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    best: dict = {}
    for r in range(a.rounds):
        for name, (flags, most) in OPTIONS.items():
            m = measure(flags, most, a.preset, a.runs)
            print(f"round {r + 1} {name}: {m}", flush=True)
            b = best.setdefault(name, dict(m, flags=flags or "-"))
            b["compile_s"] = min(b["compile_s"], m["compile_s"])
            b["run_s"] = min(b["run_s"], m["run_s"])
    base = best["default"]
    rows = [
        {
            "option": name,
            "flags": b["flags"],
            "compile_s": b["compile_s"],
            "run_s": b["run_s"],
            "compile_ratio_to_default": b["compile_s"] / base["compile_s"],
            "run_ratio_to_default": b["run_s"] / base["run_s"],
            "bitwise": b["digest"] == base["digest"],
        }
        for name, b in best.items()
    ]
    notes = (
        f"safe_rl_si train chunk, {a.preset} preset; cold compile (no persistent cache) and "
        f"best run of {a.runs} chunks after one, best of {a.rounds} alternating rounds, each "
        "option in a fresh process. bitwise: the trained runner equals the default's."
    )
    save(f"compiler_options_{a.preset}", machine(), rows, list(rows[0]), notes)


if __name__ == "__main__":
    main()
