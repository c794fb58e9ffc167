"""Evaluating controllers of a platoon with several CAVs: collisions by responsibility,
every CAV's barrier and return, string stability head to tail, on the training scenario
and on case studies where any vehicle brakes ahead of a CAV or surges behind one.

A multi-CAV policy is ``policy(key, obs, state, params) -> (u (k,), extras)``, as a
one-CAV policy (:mod:`jaxplatoon.controllers`) with one command per CAV;
:func:`jaxplatoon.controllers.car_following` drives every CAV as a human driver (the
all-human platoon) and :func:`trained_policy` is a trained multi-agent run.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import barriers, env, scenarios, subplatoons
from jaxplatoon.collisions import KINDS, first_collision
from jaxplatoon.controllers import car_following
from jaxplatoon.multi import layer
from jaxplatoon.ppo.networks import Actor
from jaxplatoon.rollout import H_TOL, LAYER_ACTS, Trajectory, rollout


def trained_policy(runner, config):
    """The trained CAVs: the shared actor's mean for every CAV through its own layer,
    passed through the layer again (as the one-CAV :func:`jaxplatoon.ppo.trained_policy`),
    with the run's final identification state (platoon 0's for per-platoon models)."""
    act = identifying_policy(runner, config)
    si_state = runner.si_state
    if act.estimator.platoon_axis is not None and si_state is not None:
        si_state = jax.tree.map(lambda x: x[0], si_state)

    def policy(key, obs, state, params):
        return act(si_state, key, obs, state, params)

    return policy


def identifying_policy(runner, config):
    """:func:`trained_policy` with the identification state an argument (as the one-CAV
    :func:`jaxplatoon.ppo.identifying_policy`): ``policy(si_state, key, obs, state,
    params) -> (u (k,), extras)``, with ``policy.estimator``."""
    from jaxplatoon.multi.train import own_observations
    from jaxplatoon.ppo.train import components

    agent, c = jax.lax.stop_gradient(runner.agent), components(config)

    def policy(si_state, key, obs, state, params):
        del key, obs
        f_hat = c.estimator.predict(si_state, state, params)
        mu = Actor().apply(agent["actor"], own_observations(state.s, state.v, params),
                           params.a_min, params.a_max)  # fmt: skip
        _, _, u, info = layer.cav_mean_then_sample(
            c.safe_action, agent["cbf"], mu, lambda m, z: m, mu, state, f_hat, params
        )
        return u, {"u_safe": u - mu, "infeasible": info.infeasible}

    policy.estimator = c.estimator
    return policy


def kinds(by, cavs: tuple[int, ...]) -> dict:
    """Collisions by responsibility with several CAVs, each (...,) bool: a CAV ran into its
    leader (``cav_at_fault``), a CAV's first follower (an HDV) ran into it
    (``cav_rear_ended``), or any other gap closed (``other``)."""
    n = by.shape[-1]
    rear = [c + 1 for c in cavs if c + 1 < n and c + 1 not in cavs]
    other = [i for i in range(1, n) if i not in cavs and i not in rear]
    pick = lambda idx: jnp.any(by[..., np.asarray(idx, int)], axis=-1) if idx else False  # noqa: E731
    return {"cav_at_fault": pick(cavs), "cav_rear_ended": pick(rear), "other": pick(other)}


def metrics(traj: Trajectory, params) -> dict:
    """One rollout's metrics: ``collision`` and its kinds (:func:`kinds`), ``min_h_cav``
    and ``steps_h_negative`` (k,) every CAV's barrier minimum and its steps below
    ``-H_TOL``, ``return`` (k,), ``min_spacing`` (n - 1,), ``layer_acts`` (the share of
    steps the layer moves some CAV, where the policy reports ``u_safe``) and
    ``string_stability`` (the tail's speed-deviation energy over the largest of the
    vehicles ahead of the first CAV, as :func:`jaxplatoon.rollout.metrics`). One CAV
    (``params.cavs`` empty) is its own view, the platoon from its leader on."""
    cavs = params.cavs or (params.cav,)
    lay = subplatoons.layout(params.n, cavs)
    one = subplatoons.view_params(params, lay.size)
    s, v = traj.s[1:], traj.v[1:]
    s_v, v_v, _ = jax.vmap(lambda s, v: subplatoons.view(s, v, v, lay))(s, v)
    h = jax.vmap(jax.vmap(lambda s, v: barriers.barrier(one).h_cav(s, v, one)))(s_v, v_v)
    step, by = first_collision(traj.s)
    dev = jnp.sum((traj.v - params.v_star) ** 2, axis=0)
    out = {
        "collision": jnp.any(by),
        "collision_by": by,
        **{f"collision_{k}": x for k, x in kinds(by, cavs).items()},
        "min_h_cav": jnp.min(h, axis=0),
        "steps_h_negative": jnp.sum(h < -H_TOL, axis=0),
        "return": jnp.sum(traj.reward.reshape(traj.reward.shape[0], -1), axis=0),
        "min_spacing": jnp.min(traj.s[:, 1:], axis=0),
        "string_stability": dev[-1] / jnp.maximum(jnp.max(dev[: cavs[0]]), 1e-9),
    }
    if "u_safe" in traj.extras:  # the share of steps the layer moves some CAV
        moved = jnp.abs(traj.extras["u_safe"].reshape(traj.reward.shape[0], -1)) > LAYER_ACTS
        out["layer_acts"] = jnp.mean(jnp.any(moved, axis=-1))
    return out


def case_studies(platoon) -> dict:
    """Disturbances by title: the head brakes (-4 m/s^2, 2.5 s then 2.5 s held), the HDV
    ahead of each CAV brakes, each CAV's first follower surges (+1 m/s^2, 4 s + 4 s)."""
    cavs, n = platoon.cav_positions, platoon.n
    out = {"head brakes": scenarios.brake_ahead(vehicle=0, decel=4.0)}
    for c in cavs:
        if c - 1 >= 1 and c - 1 not in cavs:
            out[f"HDV {c - 1} brakes ahead of CAV {c}"] = scenarios.brake_ahead(c - 1, 4.0)
    for c in cavs:
        if c + 1 < n and c + 1 not in cavs:
            out[f"HDV {c + 1} surges behind CAV {c}"] = scenarios.surge_behind(c + 1, 1.0)
    return out


def episodes(platoon, key, num_platoons: int = 64):
    """``(keys, params, case titles)``: ``num_platoons`` platoons of the training scenario,
    then one per case of :func:`case_studies`, on a leading axis."""
    base = env.make_params(platoon.replace(heterogeneous=False))
    cases = case_studies(platoon)
    B = num_platoons
    params = jax.tree.map(
        lambda b, s: jnp.concatenate([jnp.broadcast_to(b, (B, *jnp.shape(b))), s]),
        base,
        env.scenario_batch(base, list(cases.values())),
    )
    keys = jnp.concatenate([jax.random.split(key, B), jax.random.split(key, len(cases))])
    return keys, params, tuple(cases)


def run_episodes(policy, keys, params):
    """:func:`metrics` of ``policy`` on every episode of :func:`episodes` (vmapped)."""
    steps = int(params.episode_steps)
    return jax.vmap(lambda k, p: metrics(rollout(policy, k, p, steps), p))(keys, params)


def evaluate(controllers: dict, platoon, key, num_platoons: int = 64) -> dict:
    """Metrics of each multi-CAV policy of ``controllers`` on ``num_platoons`` platoons of
    the training scenario and on each of :func:`case_studies` (one vmapped call each)."""
    keys, params, cases = episodes(platoon, key, num_platoons)
    B, out = num_platoons, {}
    for name, policy in controllers.items():
        run = jax.jit(lambda k, p, pol=policy: run_episodes(pol, k, p))
        m = jax.tree.map(np.asarray, run(keys, params))
        train = jax.tree.map(lambda x: x[:B], m)
        res = {"training scenario": {
            "mean_return": float(train["return"].mean()),
            "collision_rate": float(train["collision"].mean()),
            **{f"{k}_rate": float(train[f"collision_{k}"].mean()) for k in KINDS},
            "min_h_cav": float(train["min_h_cav"].min()),
            "string_stability": float(np.mean(train["string_stability"])),
        }}  # fmt: skip
        for i, title in enumerate(cases):
            res[title] = {
                "collision": bool(m["collision"][B + i]),
                **{k: bool(m[f"collision_{k}"][B + i]) for k in KINDS},
                "min_h_cav": [round(float(x), 3) for x in m["min_h_cav"][B + i]],
                "return": float(m["return"][B + i].mean()),
                "string_stability": float(m["string_stability"][B + i]),
            }
        out[name] = res
    return out


def eval_markdown(ev: dict) -> str:
    """The evaluation as markdown: the training scenario, then one row per case study."""
    head = ("controller", "return per CAV", "collisions", "CAV at fault", "min h_c",
            "string stability")  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for name, res in ev.items():
        t = res["training scenario"]
        lines.append(
            f"| {name} | {t['mean_return']:.1f} | {t['collision_rate']:.0%} | "
            f"{t['cav_at_fault_rate']:.0%} | {t['min_h_cav']:.3f} | {t['string_stability']:.3f} |"
        )
    lines += ["", "| case | controller | collision | CAV at fault | min h_c per CAV |"]
    lines.append("|---|---|---|---|---|")
    for name, res in ev.items():
        for title, r in res.items():
            if title != "training scenario":
                h = ", ".join(f"{x:.3f}" for x in r["min_h_cav"])
                lines.append(f"| {title} | {name} | {r['collision']} | {r['cav_at_fault']} | {h} |")
    return "\n".join(lines) + "\n"


def evaluate_run(config, runner) -> tuple[dict, str]:
    """A trained multi-CAV run beside car-following CAVs (the all-human platoon):
    ``(evaluation, markdown)`` for :func:`jaxplatoon.runs.finish_run`."""
    ev = evaluate(
        {config.controller: trained_policy(runner, config), "car_following": car_following},
        config.platoon,
        jax.random.key(1234),
    )
    return ev, eval_markdown(ev)
