"""CBF-QP solves per second: the project's IPM, the exact structured solution, and qpax.

For each batch size, dtype and method: QPs per second for the forward solve and for the
forward plus backward pass (gradient of sum(u) with respect to every QP input), the IPM's
mean iteration count and converged fraction, and the largest error of the executed
action u = u_rl + w[0] against the float64 exact oracle. Ratios are to the best qpax
configuration measured in the same run at the same batch and dtype.

Instances: :func:`jaxplatoon.testing.random_cbf_instances` (n = 5, 3 variables, 6
constraints; plausible and adversarial states, infeasible ones replaced by the filter's
surrogate).

Run: ``python benchmarks/qp_throughput.py`` (``make bench``); ``--quick`` for a short run.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from _common import machine, save, timeit

jax.config.update("jax_enable_x64", True)

from jaxplatoon import cbf, testing  # noqa: E402
from jaxplatoon.qp import solve_qp  # noqa: E402


def surrogate(t):
    return cbf.feasible_surrogate(t)[0]


def qp_inputs(t, u):
    return jax.vmap(lambda t, u: cbf.qp_matrices(surrogate(t), u))(t, u)


def forward_fn(method):
    if method == "exact":
        return jax.jit(jax.vmap(lambda t, u: cbf.solve_exact(surrogate(t), u)))
    kw = {} if method == "ipm" else {"backend": method[-1]}
    name = "ipm" if method == "ipm" else "qpax"

    def one(Q, q, G, h, u):
        return u + solve_qp(Q, q, G, h, method=name, **kw)[0]

    return jax.jit(jax.vmap(one))


def backward_fn(method):
    if method == "exact":
        f = lambda t, u: cbf.solve_exact(surrogate(t), u)  # noqa: E731
        return jax.jit(jax.vmap(jax.grad(f, argnums=(0, 1))))
    kw = {} if method == "ipm" else {"backend": method[-1]}
    name = "ipm" if method == "ipm" else "qpax"

    def one(Q, q, G, h, u):
        return u + solve_qp(Q, q, G, h, method=name, **kw)[0]

    return jax.jit(jax.vmap(jax.grad(one, argnums=(0, 1, 2, 3, 4))))


def ipm_status(Q, q, G, h):
    f = jax.jit(jax.vmap(lambda *a: solve_qp(*a, return_info=True)[1]))
    info = f(Q, q, G, h)
    return float(info.iterations.mean()), float(info.converged.mean())


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batches", default="1,256,4096,65536")
    ap.add_argument("--quick", action="store_true", help="batches 1,4096 only")
    args = ap.parse_args()
    batches = [1, 4096] if args.quick else [int(b) for b in args.batches.split(",")]
    methods = ["ipm", "exact", "qpax-e", "qpax-i"]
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
            Q, q, G, h = qp_inputs(t, u)
            block = []
            for method in methods:
                fwd, bwd = forward_fn(method), backward_fn(method)
                fargs = (t, u) if method == "exact" else (Q, q, G, h, u)
                c_f, t_f = timeit(fwd, *fargs, repeats=2, min_time=0.1)
                c_b, t_b = timeit(bwd, *fargs, repeats=2, min_time=0.1)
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
                if method == "ipm":
                    row["iterations"], row["converged"] = ipm_status(Q, q, G, h)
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
        "qp_throughput",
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
            "max_err_u",
            "grad_nan",
            "compile_s",
        ],
        notes=(
            "CBF-QPs with n = 5 (3 variables, 6 constraints). max_err_u: |u - u*| against the "
            "float64 exact solution of the same (rounded) data. qpax-e / qpax-i: qpax 0.1.4 "
            "explicit / implicit backend. Ratios to the best qpax configuration at the same "
            "batch and dtype, measured in this run."
        ),
    )


if __name__ == "__main__":
    main()
