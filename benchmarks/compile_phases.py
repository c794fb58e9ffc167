"""Where XLA:CPU spends a program's compile: its phases, read from JAX's own profiler.

``compile_profile.py`` splits a user's programs into trace, lowering and XLA compile
seconds. This benchmark opens the last of these. Each program (the trainers' chunks and the
evaluation/falsifier programs of ``compile_profile.py``) is lowered, then compiled cold
(persistent cache off, in-memory caches cleared) under ``jax.profiler.trace``. The XLA
events of that trace (:data:`PHASES`) give per program:

- the whole backend compile (``PjRtCpuClient::Compile``);
- the HLO optimisation passes (before and after layout assignment);
- the emission of the executable's thunks and the IR of their kernels;
- the code generation of the fusion kernels, as wall seconds and as thread-seconds over
  XLA's code-generation threads, and how many kernels it compiled;
- the loading of the compiled kernels into the executable.

Best of ``--repeats`` rounds (the round with the least whole compile), ``--preset`` (default
fast). Run: ``python benchmarks/compile_phases.py [--preset fast] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import jax
from _common import machine, save
from compile_profile import evaluation_programs, trainer_programs

from jaxplatoon.ppo import PRESETS

# phase: (an XLA profiler event's name, or the start of it with "*", and how its events
# are counted: "s" their seconds, "n" their number)
PHASES = {
    "XLA compile s": ("PjRtCpuClient::Compile", "s"),
    "HLO passes s": ("HLO passes *", "s"),
    "thunk and kernel IR emission s": ("ThunkEmitter::EmitEntryComputation", "s"),
    "kernel codegen wall s": ("JitCompiler::Compile", "s"),
    "kernel codegen thread-s": ("FusionCompiler::Compile", "s"),
    "fusion kernels": ("FusionCompiler::Compile", "n"),
    "loading kernels s": ("ThunkEmitter::ConsumeKernels", "s"),
}


def _matches(name: str, pattern: str) -> bool:
    return name.startswith(pattern[:-1]) if pattern.endswith("*") else name == pattern


def phases(events) -> dict:
    """:data:`PHASES` of ``(name, seconds)`` profiler events. A profile without XLA:CPU's
    compile event is refused, naming the events it has."""
    events = list(events)
    if not any(name == PHASES["XLA compile s"][0] for name, _ in events):
        seen = sorted({name for name, _ in events})[:20]
        raise RuntimeError(
            f"compile_phases: the profile holds no {PHASES['XLA compile s'][0]!r} event, so "
            f"this XLA names its compile phases otherwise; it has e.g. {seen}"
        )
    out = {}
    for phase, (pattern, how) in PHASES.items():
        hits = [s for name, s in events if _matches(name, pattern)]
        out[phase] = len(hits) if how == "n" else sum(hits)
    return out


def profile_events(trace_dir: Path) -> list:
    """``(name, seconds)`` of every event of every host thread in the trace under
    ``trace_dir``."""
    found = sorted(Path(trace_dir).rglob("*.xplane.pb"))
    if len(found) != 1:
        raise RuntimeError(f"compile_phases: expected one profile under {trace_dir}, got {found}")
    data = jax.profiler.ProfileData.from_file(str(found[0]))
    return [
        (ev.name, ev.duration_ns / 1e9)
        for plane in data.planes
        for line in plane.lines
        for ev in line.events
    ]


def cold_phases(fn, args, repeats: int) -> dict:
    """``jax.jit(fn)`` lowered for ``args`` and compiled ``repeats`` times from empty caches
    under the profiler: the phases of the round with the least XLA compile."""
    best = None
    for _ in range(repeats):
        jax.clear_caches()
        lowered = jax.jit(fn).lower(*args)
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d):
                t0 = time.perf_counter()
                lowered.compile()
                wall = time.perf_counter() - t0
            row = {"compile wall s": wall, **phases(profile_events(d))}
        if best is None or row["XLA compile s"] < best["XLA compile s"]:
            best = row
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="fast", choices=sorted(PRESETS))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)  # cold: every compile is real
    rows = []
    for programs in (trainer_programs, evaluation_programs):
        for name, fn, fn_args in programs(PRESETS[args.preset]):
            rows.append({"program": name, **cold_phases(fn, fn_args, args.repeats)})
            print({k: round(v, 3) if isinstance(v, float) else v for k, v in rows[-1].items()})
    save(
        "compile_phases",
        machine(),
        rows,
        list(rows[0]),
        notes=(
            f"XLA:CPU's compile of each program by phase (JAX profiler events), cold, best of "
            f"{args.repeats}, {args.preset} preset. The kernels are generated on XLA's "
            "code-generation threads, so their thread-seconds can exceed their wall seconds."
        ),
    )


if __name__ == "__main__":
    main()
