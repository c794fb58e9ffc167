"""Where one training update spends its time: each piece compiled and timed on its own.

The pieces of ``ppo.train.update`` for safe_rl_si (paper preset: 4 platoons, 512 rollout
steps, 10 epochs of 32 minibatches of 64; ``--preset fast``: 64 platoons, 128 steps): the
rollout (both QP passes, the environment, the SI Adam step
every environment step), the rollout without the SI step, the SI step alone (one Adam step
per rollout step on batch 256 for each identified vehicle), the minibatch epochs (the QP forward and
backward through the loss) and the whole update; the QP pieces again with the exact
closed form instead of the IPM, so the IPM's share is their difference. With several host
devices (it asks for one per core), the SI step and the whole update again with the SI
models split over them, as ``train`` runs them (bitwise the same result). Each row: compile
seconds and the best of three runs.

Run: ``python benchmarks/update_profile.py [--qp ipm] [--preset paper|fast]``; the paper
preset's table is ``update_profile``, another preset's ``update_profile_<preset>``.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import jaxplatoon

jaxplatoon.use_host_devices()  # one per core, before JAX computes anything

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from _common import machine, save  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec  # noqa: E402

from jaxplatoon import safety, si  # noqa: E402
from jaxplatoon.ppo import PRESETS  # noqa: E402
from jaxplatoon.ppo import train as T  # noqa: E402
from jaxplatoon.ppo.sharding import model_mesh, model_sharding, place  # noqa: E402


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


def si_steps(c, r):
    """``num_steps`` SI steps of every identified vehicle on one batch of transitions."""
    st = r.env_state
    x, y = jax.vmap(lambda s, v: si.transitions(s, v, v + 0.01, r.env_params))(st.s, st.v)
    mask = jnp.ones((c.config.num_envs,), bool)

    def body(state, k):
        return c.estimator.observe(k, T._placed_models(c, state), x, y, mask)

    return jax.lax.scan(body, r.si_state, step_keys(c.config))


def pieces(cfg, runner, data, mesh=None) -> list:
    """``(name, fn, args)`` of each timed piece of one update of ``cfg``, from its runner
    and :func:`flat_data` of a rollout (arrays, or ``jax.eval_shape`` structures to
    trace); with a :func:`~jaxplatoon.ppo.sharding.model_mesh`, the SI step and the update
    again with the SI models split over it."""
    c = T.components(cfg)
    c_exact = c._replace(safe_action=safety.make_safe_action("exact"))
    no_si = c.estimator._replace(observe=lambda key, state, x, y, mask: (state, None))
    c_no_si = c._replace(estimator=no_si)
    T_ = cfg.num_steps

    def epochs(c):
        return lambda r, d: T.sgd_epochs(
            c, c.hyper, r.agent, r.opt_state, d, r.env_params, jax.random.key(2)
        )

    n_mb = cfg.update_epochs * cfg.num_minibatches
    out = [
        (f"rollout, {T_} steps", rollout(c), (runner,)),
        ("rollout without the SI step", rollout(c_no_si), (runner,)),
        ("rollout with the exact QP", rollout(c_exact), (runner,)),
        (f"SI step alone, {T_} Adam steps", partial(si_steps, c), (runner,)),
        (f"minibatch epochs, {n_mb} steps", epochs(c), (runner, data)),
        ("minibatch epochs with the exact QP", epochs(c_exact), (runner, data)),
        ("whole update", partial(T.update, c), (runner,)),
    ]
    if mesh is not None:
        split = T.components(cfg, model_sharding(cfg, mesh))
        on_all = place(runner, NamedSharding(mesh, PartitionSpec()))
        n = mesh.devices.size
        out += [
            (f"SI step alone, models split over {n} devices", partial(si_steps, split), (on_all,)),
            (
                f"whole update, SI models split over {n} devices",
                partial(T.update, split),
                (on_all,),
            ),
        ]
    return out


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
    mesh = model_mesh() if jax.device_count() > 1 else None
    for name, fn, fn_args in pieces(cfg, runner, flat_data(traj), mesh):
        compile_s, run_s = timed(fn, *fn_args)
        rows.append({"piece": name, "compile_s": compile_s, "run_ms": 1e3 * run_s})
        print(rows[-1], flush=True)
    whole = next(r["run_ms"] for r in rows if r["piece"] == "whole update")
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
