"""How much memory a training program needs, known before it runs.

XLA's memory analysis of the compiled chunk (``Compiled.memory_analysis()``) gives the
bytes of its arguments (the runner state), outputs (the next runner state and the
metrics), temporaries (the rollout's trajectory, the minibatches, the SI replay samples,
the QP's work arrays) and generated code. Their sum, less the bytes the outputs alias,
is the program's peak: what must fit on the device.

:func:`check_fits` compares it with the memory left on the device (a GPU's
``memory_stats()``; on the CPU the host's available memory) and raises a ``ValueError``
with the estimate before anything is allocated. ``train_run`` and ``sweep_run`` call it
on the program they are about to run; the compiled program is then reused by the call
(JAX keeps it), so the check costs no second compilation.
"""

from __future__ import annotations

import os

import jax

GIB = 2**30


def program_bytes(compiled) -> dict:
    """XLA's memory analysis of a compiled program, in bytes: ``arguments``, ``outputs``,
    ``temporaries``, ``aliased``, ``code`` and their ``peak`` (arguments + outputs +
    temporaries + code - aliased)."""
    m = compiled.memory_analysis()
    out = {
        "arguments": int(m.argument_size_in_bytes),
        "outputs": int(m.output_size_in_bytes),
        "temporaries": int(m.temp_size_in_bytes),
        "aliased": int(m.alias_size_in_bytes),
        "code": int(m.generated_code_size_in_bytes),
    }
    out["peak"] = (
        out["arguments"] + out["outputs"] + out["temporaries"] + out["code"] - out["aliased"]
    )
    return out


def available_bytes(device=None) -> int | None:
    """Memory left on ``device`` (default: the first device): a GPU's ``bytes_limit`` less
    ``bytes_in_use``; on the CPU the host's ``MemAvailable`` (``/proc/meminfo``), else its
    physical memory. None where neither is known."""
    device = jax.devices()[0] if device is None else device
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_fits(
    compiled, what: str, *, available: int | None = None, device=None, copies: int = 1
) -> dict:
    """:func:`program_bytes` of ``compiled``; a ``ValueError`` naming ``what``, the estimate
    and the memory available when the peak exceeds it (``available`` defaults to
    :func:`available_bytes`). ``copies``: how many devices run the program out of the same
    memory (the CPU devices of one host share its memory); the estimate is per copy."""
    need = program_bytes(compiled)
    have = available_bytes(device) if available is None else available
    if have is not None and copies > 1:
        have //= copies
    need["available"] = have
    if have is not None and need["peak"] > have:
        raise ValueError(
            f"{what} needs an estimated {need['peak'] / GIB:.2f} GiB (XLA's memory analysis: "
            f"state {need['arguments'] / GIB:.2f} GiB in, {need['outputs'] / GIB:.2f} GiB out, "
            f"temporaries {need['temporaries'] / GIB:.2f} GiB), more than the "
            f"{have / GIB:.2f} GiB available; use fewer platoons (num_envs), shorter rollouts "
            "(num_steps) or a smaller SI replay buffer"
        )
    return need


def preflight(run_chunk, abstract, size: int, what: str, report=print, mesh=None) -> dict:
    """Compile ``run_chunk`` for ``abstract`` (the runner, sharded as it will be) and
    :func:`check_fits` it, before any of the state is allocated; reports the estimate.
    The compiled program is the one the first call then uses."""
    copies = 1
    if mesh is not None and mesh.devices.flat[0].platform == "cpu":  # one host's devices
        copies = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
    need = check_fits(run_chunk.lower(abstract, size).compile(), what, copies=copies)
    have = need["available"]
    report(
        f"memory: an estimated {need['peak'] / GIB:.2f} GiB per device"
        + ("" if have is None else f" of {have / GIB:.2f} GiB available")
    )
    return need
