"""Where one training update spends its time: each piece compiled and timed on its own.

The pieces of ``ppo.train.update`` for safe_rl_si (paper preset: 4 platoons, 512 rollout
steps, 10 epochs of 32 minibatches of 64; ``--preset fast``: 64 platoons, 128 steps): the
rollout (both QP passes, the environment, the SI Adam step
every environment step), the rollout without the SI step, the SI step alone (one Adam step
per rollout step on batch 256 for each identified vehicle), the minibatch epochs (the QP forward and
backward through the loss) and the whole update; the QP pieces again with the exact
closed form instead of the IPM, so the IPM's share is their difference. Each row: compile
seconds and the best of three runs.

Run: ``python benchmarks/update_profile.py [--qp ipm] [--preset paper|fast]``; the paper
preset's table is ``update_profile``, another preset's ``update_profile_<preset>``.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import jax
import jax.numpy as jnp
from _common import machine, save

from jaxplatoon import safety, si
from jaxplatoon.ppo import PRESETS
from jaxplatoon.ppo import train as T


def timed(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return compile_s, best


def step_keys(cfg):
    """The keys of the ``num_steps`` steps every timed piece scans over."""
    return jax.random.split(jax.random.key(1), cfg.num_steps)


def rollout(c):
    """The rollout scan of ``num_steps`` environment steps of every platoon."""
    keys = step_keys(c.config)
    return lambda r: jax.lax.scan(lambda r, k: T.env_step(c, r, k, r.env_params), r, keys)


def flat_data(traj):
    """The rollout flattened to (T*B, ...) with zero advantages and targets, as
    ``sgd_epochs`` takes it."""
    flat = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), traj)
    zeros = jnp.zeros(jax.tree.leaves(flat)[0].shape[:1])
    return flat, zeros, zeros


def pieces(cfg, runner, data) -> list:
    """``(name, fn, args)`` of each timed piece of one update of ``cfg``, from its runner
    and :func:`flat_data` of a rollout (arrays, or ``jax.eval_shape`` structures to
    trace)."""
    c = T.components(cfg)
    c_exact = c._replace(safe_action=safety.make_safe_action("exact"))
    no_si = c.estimator._replace(observe=lambda key, state, x, y, mask: (state, None))
    c_no_si = c._replace(estimator=no_si)
    keys = step_keys(cfg)

    def si_steps(r):
        st = r.env_state
        x, y = jax.vmap(lambda s, v: si.transitions(s, v, v + 0.01, r.env_params))(st.s, st.v)
        mask = jnp.ones((cfg.num_envs,), bool)

        def body(state, k):
            return c.estimator.observe(k, state, x, y, mask)

        return jax.lax.scan(body, r.si_state, keys)

    T_ = cfg.num_steps

    def epochs(c):
        return lambda r, d: T.sgd_epochs(
            c, c.hyper, r.agent, r.opt_state, d, r.env_params, jax.random.key(2)
        )

    n_mb = cfg.update_epochs * cfg.num_minibatches
    return [
        (f"rollout, {T_} steps", rollout(c), (runner,)),
        ("rollout without the SI step", rollout(c_no_si), (runner,)),
        ("rollout with the exact QP", rollout(c_exact), (runner,)),
        (f"SI step alone, {T_} Adam steps", si_steps, (runner,)),
        (f"minibatch epochs, {n_mb} steps", epochs(c), (runner, data)),
        ("minibatch epochs with the exact QP", epochs(c_exact), (runner, data)),
        ("whole update", partial(T.update, c), (runner,)),
    ]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--qp", default="ipm")
    ap.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    args = ap.parse_args()
    cfg = PRESETS[args.preset].replace(controller="safe_rl_si", qp_method=args.qp)
    c = T.components(cfg)
    runner = jax.jit(partial(T.init_runner, c))(jax.random.key(0))
    _, traj = jax.jit(rollout(c))(runner)
    T_, B = cfg.num_steps, cfg.num_envs
    rows = []
    for name, fn, fn_args in pieces(cfg, runner, flat_data(traj)):
        compile_s, run_s = timed(fn, *fn_args)
        rows.append({"piece": name, "compile_s": compile_s, "run_ms": 1e3 * run_s})
        print(rows[-1], flush=True)
    whole = rows[-1]["run_ms"]
    for r in rows:
        r["share_of_update"] = r["run_ms"] / whole
    mb = T_ * B // cfg.num_minibatches
    save(
        "update_profile" if args.preset == "paper" else f"update_profile_{args.preset}",
        machine(),
        rows,
        ["piece", "run_ms", "share_of_update", "compile_s"],
        notes=(
            f"safe_rl_si, {args.preset} preset, qp={args.qp}: one update = {T_} rollout "
            f"steps of {B} platoons, then {cfg.update_epochs} epochs x "
            f"{cfg.num_minibatches} minibatches of {mb}. Pieces overlap (the rollout "
            "holds the SI step); the IPM's share is a piece minus its exact-QP twin."
        ),
    )


if __name__ == "__main__":
    main()
