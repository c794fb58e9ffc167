"""Where XLA compile time goes: the programs a user's commands compile, and their parts.

Every program is traced, lowered and compiled cold: the persistent compilation cache is
off and JAX's in-memory caches are cleared before each of ``--repeats`` rounds, and the
best round is kept. Per program: trace, lowering and XLA compile seconds, the StableHLO
text's size (kB) and the optimised HLO's instruction count.

- the trainers' programs, what ``train`` compiles: the chunk of ``updates_per_chunk``
  updates of ppo, safe_rl and safe_rl_si (``--preset``, default fast);
- the parts of safe_rl_si's update: the environment step, the safety layer's forward pass
  and its VJP, the SI step (``observe``), one rollout step (both layer passes, the SI step,
  actor and critic), the PPO loss and its gradient on one minibatch, GAE over the rollout,
  and the whole update;
- the evaluation program of ``evaluate`` (one controller over the training scenario and
  every case, :func:`jaxplatoon.rollout.simulate`) and one falsifier search program
  (random search of the CAV's barrier, :func:`jaxplatoon.falsify.search`), both for the
  untrained safe_rl_si policy of the preset.

``--tag`` names the code measured (e.g. ``before`` and ``after`` a change); rows of other
tags in ``results/compile_profile.json`` are kept, and the table puts each program's tags
side by side with the ratio to the first. ``--only`` remeasures only the programs whose
name contains its text, keeping the tag's other rows: a shared machine's speed drifts by
tens of percent within an hour, so a fair before/after alternates the two trees program
by program (``--only``, two checkouts on ``PYTHONPATH``) and merges their rows.

Run: ``python benchmarks/compile_profile.py [--tag after] [--preset fast] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from functools import partial

import jax
import jax.numpy as jnp
from _common import RESULTS, machine, save

from jaxplatoon import env, falsify, si
from jaxplatoon.evaluation import scenario_suite
from jaxplatoon.falsify.search import random_search
from jaxplatoon.ppo import PRESETS
from jaxplatoon.ppo import losses
from jaxplatoon.ppo import train as T
from jaxplatoon.ppo.policy import PolicyParts, trained_policy
from jaxplatoon.rollout import simulate

TRAINERS = ("ppo", "safe_rl", "safe_rl_si")


def cold(fn, args, repeats: int) -> dict:
    """Trace, lower and compile ``jax.jit(fn)(*args)`` ``repeats`` times from empty caches;
    the seconds of the round with the least compile time, and the program's sizes."""
    best = None
    for _ in range(repeats):
        jax.clear_caches()
        t0 = time.perf_counter()
        traced = jax.jit(fn).trace(*args)
        t1 = time.perf_counter()
        lowered = traced.lower()
        t2 = time.perf_counter()
        compiled = lowered.compile()
        t3 = time.perf_counter()
        row = {"trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2}
        if best is None or row["compile_s"] < best["compile_s"]:
            best = row
    hlo = compiled.as_text()
    best["total_s"] = best["trace_s"] + best["lower_s"] + best["compile_s"]
    best["stablehlo_kB"] = len(lowered.as_text()) / 1e3
    best["hlo_instructions"] = len(re.findall(r"^\s+\S+ = ", hlo, re.MULTILINE))
    return best


def trainer_programs(base):
    """``(program, fn, args)`` of each trainer's chunk (args abstract: shapes only)."""
    for controller in TRAINERS:
        cfg = base.replace(controller=controller)
        init, update = T.make_trainer(cfg)
        runner = jax.eval_shape(init, jax.random.key(0))
        size = cfg.updates_per_chunk
        name = f"{controller}: train chunk ({size} updates)"
        yield name, T.make_chunk(update, size), (runner, jnp.int32(size))


def _si_components(base):
    cfg = base.replace(controller="safe_rl_si")
    c = T.components(cfg)
    return cfg, c, jax.eval_shape(partial(T.init_runner, c), jax.random.key(0))


def update_parts(base):
    """``(program, fn, args)`` of each part of safe_rl_si's update (args abstract)."""
    cfg, c, runner = _si_components(base)
    B, ax, st, ep = cfg.num_envs, T._platoon_axis(c), runner.env_state, runner.env_params
    shape = jax.eval_shape

    def forward(theta, a, st, f_hat, ep):
        layer = T._layer(c, c.hyper)
        one = lambda a, s, f, p: layer(theta, a, s, f, p)[0]  # noqa: E731
        return jax.vmap(one, in_axes=(0, 0, 0, ax))(a, st, f_hat, ep)

    f_hat = jax.ShapeDtypeStruct((B, cfg.platoon.n), jnp.float32)
    u = jax.ShapeDtypeStruct((B,), jnp.float32)
    keys = shape(lambda: jax.random.split(jax.random.key(1), B))
    vjp = jax.grad(lambda theta, a, *rest: forward(theta, a, *rest).sum(), argnums=(0, 1))
    layer_args = (runner.agent["cbf"], u, st, f_hat, ep)
    x, y = shape(jax.vmap(lambda s, v, p: si.transitions(s, v, v, p), in_axes=(0, 0, ax)),
                 st.s, st.v, ep)  # fmt: skip
    mask = jax.ShapeDtypeStruct((B,), jnp.bool_)
    step_keys = shape(lambda: jax.random.split(jax.random.key(1), cfg.num_steps))
    roll = lambda r, k: jax.lax.scan(lambda r, k: T.env_step(c, r, k), r, k)[1]  # noqa: E731
    traj = shape(roll, runner, step_keys)
    adv, targets = shape(partial(losses.gae, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda), traj)
    mb_size = B * cfg.num_steps // cfg.num_minibatches

    def minibatch(v):
        return jax.ShapeDtypeStruct((mb_size, *v.shape[2:]), v.dtype)

    mb = jax.tree.map(minibatch, (traj, adv, targets))
    ep_mb = ep if ax is None else jax.tree.map(lambda v: minibatch(v[None]), ep)
    loss_grad = jax.value_and_grad(partial(T.loss_fn, c, c.hyper), has_aux=True)
    yield "environment step", jax.vmap(env.step, in_axes=(0, 0, 0, ax)), (keys, st, u, ep)
    yield "safety layer forward", forward, layer_args
    yield "safety layer VJP", vjp, layer_args
    yield "SI observe", c.estimator.observe, (runner.key, runner.si_state, x, y, mask)
    yield "rollout step", lambda r, k: T.env_step(c, r, k, r.env_params), (runner, runner.key)
    yield "PPO loss and its gradient", loss_grad, (runner.agent, *mb, ep_mb)
    yield "GAE", partial(losses.gae, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda), (traj,)
    yield "whole update", partial(T.update, c), (runner,)


def evaluation_programs(base):
    """``(program, fn, args)`` of the evaluation and the falsifier's search, for the
    policy of a safe_rl_si runner (its agent and SI state are the programs' arguments)."""
    cfg, c, runner = _si_components(base)
    parts = PolicyParts(runner.agent, runner.si_state)
    params = env.scenario_batch(env.make_params(cfg.platoon), list(scenario_suite().values()))
    S = jax.tree.leaves(params)[0].shape[0]
    keys = jax.eval_shape(lambda: jax.random.split(jax.random.key(3), S))

    def evaluate(parts, params, keys):
        policy = trained_policy(parts, cfg)
        return simulate(policy, params, keys, batched_params=True)[1]

    yield "evaluate: the cases of one controller", evaluate, (parts, params, keys)
    pol = partial(trained_policy, config=cfg)
    prob = falsify.problem(pol, env.make_params(cfg.platoon), cfg.platoon, args=parts)
    tasks = jax.tree.map(lambda v: v[None], falsify.objectives(prob)["h_cav"])

    def search(parts, keys, tasks):
        return jax.vmap(lambda k, t: random_search(prob.member(parts), k, t, 256))(keys, tasks)

    one_key = jax.eval_shape(lambda: jax.random.split(jax.random.key(4), 1))
    yield "falsify: random search, 256 episodes", search, (parts, one_key, tasks)


PROGRAMS = (trainer_programs, update_parts, evaluation_programs)


def table_rows(rows: list[dict]) -> list[dict]:
    """One row per program: each tag's trace + lower and compile seconds and HLO
    instruction count, and the first tag's total seconds over the last's."""
    tags = list(dict.fromkeys(r["tag"] for r in rows))
    out = []
    for program in dict.fromkeys(r["program"] for r in rows):
        by = {r["tag"]: r for r in rows if r["program"] == program}
        row = {"program": program}
        for t in tags:
            r = by.get(t)
            row[f"{t} trace+lower s"] = None if r is None else r["trace_s"] + r["lower_s"]
            row[f"{t} compile s"] = None if r is None else r["compile_s"]
        first, last = by.get(tags[0]), by.get(tags[-1])
        if len(tags) > 1 and first and last:
            row[f"{tags[0]} / {tags[-1]} total"] = first["total_s"] / last["total_s"]
        for t in tags:
            r = by.get(t)
            row[f"{t} HLO instructions"] = None if r is None else r["hlo_instructions"]
        out.append(row)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tag", default="now", help="the name of the code measured")
    ap.add_argument("--preset", default="fast", choices=sorted(PRESETS))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", default="", help="measure only programs containing this text")
    args = ap.parse_args()
    # cold: every compile is real. Here, not at import: the test suite imports this module,
    # and a switch at import would turn the cache off for the whole test worker
    jax.config.update("jax_enable_compilation_cache", False)
    path = RESULTS / "compile_profile.json"
    old = json.loads(path.read_text())["rows"] if path.is_file() else []
    # with --only, the tag's other programs keep their rows (a tag can be measured program by
    # program, alternating with another tag's code, so both see the machine alike)
    rows = [r for r in old if r["tag"] != args.tag or args.only not in r["program"]]
    for programs in PROGRAMS:
        for name, fn, fn_args in programs(PRESETS[args.preset]):
            if args.only not in name:
                continue
            row = {"tag": args.tag, "preset": args.preset, "program": name}
            row.update(cold(fn, fn_args, args.repeats))
            rows.append(row)
            print({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()})
    table = table_rows(rows)
    save(
        "compile_profile",
        machine(),
        table,
        list(table[0]),
        notes=(
            f"Cold compiles (no persistent cache, in-memory caches cleared), best of "
            f"{args.repeats}, {args.preset} preset; tags: "
            + ", ".join(dict.fromkeys(r["tag"] for r in rows))
            + ". Trace+lower and XLA compile seconds, and optimised HLO instructions, per tag."
        ),
    )
    (RESULTS / "compile_profile.json").write_text(
        json.dumps({"machine": machine(), "rows": rows}, indent=1)
    )


if __name__ == "__main__":
    main()
