"""Platoon-steps per second of the dynamics with a car-following CAV and head noise.

One jitted ``lax.scan`` of 400 steps over B vmapped platoons (head random walk drawn
inside the scan), against the same single platoon stepped from a Python loop (one
jitted step per call), measured in the same run.

Run: ``python benchmarks/env_throughput.py`` (``make bench``).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
from _common import machine, save, timeit

import jaxplatoon as jp
from jaxplatoon import controllers, env

T = 400
# Vehicle-major layout: spacings and speeds are stored (n, B) so that each vehicle's
# quantity is one contiguous (B,) vector.
AXES = env.EnvState(s=1, v=1, t=0)


def make_scan(params, B):
    def run(key):
        _, state = jax.vmap(env.reset, in_axes=(0, None), out_axes=(0, AXES))(
            jax.random.split(key, B), params
        )

        def one(a_head, st):
            u, _ = controllers.car_following(None, None, st, params)
            nxt, _ = env.transition(st, u, a_head, params)
            return nxt

        def body(st, k):
            a_head = params.head_noise_std * jax.random.normal(k, (B,))
            return jax.vmap(one, in_axes=(0, AXES), out_axes=AXES)(a_head, st), None

        state, _ = jax.lax.scan(body, state, jax.random.split(key, T))
        return jnp.sum(state.v)

    return jax.jit(run)


def python_loop(params):
    @jax.jit
    def one(key, st):
        u, _ = controllers.car_following(None, None, st, params)
        nxt, _ = env.transition(st, u, env.head_acceleration(key, params), params)
        return nxt

    def run(key):
        _, st = env.reset(key, params)
        for k in jax.random.split(key, T):
            st = one(k, st)
        return st.v

    return run


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batches", default="1,64,1024,4096,16384,65536")
    args = ap.parse_args()
    params = jp.make_params()
    meta = machine()
    key = jax.random.key(0)
    _, loop_s = timeit(python_loop(params), key, repeats=2)
    loop_rate = T / loop_s
    rows = [
        {
            "platoons": 1,
            "mode": "python loop (baseline)",
            "platoon_steps_per_s": loop_rate,
            "ratio_to_loop": 1.0,
        }
    ]
    for B in [int(b) for b in args.batches.split(",")]:
        first, best = timeit(make_scan(params, B), key)
        rate = B * T / best
        rows.append(
            {
                "platoons": B,
                "mode": "jit scan, vmapped",
                "platoon_steps_per_s": rate,
                "ratio_to_loop": rate / loop_rate,
                "compile_s": first,
            }
        )
        print(f"B={B}: {rate / 1e6:.2f} M platoon-steps/s ({rate / loop_rate:.0f}x loop)")
    save(
        "env_throughput",
        meta,
        rows,
        ["platoons", "mode", "platoon_steps_per_s", "ratio_to_loop", "compile_s"],
        notes=f"{T}-step episodes, n=5, CAV by OVM, head random walk N(0, 2^2) drawn per step.",
    )


if __name__ == "__main__":
    main()
