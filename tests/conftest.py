"""Test-session settings: a persistent XLA compilation cache shared by the test workers and
the subprocesses they start.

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
"""

import os
from pathlib import Path

_CACHE = Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax_compilation_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_NUM_CPU_DEVICES", "1")
# every program, however fast it compiles: the suite compiles about 4,000 programs, 94 % of
# them in under a second (about 250 s in all), many of them again in later tests
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
