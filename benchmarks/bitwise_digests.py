"""Bitwise digests of short trained runs and evaluations, to show a change keeps results.

A sha256 over the bytes of every leaf (in tree order) of:
- the runner and the metric rows of ppo, safe_rl and safe_rl_si after 2 updates of 16
  platoons x 32 steps (seed 3), one chunk of :func:`jaxplatoon.ppo.make_chunk`;
- a 4-member safe_rl_si sweep (2 learning rates x 2 seeds, mapped), 2 updates;
- the evaluation of the trained safe_rl_si runner on the training scenario and every case
  (:func:`jaxplatoon.rollout.simulate` of :func:`jaxplatoon.ppo.trained_policy`), and one
  falsifier random search of its CAV barrier (64 episodes).

``--tag`` names the code measured; ``results/bitwise_digests.json`` keeps one digest set per
tag, and the run prints which digests differ from the first tag's. The leaves themselves
are kept in ``--arrays`` (not committed), so that where a digest differs the run also
prints, and records, how much: the largest absolute difference of any float leaf and the
largest relative one (to the leaf's largest magnitude).

Run: ``python benchmarks/bitwise_digests.py --tag before`` (then ``--tag after``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from _common import RESULTS, machine

from jaxplatoon import env, falsify
from jaxplatoon.evaluation import scenario_suite
from jaxplatoon.falsify.search import random_search
from jaxplatoon.ppo import TrainConfig, make_chunk, make_trainer, trained_policy
from jaxplatoon.ppo.policy import PolicyParts
from jaxplatoon.ppo.sweep import Sweep, make_sweep_trainer
from jaxplatoon.rollout import simulate

BASE = TrainConfig(num_envs=16, num_steps=32, total_timesteps=16 * 32 * 2, updates_per_chunk=2)


def leaves(tree) -> list[np.ndarray]:
    out = []
    for leaf in jax.tree.leaves(tree):
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        out.append(np.ascontiguousarray(np.asarray(leaf)))
    return out


KEPT: dict = {}  # name -> leaves, of this run


def digest(tree, name: str) -> str:
    KEPT[name] = leaves(tree)
    h = hashlib.sha256()
    for leaf in KEPT[name]:
        h.update(leaf.tobytes())
    return h.hexdigest()[:16]


def difference(a: list, b: list) -> dict:
    """How far two runs' leaves are apart: the largest absolute difference of any float
    leaf, the largest relative one (to the leaf's largest magnitude, over leaves of
    magnitude >= 1e-3) and the share of integer or boolean entries that differ."""
    if len(a) != len(b) or any(x.shape != y.shape for x, y in zip(a, b, strict=True)):
        return {"max_abs": float("nan"), "max_rel": float("nan"), "discrete_differ": float("nan")}
    abs_, rel, n_diff, n_all = 0.0, 0.0, 0, 0
    for x, y in zip(a, b, strict=True):
        if not x.size:
            continue
        if not np.issubdtype(x.dtype, np.floating):
            n_diff, n_all = n_diff + int(np.sum(x != y)), n_all + x.size
            continue
        finite = np.isfinite(x) & np.isfinite(y)
        d = np.where(finite, np.abs(x.astype(np.float64) - y), 0.0)
        d = np.where(finite | (x == y) | (np.isnan(x) & np.isnan(y)), d, np.inf)
        abs_, scale = max(abs_, float(np.max(d))), float(np.max(np.abs(np.where(finite, y, 0))))
        if scale >= 1e-3:
            rel = max(rel, float(np.max(d)) / scale)
    return {"max_abs": abs_, "max_rel": rel, "discrete_differ": n_diff / max(n_all, 1)}


def trained(cfg: TrainConfig, key):
    init, update = make_trainer(cfg)
    return jax.jit(make_chunk(update, 2))(init(key), jnp.int32(2))


def evaluation(runner, cfg: TrainConfig) -> dict:
    params = env.scenario_batch(env.make_params(cfg.platoon), list(scenario_suite().values()))
    keys = jax.random.split(jax.random.key(5), jax.tree.leaves(params)[0].shape[0])
    parts = PolicyParts(runner.agent, runner.si_state)

    def evaluate(parts, params, keys):
        return simulate(trained_policy(parts, cfg), params, keys, batched_params=True)

    out = {"evaluate": digest(jax.jit(evaluate)(parts, params, keys), "evaluate")}
    pol = partial(trained_policy, config=cfg)
    prob = falsify.problem(pol, env.make_params(cfg.platoon), cfg.platoon, args=parts)
    task = falsify.objectives(prob)["h_cav"]
    search = jax.jit(lambda parts, k: random_search(prob.member(parts), k, task, 64))
    found = search(parts, jax.random.key(6))
    out["falsify search"] = digest(found, "falsify search")
    return out


def digests(only=("ppo", "safe_rl", "safe_rl_si", "sweep")) -> dict:
    out = {}
    for controller in [c for c in ("ppo", "safe_rl", "safe_rl_si") if c in only]:
        cfg = BASE.replace(controller=controller)
        runner, rows = trained(cfg, jax.random.key(3))
        for what, tree in (("runner", runner), ("metrics", rows)):
            out[f"{controller}: {what}"] = digest(tree, f"{controller}: {what}")
        if controller == "safe_rl_si":
            out.update(evaluation(runner, cfg))
    if "sweep" not in only:
        return out
    sweep = Sweep(BASE.replace(controller="safe_rl_si"), grid=(("lr", (1e-4, 3e-4)),), seeds=(0, 1))
    init, update = make_sweep_trainer(sweep)
    runner, rows = jax.jit(make_chunk(update, 2))(init(), jnp.int32(2))
    for what, tree in (("runner", runner), ("metrics", rows)):
        out[f"sweep: {what}"] = digest(tree, f"sweep: {what}")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tag", default="now")
    ap.add_argument("--arrays", default="/tmp/jaxplatoon_digests", help="where leaves are kept")
    ap.add_argument("--only", nargs="*", help="some of ppo, safe_rl, safe_rl_si, sweep")
    args = ap.parse_args()
    path = RESULTS / "bitwise_digests.json"
    tags = json.loads(path.read_text())["tags"] if path.is_file() else {}
    tags[args.tag] = digests(*([args.only] if args.only else []))
    arrays = Path(args.arrays)
    arrays.mkdir(parents=True, exist_ok=True)
    with open(arrays / f"{args.tag}.pkl", "wb") as f:
        pickle.dump(KEPT, f)
    first = next(iter(tags))
    kept = arrays / f"{first}.pkl"
    theirs = pickle.loads(kept.read_bytes()) if kept.is_file() else {}
    diffs = json.loads(path.read_text()).get("differences", {}) if path.is_file() else {}
    for name, d in tags[args.tag].items():
        if tags[first].get(name) == d:
            print(f"{name:24s} {d}  bitwise equal to {first}")
        elif name in theirs:
            diff = difference(KEPT[name], theirs[name])
            diffs.setdefault(args.tag, {})[name] = diff
            print(
                f"{name:24s} {d}  differs from {first}: max abs {diff['max_abs']:.3g}, "
                f"max rel {diff['max_rel']:.3g}, discrete {diff['discrete_differ']:.2g}"
            )
        else:
            print(f"{name:24s} {d}  differs from {first} (its leaves are not kept here)")
    doc = {"machine": machine(), "tags": tags, "differences": diffs}
    path.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
