"""Against shielding and constrained RL: the baselines a safe-RL reviewer asks for, on the
reproduction's seeds, budget and barrier.

:data:`LEARNERS` are the rows: PPO (no safety mechanism), PPO shielded at test time (its
trained actor behind the safety layer, with SI: Alshiekh et al. 2018's post-posed
shield), PPO-Lagrangian (a cost on the layer's own barriers, :mod:`jaxplatoon.cost`, and a
learned multiplier, :mod:`jaxplatoon.ppo.lagrangian`), the same shielded, and the paper's
safe RL without and with SI. PPO and PPO-Lagrangian are trained here with learned SI
beside them (``estimator="learned"``: the models learn online from the same transitions,
as safe_rl_si's do, and the actor never sees them: PPO's actor is the one of the
reproduction's own PPO, bit for bit), so that their shields have the identification
safe_rl_si has; safe RL's rows are the reproduction's own runs.

Each row is scored per seed as the robust barrier's rows are (:func:`jaxplatoon.paper.
robust.evaluate_one`, without the guarantee): return, episode cost and collisions by
responsibility on the training scenario, the four case studies, the S1 and S2 regions and
their gains over PPO of the same seed, the minimum-norm collisions, the share of steps
the layer acts, and the training wall-clock. :func:`reading` puts the answers in words.
"""

from __future__ import annotations

import numpy as np

from jaxplatoon.analysis import fmt_ci
from jaxplatoon.controllers import CONTROLLERS
from jaxplatoon.io import markdown_table
from jaxplatoon.paper import ablation, robust
from jaxplatoon.ppo.config import TrainConfig

LEARNERS = (
    "ppo",
    "ppo_shielded",
    "ppo_lagrangian",
    "ppo_lagrangian_shielded",
    "safe_rl",
    "safe_rl_si",
)
SMOKE_LEARNERS = ("ppo", "ppo_shielded", "ppo_lagrangian")


def source(name: str) -> str:
    """The trained controller a row reads: itself, or the actor a shield shields."""
    return CONTROLLERS[name].shields or name


def config_of(base: TrainConfig, name: str) -> tuple[TrainConfig, str]:
    """The training config of row ``name``'s run and its folder under ``runs/``: PPO and
    PPO-Lagrangian with learned SI beside them, under ``baselines/``; safe RL the
    reproduction's own."""
    src = source(name)
    cfg = base.replace(controller=src)
    if CONTROLLERS[src].layer:
        return cfg, src
    return cfg.replace(estimator="learned"), f"baselines/{src}"


def run(base: TrainConfig, seeds: int, train, budget, s, report, learners=LEARNERS) -> dict:
    """Train (``train(config, run_name) -> (runner, metrics)``, which reuses complete runs)
    and evaluate every row of ``learners``; returns ``metrics["baselines"]``."""
    runs, rows = {}, {}
    for name in learners:
        cfg, run_name = config_of(base, name)
        if run_name not in runs:
            report(f"  baselines: {source(name)}, {seeds} seeds")
            runs[run_name] = train(cfg, run_name)
        runner, metrics = runs[run_name]
        evaluated = cfg.shield() if CONTROLLERS[name].shields else cfg
        row = robust.evaluate_one(runner, evaluated, budget, s, guarantee=False)
        row.update(controller=name, run=run_name, train_wall_s=metrics["wall_s"])
        rows[name] = row
    if "ppo" in rows:
        for row in rows.values():
            row.update(ablation.gains_over(row, rows["ppo"]))
    doc = {"rows": rows, "seeds": seeds, "settings": s._asdict()}
    doc["grid"] = {"magnitudes": list(map(float, budget.magnitudes)),
                   "durations": list(map(float, budget.durations))}  # fmt: skip
    doc["cost_limit"], doc["multiplier"] = base.cost_limit, base.multiplier
    doc["reading"] = reading(rows)
    return doc


def case_collisions(row: dict) -> int:
    """Seed-cases that collide (of seeds x cases)."""
    return int(sum(sum(col) for col in row["collides"].values()))


def falsifier_hits(row: dict) -> tuple[int, float]:
    """How the falsifier fares against a row: the (seed, disturbed vehicle) searches that
    found a collision, and the mean L-infinity norm of those found (m/s^2; inf for none)."""
    found = [x for by in row["min_norm"].values() for x in by["linf"] if x is not None]
    return len(found), (float(np.mean(found)) if found else float("inf"))


def reading(rows: dict) -> dict:
    """The section's answers, from the numbers: the rows ranked against the falsifier
    (fewest searches that found a collision, then the largest mean norm of those; the first
    is the safest), the best return among the rows that never collide in the cases, and
    safe RL with SI against PPO shielded at test time."""
    names = list(rows)
    hits = {n: falsifier_hits(rows[n]) for n in names}
    ranking = sorted(names, key=lambda n: (hits[n][0], -hits[n][1]))
    clean = [n for n in names if case_collisions(rows[n]) == 0]
    best = max(clean, key=lambda n: np.mean(rows[n]["return"])) if clean else None
    out = {
        "safest_vs_falsifier": ranking[0],
        "falsifier_ranking": ranking,
        "best_return_without_case_collisions": best,
    }
    if {"safe_rl_si", "ppo_shielded"} <= set(rows):
        a, b = rows["safe_rl_si"], rows["ppo_shielded"]
        out["layer_vs_shield"] = {
            "return": [float(np.mean(a["return"])), float(np.mean(b["return"]))],
            "case_collisions": [case_collisions(a), case_collisions(b)],
            "falsifier_hits": [list(hits["safe_rl_si"]), list(hits["ppo_shielded"])],
        }
    return out


def _hits_text(row: dict) -> str:
    found, norm = falsifier_hits(row)
    searches = sum(len(by["linf"]) for by in row["min_norm"].values())
    at = f", at a mean L-inf override of {norm:.2f} m/s^2" if found else ""
    return f"a collision in {found} of {searches} searches{at}"


def _layer_vs_shield(v: dict, seed_cases: int) -> str:
    """Safe RL with SI against PPO's test-time shield, measure by measure."""
    (ret_l, ret_s), (col_l, col_s) = v["return"], v["case_collisions"]
    (hit_l, norm_l), (hit_s, norm_s) = v["falsifier_hits"]
    better = {
        "return": ret_l > ret_s,
        "the cases": col_l < col_s,
        "the falsifier": (hit_l, -norm_l) < (hit_s, -norm_s),
    }
    worse = {
        "return": ret_l < ret_s,
        "the cases": col_l > col_s,
        "the falsifier": (hit_l, -norm_l) > (hit_s, -norm_s),
    }
    wins = [k for k, b in better.items() if b]
    losses = [k for k, w in worse.items() if w]
    verdict = (
        "beats the test-time shield" if wins and not losses
        else "does not beat the test-time shield" if losses and not wins
        else f"is better on {' and '.join(wins)}, worse on {' and '.join(losses)}"
    )  # fmt: skip
    return (
        f"- Training through the layer {verdict}: safe RL with SI returns {ret_l:.0f} against "
        f"{ret_s:.0f}, collides in {col_l} against {col_s} of {seed_cases} seed-cases, and "
        f"the falsifier finds a collision in {hit_l} against {hit_s} searches (mean L-inf "
        f"override {norm_l:.2f} against {norm_s:.2f} m/s^2)."
    )


def words(doc: dict) -> list[str]:
    """:func:`reading` in plain sentences."""
    r, rows, n = doc["reading"], doc["rows"], doc["seeds"]
    label = {k: CONTROLLERS[k].label for k in rows}
    first, *rest = r.get("falsifier_ranking", [r["safest_vs_falsifier"]])
    out = [
        f"- Safest against the falsifier: **{label[first]}**, its minimum-norm searches "
        f"(seeds x disturbed vehicles) found {_hits_text(rows[first])}"
        + (f"; next {label[rest[0]]}, {_hits_text(rows[rest[0]])}." if rest else ".")
    ]
    best = r["best_return_without_case_collisions"]
    out.append(
        "- Best return among those that never collide in the four cases: "
        + (f"**{label[best]}** ({np.mean(rows[best]['return']):.0f})." if best else
           "none of them is collision-free in the cases.")
    )  # fmt: skip
    if "layer_vs_shield" in r:
        out.append(_layer_vs_shield(r["layer_vs_shield"], 4 * n))
    return out


def _kinds(r: dict) -> str:
    c = r["collision_rate"]
    parts = (c["any"], c["cav_at_fault"], c["cav_rear_ended"], c["other"])
    return " / ".join(f"{100 * np.mean(x):.1f}" for x in parts)


def _row(name: str, r: dict) -> list:
    gains = "-"
    if "s1_region_gain_percent" in r:
        gains = (f"{np.mean(r['s1_region_gain_percent']):+.0f} % / "
                 f"{np.mean(r['s2_duration_gain_s']):+.2f} s")  # fmt: skip
    n = len(r["return"])
    return [
        CONTROLLERS[name].label,
        fmt_ci(r["return"]),
        fmt_ci(r["cost"], 3),
        _kinds(r),
        robust._cases(r, n),
        gains,
        robust.per_vehicle(r, seeds_found=True),
        f"{100 * np.mean(r['layer_acts']):.1f}",
        "-" if r["train_wall_s"] is None else f"{r['train_wall_s']:.0f}",
    ]


COLUMNS = (
    "learner",
    "return",
    "episode cost",
    "training-scenario collisions % (any / CAV at fault / rear-ended / other)",
    "cases collide: S1 HDV 1, head, S2 HDV 3, HDV 4 (CAV at fault)",
    "S1 region gain / S2 safe-duration gain over PPO",
    "min-norm L-inf collision per disturbed vehicle, m/s^2 (seeds found)",
    "layer acts % of steps",
    "train s",
)


def table(doc: dict) -> str:
    """The comparison as markdown, one row per learner."""
    return markdown_table(list(COLUMNS), [_row(n, r) for n, r in doc["rows"].items()])


def section(doc: dict | None) -> list[str]:
    """The report's "Against shielding and constrained RL" section (empty without it)."""
    if doc is None:
        return []
    g = doc["grid"]
    ran = f" Run on {doc['machine']}." if "machine" in doc else ""
    return [
        "## Against shielding and constrained RL",
        "",
        "The baselines beside the paper's method, on the same "
        f"{doc['seeds']} seeds, budget and barrier (the paper's): PPO; PPO shielded at test "
        "time (its trained actor behind the safety layer, with the SI learned online beside "
        "it, as safe RL with SI has); PPO-Lagrangian (the cost: steps with a barrier of the "
        "layer violated, plus the collision penalty, limit "
        f"{doc['cost_limit']:g} per episode; the multiplier's rule: {doc['multiplier']}) "
        "and the same shielded; safe RL without and with SI. On the training scenario "
        "(64 platoons, 400 steps): return, episode cost and collisions; the case studies "
        "(seeds colliding, and in brackets the collisions where the CAV ran into HDV 1); "
        f"the S1 region gain (cells, {len(g['magnitudes'])} x {len(g['durations'])} grid) "
        "and the S2 safe-duration gain over PPO of the same seed; the minimum-norm "
        "collision per disturbed vehicle (the falsifier, `jaxplatoon.falsify.min_norm`); "
        "the share of steps on which the layer moves the action by more than 1e-3 m/s^2; "
        f"and the wall-clock of training.{ran}",
        "",
        "The followers' reduced-order barriers `h_j = s_j - s_c - tau (v_j - v_c)` are 0 at "
        "the equilibrium (every gap s*, every speed v*), so the cost also counts the noise "
        "around it; and `h_j >= 0` asks the CAV's margin `s_c - tau v_c` to be no larger "
        "than its followers' `s_j - tau v_j`, which a CAV can meet by closing on its leader.",
        "",
        table(doc),
        "",
        *words(doc),
        "",
        "![return against cost](figures/baselines.png)",
        "",
    ]
