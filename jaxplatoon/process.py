"""Process infrastructure of the command line: host devices, the watchdog, the persistent
compilation cache and ``jax.distributed``.

**Host devices.** On a CPU, JAX makes one device that runs one program at a time; a
program's small operations (the SI step's matrix products) then keep one core busy. The CLI
calls :func:`use_host_devices` first, which gives JAX one CPU device per core, and the runs
of several members (sweeps, the reproduction's seeds, the ablation) split their members over
those devices. A library user makes the same call right after ``import jaxplatoon``::

    import jaxplatoon
    jaxplatoon.use_host_devices()  # before any JAX computation

A device count the user set (``JAX_NUM_CPU_DEVICES``, ``XLA_FLAGS`` with
``--xla_force_host_platform_device_count``) is left as it is.

Compiled programs are kept in JAX's persistent compilation cache, so a second run of the
same graphs (a resumed run, another seed or run directory, the evaluation at the end, a
second ``make reproduce``) loads them instead of compiling again. The folder is
``$JAX_COMPILATION_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxplatoon/xla`` (default
``~/.cache/jaxplatoon/xla``). A cached executable is the same binary XLA would build, so
results do not change.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _count_set_by_user() -> bool:
    import jax

    flags = os.environ.get("XLA_FLAGS", "")
    return (
        "xla_force_host_platform_device_count" in flags
        or bool(os.environ.get("JAX_NUM_CPU_DEVICES"))
        or jax.config.jax_num_cpu_devices != -1
    )


def use_host_devices(n: int | None = None) -> int | None:
    """Give JAX ``n`` CPU devices (default: one per core, :func:`cores`); returns the count
    set, or None where ``n`` is None and the user set one in the environment (kept).

    Must run before JAX computes anything (it sets ``jax_num_cpu_devices``, and starts no
    backend, so ``jax.distributed.initialize`` may follow); importing :mod:`jaxplatoon`
    computes nothing. Raises ``ValueError`` for ``n < 1`` and ``RuntimeError`` when JAX
    already runs with another count.
    """
    import jax
    from jax._src import xla_bridge

    if n is not None and n < 1:
        raise ValueError(f"host devices must be >= 1, got {n}")
    if n is None and _count_set_by_user():
        return None
    want = cores() if n is None else n
    if xla_bridge.backends_are_initialized():
        have = _cpu_device_count()
        if have != want:
            raise RuntimeError(
                f"JAX already runs with {have} CPU device(s); call use_host_devices({want}) "
                "before any JAX computation (right after import)"
            )
        return have
    jax.config.update("jax_num_cpu_devices", want)
    return want


def _cpu_device_count() -> int:
    import jax

    return len(jax.devices("cpu"))


class Watchdog:
    """Dump every thread's Python stack to stderr each ``seconds`` while a command runs.

    A Python daemon thread calls ``faulthandler.dump_traceback`` holding the GIL, so no
    other thread's frames change under it. ``faulthandler.dump_traceback_later`` reads them
    from a C thread without the GIL and can crash a busy process (it segfaulted here while
    XLA compiled). A stalled run waits in XLA with the GIL released, so this thread runs.
    """

    def __init__(self, seconds: float):
        import threading

        self._seconds, self._stop = seconds, threading.Event()
        self._thread = threading.Thread(target=self._run, name="jaxplatoon-watchdog", daemon=True)

    def _run(self):
        import faulthandler

        while not self._stop.wait(self._seconds):
            print(f"jaxplatoon watchdog: stacks after {self._seconds:g} s", file=sys.stderr)
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()  # never fire during shutdown
        self._thread.join()


def compile_cache_dir() -> Path | None:
    """Where the CLI keeps compiled programs: None where ``JAX_COMPILATION_CACHE_DIR`` is
    set (JAX then uses it as it is), else ``$XDG_CACHE_HOME/jaxplatoon/xla``."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxplatoon" / "xla"


def use_compile_cache() -> None:
    """Turn on JAX's persistent compilation cache in :func:`compile_cache_dir`."""
    import jax

    folder = compile_cache_dir()
    if folder is not None:
        jax.config.update("jax_compilation_cache_dir", str(folder))
    if not os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        # programs that compile in under a second are cheaper to compile than to look up
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def distributed(coordinator: str, num_processes: int, process_id: int) -> None:
    """``jax.distributed.initialize``; CPU devices talk through gloo. Raises ``ValueError``
    on an impossible process index."""
    if not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must be in [0, {num_processes}), got {process_id}")
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )
