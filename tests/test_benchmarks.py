"""The benchmarks call trainer internals (``env_step``, ``sgd_epochs``, ...) that tests do
not pin; here their programs are traced against the library as it is, at a tiny size and
without compiling, so a changed signature fails here rather than in ``make bench``. The
benchmarks' own readers (digest differences, XLA's compile phases) are checked on small
inputs."""

import importlib
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import QUICK_XLA_FLAGS

from jaxplatoon.ppo import TrainConfig
from jaxplatoon.ppo import train as T

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
report = importlib.import_module("report")  # an import error fails here, never skips
update_profile = importlib.import_module("update_profile")
compile_profile = importlib.import_module("compile_profile")
compile_phases = importlib.import_module("compile_phases")
bitwise_digests = importlib.import_module("bitwise_digests")
compiler_options = importlib.import_module("compiler_options")
importlib.import_module("platoon_scale")
importlib.import_module("multi_guarantee")
importlib.import_module("cooperation")

TINY = TrainConfig(num_envs=4, num_steps=8, total_timesteps=64, update_epochs=1, num_minibatches=2)


def test_importing_the_benchmarks_leaves_the_persistent_compilation_cache_on():
    """Every test worker imports (collects) this module: a benchmark that turned the cache
    off at import would make every later compile of the worker a cold one."""
    import os

    assert jax.config.jax_enable_compilation_cache
    assert jax.config.jax_compilation_cache_dir == os.environ["JAX_COMPILATION_CACHE_DIR"]


def test_update_profile_pieces_trace():
    c = T.components(TINY)
    runner = jax.eval_shape(lambda k: T.init_runner(c, k), jax.random.key(0))
    traj = jax.eval_shape(update_profile.rollout(c), runner)[1]
    data = jax.eval_shape(update_profile.flat_data, traj)
    pieces = update_profile.pieces(TINY, runner, data)
    assert len(pieces) == 7
    for name, fn, args in pieces:
        assert jax.tree.leaves(jax.eval_shape(fn, *args)), name


def test_report_flop_counts_trace():
    traced = []

    def flops(fn, *args):
        traced.append(jax.eval_shape(fn, *args))
        return 1.0

    row = report.controller_flops("safe_rl_si", cfg=TINY, flops=flops)
    assert len(traced) == 3 and row["flops_per_transition"] > 0  # step, a layer pass, update


def test_compile_profile_programs_trace():
    """Every program the compile profile compiles traces at a tiny size, from abstract
    inputs (the benchmark builds none of its inputs by running anything)."""
    names = []
    for programs in compile_profile.PROGRAMS:
        for name, fn, args in programs(TINY):
            assert jax.tree.leaves(jax.eval_shape(fn, *args)), name
            names.append(name)
    assert len(names) == len(set(names)) == 3 + 8 + 2


def test_compile_phases_are_read_from_the_profile_of_a_compile(tmp_path):
    """compile_phases: a program compiled under JAX's profiler (a random constant of 30
    bits makes it a program of its own, so the persistent cache cannot serve it) has a
    positive XLA compile holding its phases; a profile without XLA:CPU's compile event is
    refused, naming what it holds."""
    import random

    import jax.numpy as jnp

    k = random.SystemRandom().getrandbits(30)
    lowered = jax.jit(lambda x: jnp.sin(x.astype(jnp.float32)) + (x * k) % 7).lower(jnp.arange(8))
    with jax.profiler.trace(str(tmp_path)):
        lowered.compile()
    ph = compile_phases.phases(compile_phases.profile_events(tmp_path))
    assert set(ph) == set(compile_phases.PHASES) and ph["XLA compile s"] > 0
    assert 0 < ph["HLO passes s"] + ph["kernel codegen wall s"] <= ph["XLA compile s"]
    assert isinstance(ph["fusion kernels"], int) and ph["fusion kernels"] >= 0
    with pytest.raises(RuntimeError, match="no 'PjRtCpuClient::Compile' event.*'ThunkX'"):
        compile_phases.phases([("ThunkX", 1.0)])


def test_digest_differences_are_measured_per_kind_of_leaf():
    """bitwise_digests.difference: zero for the same leaves; the largest float difference,
    absolute and relative to the leaf's scale; the share of discrete entries that differ."""
    a = [np.array([1.0, 2.0, np.inf], np.float32), np.array([True, False, True, True])]
    assert bitwise_digests.difference(a, a) == {
        "max_abs": 0.0,
        "max_rel": 0.0,
        "discrete_differ": 0.0,
    }
    b = [np.array([1.0, 2.5, np.inf], np.float32), np.array([True, True, True, True])]
    d = bitwise_digests.difference(b, a)
    assert d["max_abs"] == 0.5 and d["max_rel"] == 0.25 and d["discrete_differ"] == 0.25
    assert np.isnan(bitwise_digests.difference(a[:1], a)["max_abs"])  # another structure


def test_the_report_refreshes_its_tables_and_keeps_its_measured_part(tmp_path, monkeypatch):
    """``report.py --tables-only``: the part above the tables stays, each table is read
    again from its benchmark's file (a table that changed is the new one)."""
    (tmp_path / "env_throughput.md").write_text("# env_throughput\n\nold\n")
    (tmp_path / "REPORT.md").write_text(
        "# Benchmark report\n\nmeasured\n\n## env_throughput\n\nold\n"
    )
    (tmp_path / "env_throughput.md").write_text("# env_throughput\n\nnew\n")
    (tmp_path / "platoon_scale.md").write_text("# platoon_scale\n\nrows\n")
    monkeypatch.setattr(report, "RESULTS", tmp_path)
    report.refresh_tables()
    text = (tmp_path / "REPORT.md").read_text()
    assert text.startswith("# Benchmark report\n\nmeasured\n\n## env_throughput\n\nnew")
    assert "old" not in text and text.count("## env_throughput") == 1
    assert text.rstrip().endswith("## platoon_scale\n\nrows")


def test_the_compiler_options_benchmark_measures_the_tests_own_quick_build():
    """Its row "the tests' quick build" is the build tests/conftest.py compiles (flags
    written out there, since a benchmark must not load the tests' settings)."""
    flags, disable_most = compiler_options.OPTIONS["the tests' quick build"]
    assert sorted(flags.split()) == sorted(QUICK_XLA_FLAGS.split()) and not disable_most
