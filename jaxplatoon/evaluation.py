"""Evaluation of controllers: the training scenario and the paper's test scenarios S1 and S2
(spec section 7), as metrics and markdown tables.

Needs nothing from PPO: any controller :func:`jaxplatoon.simulate` accepts (a built-in
name, a policy, a trained policy from :func:`jaxplatoon.ppo.trained_policy`) is evaluated
the same way.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxplatoon import collisions, env
from jaxplatoon.config import PlatoonConfig, require_one_cav
from jaxplatoon.io import markdown_table
from jaxplatoon.rollout import compiled_simulation, simulate
from jaxplatoon.safety import row_names
from jaxplatoon.scenarios import Disturbance, case_studies, describe


def scenario_suite() -> dict[str, Disturbance]:
    """The paper's case studies (:func:`jaxplatoon.scenarios.case_studies`) by title: S1
    (HDV 1 or the head brakes at -4 m/s^2 for 2.5 s, then holds 2.5 s) and S2 (HDV 3 or 4
    surges at +1 m/s^2 for 4 s, then holds 4 s)."""
    return {describe(d): d for d in case_studies().values()}


class WithParts(NamedTuple):
    """A controller whose arrays are arguments of its compiled evaluation, not constants in
    it: ``make(parts)`` is the policy (e.g. ``partial(trained_policy, config=cfg)`` and a
    run's :class:`~jaxplatoon.ppo.PolicyParts`). Every run of one configuration is then
    evaluated by one program, compiled once (and ahead, :func:`compile_ahead`); a policy
    that closes over its weights compiles a program of its own for each run."""

    make: Callable
    parts: object


@functools.lru_cache(maxsize=32)
def _with_parts(make):
    """The jitted batched rollout's metrics of ``make(parts)``, one per ``make``."""

    def run(parts, params, keys):
        return simulate(make(parts), params, keys, batched_params=True)[1]

    return jax.jit(run)


def _inputs(platoon: PlatoonConfig, key, num_platoons: int, scenarios):
    """The batch :func:`evaluate_controllers` simulates: ``(params, keys, B, scenarios)``,
    ``num_platoons`` platoons of the training scenario then one per scenario."""
    require_one_cav(platoon, "evaluate_controllers")
    scenarios = scenario_suite() if scenarios is None else scenarios
    base = env.make_params(platoon.replace(heterogeneous=False))
    dists = list(scenarios.values())
    B, S = num_platoons, len(dists)
    params = jax.tree.map(
        lambda b, s: jnp.concatenate([jnp.broadcast_to(b, (B, *jnp.shape(b))), s]),
        base,
        env.scenario_batch(base, dists),
    )
    keys = jnp.concatenate([jax.random.split(key, B), jax.random.split(key, S)])
    return params, keys, B, scenarios


def _program(controller, params):
    """``(jitted program, its leading arguments)`` that simulate ``controller`` on the
    batch: ``program(*leading, params, keys)`` for a :class:`WithParts`, else
    ``program(keys, params)`` (:func:`jaxplatoon.simulate`'s own)."""
    if isinstance(controller, WithParts):
        return _with_parts(controller.make), (controller.parts,)
    return compiled_simulation(controller, int(params.episode_steps), True), ()


def _simulated(controller, params, keys) -> dict:
    program, leading = _program(controller, params)
    if leading:
        return program(*leading, params, keys)
    return program(keys, params)[1]


def compile_ahead(controllers: dict, platoon: PlatoonConfig, key, num_platoons=64, scenarios=None):
    """Compile the programs :func:`evaluate_controllers` will run for ``controllers`` with
    these arguments, without running them (a :class:`WithParts`'s parts may be abstract:
    ``jax.ShapeDtypeStruct`` leaves): the later evaluation finds them compiled."""
    params, keys, _, _ = _inputs(platoon, key, num_platoons, scenarios)
    for controller in controllers.values():
        program, leading = _program(controller, params)
        args = (*leading, params, keys) if leading else (keys, params)
        program.lower(*args).compile()


def evaluate_controllers(
    controllers: dict, platoon: PlatoonConfig, key, num_platoons=64, scenarios=None
):
    """Metrics of each controller on the training scenario and on each scenario of
    ``scenarios`` (default :func:`scenario_suite`): per controller one vmapped call (one
    compilation), ``num_platoons`` platoons of the training scenario then one platoon per
    scenario, each with the key it would get simulated on its own. A controller is what
    :func:`jaxplatoon.simulate` takes, or a :class:`WithParts`."""
    params, keys, B, scenarios = _inputs(platoon, key, num_platoons, scenarios)
    out = {}
    for name, pol in controllers.items():
        both = _simulated(pol, params, keys)
        res = {}
        m = jax.tree.map(lambda x: x[:B], both)
        res["training scenario"] = {
            "mean_return": float(m["return"].mean()),
            "collision_rate": float(m["collision"].mean()),
            **{f"{k}_rate": float(m[f"collision_{k}"].mean()) for k in collisions.KINDS},
            "mean_headway": float(m["mean_headway"].mean()),
            "string_stability": float(m["string_stability"].mean()),
        }
        if "mean_abs_u_safe" in m:  # how far the safety layer moved the controller
            res["training scenario"]["mean_abs_u_safe"] = float(m["mean_abs_u_safe"].mean())
        if "active" in m:  # the share of steps each QP row binds
            names = row_names(platoon.n, platoon.cav)
            share = m["active"].mean(axis=0)
            res["training scenario"]["active"] = {
                n: round(float(share[i]), 4) for i, n in enumerate(names)
            }
        m = jax.tree.map(lambda x: x[B:], both)
        for i, sname in enumerate(scenarios):
            res[sname] = {
                "collision": bool(m["collision"][i]),
                "collided": collisions.describe(m["collision_by"][i], platoon.cav),
                **{k: bool(m[f"collision_{k}"][i]) for k in collisions.KINDS},
                "min_spacing": [round(float(x), 3) for x in m["min_spacing"][i]],
                "min_h_cav": float(m["min_h_cav"][i]),
                "return": float(m["return"][i]),
                "infeasible": int(m["infeasible"][i]) if "infeasible" in m else 0,
            }
        out[name] = res
    return out


def eval_markdown(ev: dict) -> str:
    """The evaluation as markdown: one table for the training scenario, one per scenario."""

    def active(r):
        a = r.get("active")
        return ", ".join(f"{k} {100 * v:.1f}" for k, v in a.items()) if a else "-"

    train_rows = [
        [
            name,
            f"{r['mean_return']:.1f}",
            f"{r['collision_rate']:.3f}",
            " / ".join(f"{r[f'{k}_rate']:.3f}" for k in collisions.KINDS)
            if "other_rate" in r
            else "-",
            f"{r['mean_headway']:.2f}",
            f"{r['string_stability']:.3f}",
            f"{r['mean_abs_u_safe']:.3f}" if "mean_abs_u_safe" in r else "-",
            active(r),
        ]
        for name, res in ev.items()
        for r in [res["training scenario"]]
    ]
    lines = [
        "# Evaluation",
        "",
        "## Training scenario (64 platoons, 400 steps, head random walk)",
        "",
        markdown_table(
            [
                "controller",
                "mean return",
                "collision rate",
                "CAV at fault / rear-ended / other",
                "mean CAV headway (s)",
                "string-stability ratio",
                "mean \\|u - mu\\| (m/s^2)",
                "rows active (% of steps)",
            ],
            train_rows,
        ),
    ]
    scen_names = [k for k in next(iter(ev.values())) if k != "training scenario"]
    for sname in scen_names:
        rows = [
            [
                name,
                r["collision"],
                r.get("collided") or "-",
                r["min_spacing"],
                f"{r['min_h_cav']:.3f}",
                r["infeasible"],
            ]
            for name, res in ev.items()
            for r in [res[sname]]
        ]
        lines += [
            "",
            f"## {sname}",
            "",
            markdown_table(
                [
                    "controller",
                    "collision",
                    "who ran into whom",
                    "min spacing (veh 1..n-1, m)",
                    "min h_c (m)",
                    "infeasible QPs",
                ],
                rows,
            ),
        ]
    return "\n".join(lines) + "\n"
