"""Test-session settings: a persistent XLA compilation cache shared by the test workers and
the subprocesses they start, and the build the tests compile with.

Many tests compile the same trainer or filter graphs (each ``train_run`` call jits its own
chunk function, each subprocess compiles afresh); the cache compiles each distinct graph
once. Cached executables are the same binaries, so results are unchanged. The folder is
under ``.pytest_cache`` (ignored by git); delete it to start cold.

Each test worker runs JAX on one CPU device (``JAX_NUM_CPU_DEVICES=1``, which the CLI's
:func:`jaxplatoon.use_host_devices` keeps as a count the user set): otherwise a test that
calls ``cli.main`` first would give its worker two devices, and every later test there
would compile and run the member-split programs of two devices instead of the ones the
other worker (and the cache) holds. The tests of two devices start subprocesses of their
own.

**The quick build.** The suite is compile-bound: XLA:CPU's optimisations take most of its
time, and at test sizes a program runs for milliseconds. So the test processes compile
every program with :data:`QUICK_BUILD` (XLA's fusion emitters off, backend optimisation
level 0, LLVM's expensive passes off): the same HLO, lowered with less optimisation. The
trainer's chunk compiles in half the time and runs 4-5x slower, and the suite ends in
half the time (the README's "Tests" note). Results differ from the optimised build in the
last bits, which the tests' tolerances do not see.

A test that asserts two different programs agree bit for bit (a property of the build
users run, not of the arithmetic) is marked ``optimised_build``: it compiles with the
optimised build, the compiled-function caches cleared on each change of build. A subprocess
a test starts compiles the optimised build (this file is not loaded there) unless the test
gives it :func:`quick_xla_flags`.
"""

import inspect
import os
from pathlib import Path

import pytest

_CACHE = Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax_compilation_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_NUM_CPU_DEVICES", "1")
# every program, however fast it compiles: the suite compiles about 4,000 programs, 94 % of
# them in under a second (about 250 s in all), many of them again in later tests
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# XLA debug options of every compile in a test process (per compile, so the persistent
# cache keys them apart from the optimised build's programs)
QUICK_BUILD = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
}
_BUILD = {"quick": True}
# the same options for a subprocess a test starts, where this file is not loaded
QUICK_XLA_FLAGS = " ".join(f"--{k}={str(v).lower()}" for k, v in QUICK_BUILD.items())


def quick_xla_flags() -> str:
    """``XLA_FLAGS`` for a subprocess that compiles the quick build: this process's own
    flags followed by :data:`QUICK_XLA_FLAGS`."""
    return f"{os.environ.get('XLA_FLAGS', '')} {QUICK_XLA_FLAGS}"


def _use_quick_build_when_asked():
    """Route every compile's options through :data:`QUICK_BUILD` while ``_BUILD`` says so.
    JAX builds each executable's options in ``jax._src.compiler.get_compile_options``, whose
    ``env_options_overrides`` are XLA debug options of that compile; a JAX whose function
    lacks them stops the session here rather than testing another build silently."""
    from jax._src import compiler

    original = compiler.get_compile_options
    if "env_options_overrides" not in inspect.signature(original).parameters:
        raise pytest.UsageError(
            "tests/conftest.py: jax._src.compiler.get_compile_options takes no "
            "env_options_overrides in this JAX; the quick build needs another hook"
        )

    def get_compile_options(*args, env_options_overrides=None, **kwargs):
        if _BUILD["quick"]:
            env_options_overrides = {**QUICK_BUILD, **(env_options_overrides or {})}
        return original(*args, env_options_overrides=env_options_overrides, **kwargs)

    compiler.get_compile_options = get_compile_options


def pytest_configure(config):
    config.addinivalue_line(
        "markers",
        "optimised_build: compile with XLA's default optimisations (the test asserts that "
        "two programs agree bit for bit)",
    )
    _use_quick_build_when_asked()


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Before the test's fixtures: the build it asks for, the caches cleared on a change
    (a function compiled in the other build is compiled again)."""
    quick = item.get_closest_marker("optimised_build") is None
    if quick != _BUILD["quick"]:
        import jax

        jax.clear_caches()
        _BUILD["quick"] = quick
