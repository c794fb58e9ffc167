"""Throughput against platoon length and CAV count: the environment, every CAV's safety
layer and safe_rl_si training, as ratios to the paper's platoon (5 vehicles, CAV 2)
measured in the same run.

Per platoon (n vehicles, the CAVs named; several CAVs are :mod:`jaxplatoon.multi`):
- environment: platoon steps per second of ``env.step`` (every CAV commanding 0), 1,024
  platoons scanned over 100 steps;
- layer: CAV-QPs per second of the safety layer (IPM, the robust barrier) at perturbed
  equilibrium states of 1,024 platoons, every CAV of a platoon in one vmapped solve;
- training: environment steps per second of safe_rl_si updates (16 platoons x 64 steps,
  2 epochs of 4 minibatches, IPM), after the compile, whose seconds are listed too.

Run: ``python benchmarks/platoon_scale.py``.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
from _common import machine, save, timeit

import jaxplatoon as jp
from jaxplatoon import env, safety
from jaxplatoon.multi import layer
from jaxplatoon.ppo import TrainConfig, make_trainer

PLATOONS = (
    (5, (2,)),
    (10, (2,)),
    (10, (2, 5, 8)),
    (20, (2,)),
    (20, (3, 9, 15)),
    (50, (2,)),
    (50, (2, 12, 22, 32, 42)),
    (50, tuple(range(2, 50, 5))),
)
B, T = 1024, 100


def _env_rate(p, k):
    def run(key):
        _, state = env.reset(key, p)
        u = jnp.zeros((k,)) if k > 1 else jnp.float32(0.0)

        def body(st, kk):
            return env.step(kk, st, u, p)[1], None

        return jax.lax.scan(body, state, jax.random.split(key, T))[0].s

    f = jax.jit(jax.vmap(run))
    _, best = timeit(f, jax.random.split(jax.random.key(0), B), repeats=2)
    return B * T / best


def _layer_rate(p, k):
    act = safety.make_safe_action("ipm")
    noise = jax.random.normal(jax.random.key(1), (2, B, p.n))
    eq = env.equilibrium(p)
    s, v = eq.s + 3.0 * noise[0], jnp.maximum(eq.v + 2.0 * noise[1], 0.0)
    if k > 1:
        theta = layer.initial_theta(p)

        def one(s, v):
            st = jp.EnvState(s=s, v=v, t=jnp.int32(0))
            return layer.cav_actions(act, theta, jnp.full((k,), 2.0), st, jnp.zeros(p.n), p)[0]
    else:
        theta = safety.initial_theta(p)

        def one(s, v):
            return act(theta, 2.0, jp.EnvState(s=s, v=v, t=jnp.int32(0)), jnp.zeros(p.n), p)[0]

    _, best = timeit(jax.jit(jax.vmap(one)), s, v, repeats=2)
    return B * k / best


def _train_rate(pc):
    cfg = TrainConfig(num_envs=16, num_steps=64, total_timesteps=16 * 64 * 4, update_epochs=2,
                      num_minibatches=4, platoon=pc)  # fmt: skip
    init, update = make_trainer(cfg)
    runner = init(jax.random.key(0))
    step = jax.jit(update)
    t0 = time.perf_counter()
    runner = jax.block_until_ready(step(runner))[0]
    compile_s = time.perf_counter() - t0
    _, best = timeit(lambda r: step(r)[0], runner, repeats=2, min_time=0.0)
    return cfg.batch_size / best, compile_s


def main() -> None:
    rows = []
    for n, cavs in PLATOONS:
        pc = jp.PlatoonConfig(n=n, cavs=cavs)
        p = env.make_params(pc)
        env_rate, layer_rate = _env_rate(p, len(cavs)), _layer_rate(p, len(cavs))
        train_rate, compile_s = _train_rate(pc)
        rows.append({"vehicles": n, "cavs": ",".join(map(str, cavs)), "env_steps_per_s":
                     env_rate, "cav_qps_per_s": layer_rate, "train_steps_per_s": train_rate,
                     "train_compile_s": compile_s})  # fmt: skip
        print(rows[-1], flush=True)
    base = rows[0]
    for r in rows:
        for key in ("env_steps_per_s", "cav_qps_per_s", "train_steps_per_s"):
            r[f"{key.split('_')[0]}_ratio"] = r[key] / base[key]
    columns = ["vehicles", "cavs", "env_steps_per_s", "env_ratio", "cav_qps_per_s", "cav_ratio",
               "train_steps_per_s", "train_ratio", "train_compile_s"]  # fmt: skip
    notes = (f"{B} platoons x {T} steps for the environment, {B} platoons for the layer "
             "(every CAV of each, IPM, robust barrier), safe_rl_si updates of 16 platoons x "
             "64 steps for training; ratios to the first row (the paper's platoon), measured "
             "in this run.")  # fmt: skip
    save("platoon_scale", machine(), rows, columns, notes)


if __name__ == "__main__":
    main()
