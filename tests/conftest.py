"""Test-session settings: a persistent XLA compilation cache shared by the test workers and
the subprocesses they start.

Many tests compile the same trainer or filter graphs (each ``train_run`` call jits its own
chunk function, each subprocess compiles afresh); the cache compiles each distinct graph
once. Cached executables are the same binaries, so results are unchanged. The folder is
under ``.pytest_cache`` (ignored by git); delete it to start cold.
"""

import os
from pathlib import Path

_CACHE = Path(__file__).resolve().parent.parent / ".pytest_cache" / "jax_compilation_cache"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
