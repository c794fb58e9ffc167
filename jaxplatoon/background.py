"""Work started now and collected later, on a daemon thread: what a command compiles while
it is busy with something else.

XLA compiles a program on the calling thread and releases Python's lock while it does, so
a second program can compile beside the one in hand (:func:`start`: the trainer's initial
state beside its chunk of updates), or while a compiled program runs (:func:`after_release`:
a run's evaluation, once the trainer's loop has its chunk compiled): on this project's
2-core machines most programs keep one core busy, and the other waits.
A program compiled ahead with ``jax.jit(f).lower(...).compile()`` is the one a later call
``jax.jit``-ed ``f`` with arguments of the same shapes uses: JAX's caches hold it, so the
results are those of compiling it in the call (the same binary).
"""

from __future__ import annotations

import threading
from concurrent.futures import Future

_PENDING: list = []  # (future, fn, args, kwargs) waiting for release()
_LOCK = threading.Lock()


def start(fn, *args, **kwargs) -> Future:
    """``fn(*args, **kwargs)`` on a daemon thread (a command that ends, or fails, does not
    wait for it); its ``Future`` holds the result or the exception raised."""
    return _run(Future(), fn, args, kwargs)


def after_release(fn, *args, **kwargs) -> Future:
    """:func:`start` ``fn(*args, **kwargs)`` at the next :func:`release`: work for the
    time a run trains, not for the time it compiles its trainer (both keep a core
    busy). Whoever waits on the ``Future`` calls :func:`release` first."""
    future: Future = Future()
    with _LOCK:
        _PENDING.append((future, fn, args, kwargs))
    return future


def release() -> None:
    """Start the work :func:`after_release` holds (the trainer's loop, once its chunk is
    compiled; a no-op when none waits)."""
    with _LOCK:
        pending = list(_PENDING)
        _PENDING.clear()
    for future, fn, args, kwargs in pending:
        _run(future, fn, args, kwargs)


def _run(future: Future, fn, args, kwargs) -> Future:
    def run():
        if not future.set_running_or_notify_cancel():
            return
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 - handed to whoever collects the result
            future.set_exception(e)

    threading.Thread(target=run, name=getattr(fn, "__name__", "background"), daemon=True).start()
    return future
