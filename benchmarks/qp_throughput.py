"""CBF-QP solves per second: the project's IPMs, the exact structured solution, and qpax.

Methods: ``ipm`` (the safety layer's structured arrowhead IPM, :mod:`jaxplatoon.qp.arrow`),
``ipm-dense`` (the generic dense IPM, ``qp.solve_qp``, at the same iteration cap: the
safety layer's solver before the structured one), ``exact`` (the closed form) and qpax
with its explicit (``qpax-e``) and implicit (``qpax-i``) backends.

For each batch size, dtype and method: QPs per second for the forward solve and for the
forward plus backward pass (gradient of sum(u) with respect to every QP input), the IPMs'
mean iteration count and converged fraction, the fused kernels per interior-point
iteration in the compiled HLO (the while loop's body, divided by the iterations per trip),
and the largest error of the executed action u = u_rl + w[0] against the float64 exact
oracle. Ratios are to the best qpax configuration measured in the same run at the same
batch and dtype.

Instances: :func:`jaxplatoon.testing.random_cbf_instances` (n = 5, 3 variables, 6
constraints; plausible and adversarial states, infeasible ones replaced by the filter's
surrogate).

Run: ``python benchmarks/qp_throughput.py`` (``make bench``); ``--quick`` for a short run;
``--block-lanes N`` sets ``arrow.BLOCK_LANES`` (e.g. 1000000: every batch in one loop, the
solver before its blocks) and writes ``qp_throughput_block<N>`` instead.
"""

from __future__ import annotations

import argparse
import re

import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, save, timeit

jax.config.update("jax_enable_x64", True)

from jaxplatoon import cbf, testing  # noqa: E402
from jaxplatoon.qp import arrow, solve_qp  # noqa: E402


def surrogate(t):
    return cbf.feasible_surrogate(t)[0]


def _u(method, **kw):
    """The executed action u(terms, u_rl) by ``method``."""
    if method == "exact":
        return lambda t, u: cbf.solve_exact(surrogate(t), u)
    if method == "ipm":
        return lambda t, u: u + arrow.solve(cbf.arrow_form(surrogate(t), u))[0][0]

    def dense(t, u):
        Q, q, G, h = cbf.qp_matrices(surrogate(t), u)
        if method == "ipm-dense":
            return u + solve_qp(Q, q, G, h, max_iter=arrow.default_max_iter(u.dtype))[0]
        return u + solve_qp(Q, q, G, h, method="qpax", backend=method[-1])[0]

    return dense


def forward_fn(method):
    return jax.jit(jax.vmap(_u(method)))


def backward_fn(method):
    return jax.jit(jax.vmap(jax.grad(_u(method), argnums=(0, 1))))


def ipm_status(method, t, u):
    def info(t, u):
        if method == "ipm":
            return arrow.solve(cbf.arrow_form(surrogate(t), u))[1]
        Q, q, G, h = cbf.qp_matrices(surrogate(t), u)
        return solve_qp(Q, q, G, h, max_iter=arrow.default_max_iter(u.dtype), return_info=True)[1]

    out = jax.jit(jax.vmap(info))(t, u)
    return float(out.iterations.mean()), float(out.converged.mean())


def fusions_per_iteration(fn, *args, iterations_per_trip: int) -> float:
    """Fused kernels in the body of the compiled program's largest innermost while loop
    (the IPM's; a batch run block by block nests it in the blocks' loop), per
    interior-point iteration."""
    text = fn.lower(*args).compile().as_text()
    bodies = re.findall(r"while\(.*?body=%?([\w.\-]+)", text)
    counts = []
    for body in bodies:
        start = re.search(rf"\n%?{re.escape(body)} ", text)
        if start:
            comp = text[start.start() : text.index("\n}", start.start())]
            if " while(" not in comp:
                counts.append(comp.count(" fusion("))
    return max(counts) / iterations_per_trip


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batches", default="1,256,4096,65536")
    ap.add_argument("--quick", action="store_true", help="batches 1,4096 only")
    ap.add_argument("--block-lanes", type=int, help="arrow.BLOCK_LANES for this run")
    args = ap.parse_args()
    if args.block_lanes is not None:
        arrow.BLOCK_LANES = args.block_lanes
    batches = [1, 4096] if args.quick else [int(b) for b in args.batches.split(",")]
    methods = ["ipm", "ipm-dense", "exact", "qpax-e", "qpax-i"]
    meta = machine()
    rows = []
    for dtype in (jnp.float32, jnp.float64):
        dname = jnp.dtype(dtype).name
        for B in batches:
            t64, u64, _ = testing.random_cbf_instances(jax.random.key(B), B, dtype=jnp.float64)
            t = jax.tree.map(lambda a, d=dtype: a.astype(d), t64)
            u = u64.astype(dtype)
            # oracle on exactly the rounded data
            t_r = jax.tree.map(lambda a: a.astype(jnp.float64), t)
            oracle = np.asarray(forward_fn("exact")(t_r, u.astype(jnp.float64)))
            block = []
            for method in methods:
                fwd, bwd = forward_fn(method), backward_fn(method)
                fargs = (t, u)
                c_f, t_f = timeit(fwd, *fargs, repeats=5, min_time=0.2)
                c_b, t_b = timeit(bwd, *fargs, repeats=5, min_time=0.2)
                x = np.asarray(fwd(*fargs), np.float64)
                grads = jax.tree.leaves(bwd(*fargs))
                row = {
                    "dtype": dname,
                    "batch": B,
                    "method": method,
                    "fwd_qp_per_s": B / t_f,
                    "fwd_bwd_qp_per_s": B / t_b,
                    "max_err_u": float(np.nanmax(np.abs(x - oracle))),
                    "nan_fraction": float(np.mean(~np.isfinite(x))),
                    "grad_nan": int(sum(int((~np.isfinite(np.asarray(g))).sum()) for g in grads)),
                    "compile_s": c_f + c_b,
                }
                if method.startswith("ipm"):
                    row["iterations"], row["converged"] = ipm_status(method, t, u)
                    # the structured loop runs one iteration per trip, the dense one two
                    per_trip = 1 if method == "ipm" else 2
                    row["fusions_per_iteration"] = fusions_per_iteration(
                        fwd, *fargs, iterations_per_trip=per_trip
                    )
                block.append(row)
                print(
                    f"{dname} B={B} {method}: {row['fwd_qp_per_s']:.3g} QP/s fwd, "
                    f"{row['fwd_bwd_qp_per_s']:.3g} fwd+bwd, err {row['max_err_u']:.2e}"
                )
            best_f = max(r["fwd_qp_per_s"] for r in block if r["method"].startswith("qpax"))
            best_b = max(r["fwd_bwd_qp_per_s"] for r in block if r["method"].startswith("qpax"))
            for r in block:
                r["fwd_ratio_to_best_qpax"] = r["fwd_qp_per_s"] / best_f
                r["fwd_bwd_ratio_to_best_qpax"] = r["fwd_bwd_qp_per_s"] / best_b
            rows += block
    save(
        "qp_throughput" if args.block_lanes is None else f"qp_throughput_block{args.block_lanes}",
        meta,
        rows,
        [
            "dtype",
            "batch",
            "method",
            "fwd_qp_per_s",
            "fwd_ratio_to_best_qpax",
            "fwd_bwd_qp_per_s",
            "fwd_bwd_ratio_to_best_qpax",
            "iterations",
            "converged",
            "fusions_per_iteration",
            "max_err_u",
            "grad_nan",
            "compile_s",
        ],
        notes=(
            "CBF-QPs with n = 5 (3 variables, 6 constraints). ipm: the structured arrowhead "
            "IPM (the safety layer's default); ipm-dense: the generic dense IPM at the same "
            "iteration cap. max_err_u: |u - u*| against the float64 exact solution of the "
            "same (rounded) data. fusions_per_iteration: fused kernels in the IPM loop's "
            "compiled body per iteration (the structured body also holds its early-finish "
            "check). qpax-e / qpax-i: qpax 0.1.4 explicit / implicit backend. Ratios to the "
            "best qpax configuration at the same batch and dtype, measured in this run."
        ),
    )


if __name__ == "__main__":
    main()
