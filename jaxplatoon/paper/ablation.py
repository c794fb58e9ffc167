"""The coupling ablation of the reproduction: how PPO is coupled to the safety layer, and
with which reward, decides whether the safe actors lean on the layer.

:data:`VARIANTS` is the list of what is trained: a controller, a reward preset
(:data:`jaxplatoon.config.REWARD_PRESETS`), a coupling
(:data:`jaxplatoon.ppo.config.COUPLINGS`) and its penalty weight. Variants that share a
controller and a reward train as one sweep (:mod:`jaxplatoon.ppo.sweep`, members = the
variants' points x seeds, one compiled program), and PPO is trained with every reward that
a variant uses, on the same seeds, as the baseline of that reward.

Each variant is scored per seed (:func:`evaluate`): the return on the training scenario,
the layer's correction of the mean, mu_eq, per-row activity, the CBF gains, collisions in
the four case studies, and the S1 region gain and S2 safe-duration gain over the PPO seed
of the same reward, on a coarser grid than the reproduction's headline regions
(:data:`ABLATION_MAGNITUDES` x :data:`ABLATION_DURATIONS`). :func:`criteria` checks a
variant against the choice rule of the default (:data:`CRITERIA`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from jaxplatoon import analysis, env
from jaxplatoon.analysis import fmt_ci
from jaxplatoon.collisions import KINDS
from jaxplatoon.config import REWARD_PRESETS
from jaxplatoon.io import atomic_write_text, markdown_table
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.diagnostics import mean_at_equilibrium
from jaxplatoon.ppo.policy import PolicyParts, trained_policy
from jaxplatoon.ppo.sweep import Sweep, set_aside_stale, sweep_run
from jaxplatoon.rollout import metrics as episode_metrics
from jaxplatoon.rollout import rollout
from jaxplatoon.safety import gain_summary, row_names
from jaxplatoon.scenarios import case_studies


class Variant(NamedTuple):
    """One row of the ablation."""

    controller: str
    reward: str  # a REWARD_PRESETS key
    coupling: str
    weight: float | None = None  # correction_weight of a penalty coupling
    # variants of one controller and reward train as one sweep; a named group trains as a
    # sweep of its own (added later without retraining the others)
    group: str = ""

    @property
    def name(self) -> str:
        w = "" if self.weight is None else f" {self.weight:g}"
        return f"{self.controller} / {self.reward} reward / {self.coupling}{w}"

    @property
    def point(self) -> tuple:
        p = (("coupling", self.coupling),)
        return p if self.weight is None else (*p, ("correction_weight", float(self.weight)))


VARIANTS = (
    Variant("safe_rl_si", "paper", "consistent"),
    Variant("safe_rl_si", "paper", "authors"),
    Variant("safe_rl_si", "paper", "mean_penalty", 0.3),
    Variant("safe_rl_si", "paper", "mean_penalty", 1.0),
    Variant("safe_rl_si", "paper", "mean_penalty", 3.0),
    Variant("safe_rl_si", "paper", "reward_penalty", 0.3),
    Variant("safe_rl_si", "paper", "reward_penalty", 1.0),
    Variant("safe_rl_si", "paper", "reward_penalty", 3.0),
    Variant("safe_rl_si", "paper", "mean_penalty_actor", 0.1, "actor"),
    Variant("safe_rl_si", "paper", "mean_penalty_actor", 0.3, "actor"),
    Variant("safe_rl_si", "paper", "mean_penalty_actor", 1.0, "actor"),
    Variant("safe_rl_si", "paper", "mean_penalty_actor", 3.0, "actor"),
    Variant("safe_rl_si", "authors", "authors"),
    Variant("safe_rl_si", "authors", "reward_penalty", 1.0),
    Variant("safe_rl_si", "authors", "consistent", group="cross"),
    Variant("safe_rl_si", "authors", "mean_penalty", 1.0, "cross"),
    Variant("safe_rl", "paper", "consistent"),
    Variant("safe_rl", "paper", "authors"),
    Variant("safe_rl", "paper", "mean_penalty", 1.0),
    Variant("safe_rl", "paper", "reward_penalty", 1.0),
    Variant("safe_rl", "authors", "consistent"),
    Variant("safe_rl", "authors", "authors"),
    Variant("safe_rl", "authors", "mean_penalty", 1.0),
    Variant("safe_rl", "authors", "reward_penalty", 1.0),
)
SMOKE_VARIANTS = (
    Variant("safe_rl_si", "paper", "consistent"),
    Variant("safe_rl_si", "paper", "reward_penalty", 1.0),
)

ABLATION_MAGNITUDES = tuple(np.round(np.arange(13) * 0.5, 1))  # 0 to 6 m/s^2
ABLATION_DURATIONS = tuple(np.round(np.arange(17) * 0.5, 1))  # 0 to 8 s
REGIONS = analysis.REGIONS

# The rule the default is chosen by (issue "Safe RL that drives well"): S2 safe in both
# cases in >= 4 of 5 seeds, S1 safe, the S1 region >= +60 % and the S2 safe duration
# >= +0.8 s over PPO; a return within 15 % of PPO's with the same reward on the same
# seeds; a mean correction of the actor's mean <= 0.5 m/s^2.
CRITERIA = {
    "s2_safe_share": 0.8,
    "s1_region_gain_percent": 60.0,
    "s2_duration_gain_s": 0.8,
    "return_within": 0.15,
    "max_correction": 0.5,
}


def config_of(base: TrainConfig, controller: str, reward: str) -> TrainConfig:
    """``base`` for ``controller`` with the reward preset ``reward``."""
    platoon = base.platoon.replace(reward=REWARD_PRESETS[reward])
    return base.replace(controller=controller, platoon=platoon)


def groups(variants) -> dict:
    """``{(controller, reward, group): [variant, ...]}`` in order, PPO (consistent) added
    for every reward a variant uses: what trains as one sweep."""
    out: dict = {}
    for reward in dict.fromkeys(v.reward for v in variants):
        out[("ppo", reward, "")] = [Variant("ppo", reward, "consistent")]
    for v in variants:
        out.setdefault((v.controller, v.reward, v.group), []).append(v)
    return out


def _dir_name(key) -> str:
    controller, reward, group = key
    return f"{controller}_{reward}" + (f"_{group}" if group else "")


def train(base: TrainConfig, variants, seeds: int, out: Path, report=print, mesh_for=None):
    """Every group of :func:`groups` as one sweep in ``out/<controller>_<reward>[_<group>]/``
    (complete sweeps are reused, interrupted ones resumed); returns ``{(controller,
    reward, group): (sweep, runner, rows)}``. ``mesh_for(members)`` may give a member mesh."""
    # the base's own coupling is fixed, so that a later change of the default neither
    # changes these sweeps nor stops a complete one from being reused
    base = base.replace(coupling="consistent", correction_weight=1.0)
    trained = {}
    for (controller, reward, group), vs in groups(variants).items():
        sweep = Sweep(
            config_of(base, controller, reward),
            seeds=tuple(range(seeds)),
            point_list=tuple(v.point for v in vs),
        )
        members = len(vs) * seeds
        name = _dir_name((controller, reward, group))
        report(f"  ablation {name}: {len(vs)} variants x {seeds} seeds")

        def progress(done, row, what=name):
            report(
                f"    {what}: update {done}/{row['num_updates']}, {row['steps_per_s_chunk']:,.0f} "
                f"steps/s over {row['members']} members, {row['elapsed_s']:.0f} s"
            )

        set_aside_stale(out / name, sweep, report)  # one trained with other options
        runner, rows, _ = sweep_run(
            sweep,
            out / name,
            progress=progress,
            report=lambda msg: None,
            mesh=None if mesh_for is None else mesh_for(members),
        )
        trained[(controller, reward, group)] = (sweep, runner, rows)
    return trained


def _members(tree, idx):
    return jax.tree.map(lambda x: x[np.asarray(idx)], tree)


class Budget(NamedTuple):
    """How much :func:`evaluate` simulates (the reproduction's smoke run uses less)."""

    train_platoons: int = 64
    steps: int = 400
    magnitudes: tuple = ABLATION_MAGNITUDES
    durations: tuple = ABLATION_DURATIONS


def evaluate(runner, config: TrainConfig, budget: Budget = Budget()):
    """Per seed (the leading axis of ``runner``): the training-scenario return, correction
    and row activity over ``budget.train_platoons`` platoons, mu_eq, the gains, the case
    studies' collision steps and who collided in them, and the S1 and S2 safety regions
    on the budget's grid (``regions``, and ``regions_by``: who collided in each cell).
    One vmapped call."""
    steps = case_steps = budget.steps
    train_platoons = budget.train_platoons
    pc = config.platoon
    base = env.make_params(pc)
    studies = case_studies()
    cases = env.scenario_batch(base, studies.values())

    def one(agent, si_state):
        pol = trained_policy(PolicyParts(agent, si_state), config)
        keys = jax.random.split(jax.random.key(5), train_platoons)
        m = jax.vmap(lambda k: episode_metrics(rollout(pol, k, base, steps), base))(keys)
        case = jax.vmap(lambda p: analysis.case_study(pol, p, jax.random.key(7), case_steps))(cases)

        return {
            "return": m["return"].mean(),
            "cost": m["cost"].mean(),
            "collision_rate": {
                "any": m["collision"].mean(),
                **{k: m[f"collision_{k}"].mean() for k in KINDS},
            },
            "layer_acts": m["layer_acts"].mean(),
            "correction": m["mean_abs_u_safe"].mean(),
            "active": m["active"].mean(axis=0),
            "min_h_cav": m["min_h_cav"].min(),
            "mu_eq": mean_at_equilibrium(agent, base),
            "gains": gain_summary(agent["cbf"], pc.dt, pc.cav),
            "collision_step": case["collision_step"],
            "collision_by": case["collision_by"],
            "regions_by": analysis.paper_regions(
                pol,
                base,
                jax.random.key(3),
                magnitudes=budget.magnitudes,
                durations=budget.durations,
                steps=steps,
                by_vehicle=True,
            ),
        }

    res = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(runner.agent, runner.si_state))
    res["regions"] = ~res["regions_by"].any(axis=-1)  # (seeds, region, M, D): no collision
    return res


def _summaries(res: dict, rows, durations) -> dict:
    """JSON-ready per-seed values of one variant's :func:`evaluate` result (``rows``: the
    QP's row names)."""
    regions = {}
    for i, r in enumerate(REGIONS):
        summ = [analysis.region_summary(s, durations) for s in res["regions"][:, i]]
        regions[r] = {
            "safe_cells": [s["safe_cells"] for s in summ],
            "safe_duration_s": [s["safe_duration_s"] for s in summ],
        }
    return {
        "return": res["return"].tolist(),
        "cost": res["cost"].tolist(),
        "collision_rate": {k: v.tolist() for k, v in res["collision_rate"].items()},
        "layer_acts": res["layer_acts"].tolist(),
        "correction": res["correction"].tolist(),
        "mu_eq": res["mu_eq"].tolist(),
        "min_h_cav": res["min_h_cav"].tolist(),
        "active": {n: res["active"][:, i].tolist() for i, n in enumerate(rows)},
        "gains": {k: np.asarray(v).tolist() for k, v in res["gains"].items()},
        "collides": {
            c: (res["collision_step"][:, i] >= 0).tolist() for i, c in enumerate(case_studies())
        },
        "regions": regions,
    }


def run(
    base: TrainConfig,
    variants,
    seeds: int,
    out: Path,
    report=print,
    mesh_for=None,
    budget: Budget = Budget(),
) -> dict:
    """Train (or reuse) and evaluate every variant; returns ``metrics["ablation"]``: per
    variant its per-seed values, its gains over the PPO of its reward, and its verdict on
    :data:`CRITERIA`; plus the variant :func:`choose` recommends. Also written to
    ``out/ablation.json``."""
    out = Path(out)
    trained = train(base, variants, seeds, out, report, mesh_for)
    pc = base.platoon
    names = row_names(pc.n, pc.cav)
    per_group = {}
    for key, (sweep, runner, _) in trained.items():
        members = sweep.members()
        # the coupling shapes training only: the trained policy of every member is the
        # group's (its layer, its estimator), so all members are evaluated in one call
        res = evaluate(runner, sweep.base, budget)
        for point in sweep.points():
            idx = [m["member"] for m in members if all(m.get(n) == v for n, v in point.items())]
            summ = _summaries(_members(res, idx), names, budget.durations)
            per_group.setdefault(key, []).append((point, summ))
    rows = {}
    for (controller, reward, group), entries in per_group.items():
        if controller == "ppo":
            continue
        ppo = per_group[("ppo", reward, "")][0][1]
        for point, summ in entries:
            w = point.get("correction_weight")
            v = Variant(controller, reward, point["coupling"], w, group)
            rows[v.name] = {
                "variant": v._asdict(),
                **summ,
                **gains_over(summ, ppo),
            }
            rows[v.name]["verdict"] = criteria(rows[v.name])
    ppo_rows = {
        Variant("ppo", reward, "consistent").name: e[0][1]
        for (controller, reward, _), e in per_group.items()
        if controller == "ppo"
    }
    doc = {
        "variants": rows,
        "ppo": ppo_rows,
        "criteria": CRITERIA,
        "grid": {
            "magnitudes": [float(m) for m in budget.magnitudes],
            "durations": [float(d) for d in budget.durations],
        },
        "budget": {"train_platoons": budget.train_platoons, "steps": budget.steps},
        "seeds": seeds,
        "chosen": choose(rows),
    }
    atomic_write_text(out / "ablation.json", json.dumps(doc, indent=1))
    return doc


def gains_over(summ: dict, ppo: dict) -> dict:
    """Per seed: the S1 region gain (% of PPO's safe cells), the S2 safe-duration gain (s,
    mean over magnitudes) and the return relative to PPO's (same reward, same seed)."""
    lay = np.asarray(summ["regions"]["S1"]["safe_cells"], np.float64)
    base = np.asarray(ppo["regions"]["S1"]["safe_cells"], np.float64)
    d_lay = np.asarray(summ["regions"]["S2"]["safe_duration_s"], np.float64)
    d_ppo = np.asarray(ppo["regions"]["S2"]["safe_duration_s"], np.float64)
    return {
        "s1_region_gain_percent": (100.0 * (lay - base) / np.maximum(base, 1.0)).tolist(),
        "s2_duration_gain_s": (d_lay - d_ppo).mean(axis=1).tolist(),
        "ppo_return": list(ppo["return"]),
    }


def criteria(row: dict) -> dict:
    """Each criterion of :data:`CRITERIA` on one variant's per-seed values: True/False."""
    c = CRITERIA
    col = row["collides"]
    n = len(row["return"])
    s2_safe = [
        not (a or b) for a, b in zip(col["S2_hdv3_surges"], col["S2_hdv4_surges"], strict=True)
    ]
    s1_safe = not any(col["S1_hdv1_brakes"]) and not any(col["S1_head_brakes"])
    ret, ppo = np.mean(row["return"]), np.mean(row["ppo_return"])
    return {
        "S2 safe (both cases)": bool(sum(s2_safe) >= c["s2_safe_share"] * n),
        "S1 safe": bool(s1_safe),
        "S1 region": bool(np.mean(row["s1_region_gain_percent"]) >= c["s1_region_gain_percent"]),
        "S2 duration": bool(np.mean(row["s2_duration_gain_s"]) >= c["s2_duration_gain_s"]),
        "return": bool(ret >= ppo - c["return_within"] * abs(ppo)),
        "correction": bool(np.mean(row["correction"]) <= c["max_correction"]),
    }


SAFETY = ("S2 safe (both cases)", "S1 safe", "S1 region", "S2 duration")


def relative_return(row: dict) -> float:
    """The return relative to PPO's with the same reward on the same seeds:
    ``(return - ppo) / |ppo|`` (0: PPO's return; -0.15: 15 % below it). Returns of
    different reward presets are on different scales; this is comparable across them."""
    ppo = float(np.mean(row["ppo_return"]))
    return (float(np.mean(row["return"])) - ppo) / abs(ppo)


def choose(rows: dict) -> str | None:
    """The variant of ``safe_rl_si`` (the paper's method, which ``make train`` runs) that
    meets the most criteria: safety first (the claims), then the return criterion, then
    the correction criterion, then the highest :func:`relative_return`."""

    def score(item):
        _, row = item
        v = row["verdict"]
        return (sum(v[k] for k in SAFETY), v["return"], v["correction"], relative_return(row))

    cands = [(n, r) for n, r in rows.items() if r["variant"]["controller"] == "safe_rl_si"]
    return max(cands, key=score)[0] if cands else None


def table(doc: dict) -> str:
    """The ablation as markdown: one row per variant (means ± 95 % intervals over seeds)."""
    rows = []
    for name, r in doc["variants"].items():
        col = r["collides"]
        n = len(r["return"])
        follower_rows = [k for k in r["active"] if k.startswith("follower_")]
        k_f = [k for k in r["gains"] if k not in ("k_cav", "k_feas")]
        rows.append(
            [
                name,
                fmt_ci(r["return"]),
                f"{fmt_ci(r['ppo_return'])} ({100 * relative_return(r):+.0f} %)",
                fmt_ci(r["correction"], 2),
                fmt_ci(r["mu_eq"], 2),
                " / ".join(f"{100 * np.mean(r['active'][k]):.1f}" for k in ["cav", *follower_rows]),
                f"{100 * np.mean(r['active']['feasibility']):.1f} / "
                f"{100 * np.mean(r['active']['lower']):.1f}",
                " / ".join(f"{np.mean(r['gains'][k]):.2f}" for k in k_f),
                f"{sum(col['S1_hdv1_brakes'])}/{n}, {sum(col['S1_head_brakes'])}/{n}",
                f"{sum(col['S2_hdv3_surges'])}/{n}, {sum(col['S2_hdv4_surges'])}/{n}",
                fmt_ci(r["s1_region_gain_percent"], 3),
                fmt_ci(r["s2_duration_gain_s"], 2),
                ", ".join(k for k, ok in r["verdict"].items() if not ok) or "all met",
            ]
        )
    cols = [
        "variant",
        "return",
        "PPO return, same reward (ours vs it)",
        "mean \\|u - mu\\|",
        "mu_eq",
        "active % (CAV / followers)",
        "active % (feas. / a_min)",
        "k_j",
        "S1 collides (HDV 1, head)",
        "S2 collides (HDV 3, HDV 4)",
        "S1 region gain %",
        "S2 duration gain (s)",
        "criteria failed",
    ]
    return markdown_table(cols, rows)
