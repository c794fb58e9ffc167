"""The reproduction's report: ``results/REPORT.md`` from ``metrics.json``, the claims
table (:mod:`jaxplatoon.paper.claims`), the coupling ablation's section and the
statistics beyond the paper."""

from __future__ import annotations

import json
from pathlib import Path

from jaxplatoon.analysis import fmt_ci
from jaxplatoon.io import atomic_write_text, markdown_table
from jaxplatoon.paper import ablation, baselines, in_sumo, platoons, robust
from jaxplatoon.paper.claims import table

# the episode statistics of the report's last table (jaxplatoon.rollout.metrics keys)
STAT_KEYS = (
    "collision",
    "min_h_cav",
    "infeasible",
    "mean_abs_u_safe",
    "string_stability",
    "return",
)


def ablation_section(metrics: dict) -> list[str]:
    """The report's coupling-ablation section (empty without an ablation)."""
    doc = metrics.get("ablation")
    if doc is None:
        return []
    train = metrics["config"]["train"]
    default = ablation.Variant(
        "safe_rl_si",
        _reward_name(train["platoon"]["reward"]),
        train.get("coupling", "consistent"),
        train.get("correction_weight") if "penalty" in train.get("coupling", "") else None,
    ).name
    chosen = doc["chosen"]
    c = doc["criteria"]
    g = doc["grid"]
    lines = [
        "## Coupling ablation",
        "",
        "How PPO is coupled to the safety layer (`TrainConfig.coupling`) and with which reward "
        f"(`--reward`): every variant trained with the paper preset on {doc['seeds']} seeds "
        "(seeds 0.. of `train --seed`), PPO with the same reward on the same seeds as its "
        "baseline. Return, |u - mu| (the layer's correction of the actor's mean) and row "
        "activity on the training scenario (64 platoons, the deterministic policy); mu_eq the "
        "actor's raw mean at equilibrium; k_j the trained follower gains; case studies as "
        "above; the region gains over the PPO seed of the same reward on a "
        f"{len(g['magnitudes'])} x {len(g['durations'])} grid (0-6 m/s^2 x 0-8 s in steps "
        "of 0.5).",
        "",
        f"The default is chosen by: S2 safe in both cases in >= {c['s2_safe_share']:.0%} of "
        f"seeds, S1 safe, S1 region >= +{c['s1_region_gain_percent']:g} %, S2 duration >= "
        f"+{c['s2_duration_gain_s']:g} s, a return within {c['return_within']:.0%} of PPO's, "
        f"and a mean |u - mu| <= {c['max_correction']:g} m/s^2.",
        "",
        ablation.table(doc),
        "",
        f"The criteria recommend: **{chosen}**. This report's `safe_rl_si` and `safe_rl` "
        f"were trained with: **{default}**"
        + (" (the same)." if chosen == default else " (not the recommended variant)."),
        "",
        *_shortfall(doc),
        "![coupling ablation](figures/ablation.png)",
        "",
    ]
    return lines


def _shortfall(doc: dict) -> list[str]:
    """Which criteria the recommended variant fails, with its measurements."""
    chosen = doc["variants"].get(doc["chosen"]) if doc["chosen"] else None
    if chosen is None:
        return []
    failed = [k for k, ok in chosen["verdict"].items() if not ok]
    if not failed:
        return ["It meets every criterion.", ""]
    c = doc["criteria"]
    col = chosen["collides"]
    both = zip(col["S2_hdv3_surges"], col["S2_hdv4_surges"], strict=True)
    s2_safe = sum(not (a or b) for a, b in both)
    measured = {
        "S2 safe (both cases)": f"S2 safe in both cases in {s2_safe}/{len(chosen['return'])} seeds",
        "S1 safe": "S1 collides in some seed",
        "S1 region": f"S1 region {fmt_ci(chosen['s1_region_gain_percent'])} % against "
        f"+{c['s1_region_gain_percent']:g} %",
        "S2 duration": f"S2 safe duration {fmt_ci(chosen['s2_duration_gain_s'])} s against "
        f"+{c['s2_duration_gain_s']:g} s",
        "return": f"return {100 * ablation.relative_return(chosen):+.0f} % of PPO's against "
        f"-{100 * c['return_within']:g} %",
        "correction": f"mean |u - mu| {fmt_ci(chosen['correction'])} m/s^2 against "
        f"{c['max_correction']:g}",
    }
    others = sum(all(r["verdict"].values()) for r in doc["variants"].values())
    return [
        ("No variant meets every criterion" if not others else "")
        + ("; the" if not others else "The")
        + " recommended one fails: "
        + "; ".join(measured[k] for k in failed)
        + ".",
        "",
    ]


def robust_section(metrics: dict) -> list[str]:
    """The report's "Robust to the car ahead" section (empty without it)."""
    doc = metrics.get("robust")
    if doc is None:
        return []
    s, g = doc["settings"], doc["grid"]
    failed = {
        n: [k for k, ok in v.items() if not ok] for n, v in doc["verdicts"].items()
    }  # fmt: skip
    verdicts = [
        f"- {n}: " + ("meets every criterion" if not f else "fails " + ", ".join(f))
        for n, f in failed.items()
    ]
    ran = f" Run on {doc['machine']}." if "machine" in doc else ""
    return [
        "## Robust to the car ahead",
        "",
        "The safe controllers trained with the robust CAV barrier (`--barrier robust "
        "--b-lead B`, docs/method.md: no estimate of the car ahead, only its braking bound, "
        "proven feasible and invariant in discrete time) beside the paper's barrier, on the "
        f"same {doc['seeds']} seeds, budget and coupling; the robust CAV row starts at "
        "gain 1/dt, its one-step shield form (the paper's 1/s made the CAV brake at the "
        "equilibrium, docs/method.md). Return, |u - mu|, the trained CAV gain and row "
        "activity on the training scenario; the case studies (seeds colliding, and in brackets the "
        "collisions where the CAV ran into HDV 1); the safety regions on a "
        f"{len(g['magnitudes'])} x {len(g['durations'])} grid (0-6 m/s^2 x 0-8 s), the "
        "share of cells without any collision and without the CAV at fault; the "
        "minimum-norm collisions (CAV or a follower) per disturbed vehicle, and the "
        "smallest L-infinity override of HDV 1 that runs the CAV into it (the braking "
        "beyond b_lead at which a CAV collision first appears); the guarantee of the "
        "seed-0 layer (its gains and estimate) against "
        f"{s['guarantee_episodes']:,} adversarial episodes with HDV 1 within "
        "[-b_lead, a_max] and every other vehicle and the CAV's command adversarial "
        f"(`benchmarks/results/guarantee.md` has more episodes).{ran}",
        "",
        robust.table(doc),
        "",
        f"A robust barrier may be the default if for safe RL with SI its return is within "
        f"{doc['criteria']['return_within']:.0%} of the paper barrier's, it adds no "
        "collision in the case studies, neither region is smaller and its guarantee has no "
        "CAV-at-fault collision and no infeasible step:",
        "",
        *verdicts,
        "",
        f"The criteria choose: **{doc['chosen']}**. The library's default barrier "
        "(`PlatoonConfig.barrier`) follows this choice; every other section of this report "
        "reproduces the paper's method, with the paper's barrier.",
        "",
        "![robust barrier](figures/robust.png)",
        "",
    ]


def _region_onset(safe_duration_s, magnitudes, longest: float) -> float | None:
    """The smallest magnitude of a safety region with an unsafe cell (None: all safe)."""
    for m, d in zip(magnitudes, safe_duration_s, strict=True):
        if d < longest:
            return float(m)
    return None


def _found(values) -> str:
    """Norms over seeds (None where no collision was found): mean ± interval of the seeds
    that collide, and how many did."""
    hit = [v for v in values if v is not None]
    if not hit:
        return f"none (0/{len(values)})"
    return f"{fmt_ci(hit)} ({len(hit)}/{len(values)})"


def worst_case_section(metrics: dict) -> list[str]:
    """The report's worst-case section (empty when the metrics have none): the minimum-norm
    override per disturbed vehicle beside the paper's safety regions."""
    wc = metrics.get("worst_case")
    if wc is None:
        return []
    by = wc["by_controller"]
    vehicles = list(next(iter(by.values())))
    mags, durs = metrics["config"]["magnitudes"], metrics["config"]["durations"]
    longest = max(durs)
    rows = []
    for name, per in by.items():
        row = {"controller": name}
        for v in vehicles:
            row[f"{v} L-inf"] = _found(per[v]["linf"])
        for v in vehicles:
            row[f"{v} L2"] = _found(per[v]["l2"])
        regions = metrics["regions"].get(name, {})
        for region, label in (("S1", "S1 region onset"), ("S2", "S2 region onset")):
            if region in regions:
                onsets = [
                    _region_onset(d, mags, longest) for d in regions[region]["safe_duration_s"]
                ]
                row[label] = _found(onsets)
        rows.append(row)
    columns = ["controller", *(f"{v} L-inf" for v in vehicles), "S1 region onset",
               "S2 region onset", *(f"{v} L2" for v in vehicles)]  # fmt: skip
    return [
        "## Worst case (beyond the paper)",
        "",
        "The smallest acceleration override of one vehicle that the falsifier "
        "(`jaxplatoon.falsify.min_norm`, gradient descent through the simulator and the "
        "layer) found to make the CAV or a follower collide: a piecewise-constant profile "
        f"in 1-s segments lasting {wc['window_s']:g} s (the safety regions' longest "
        "window), after which the driver follows its model, from equilibrium with nominal "
        f"drivers; {wc['rounds']} rounds of {wc['radii']} radii (a resolution of about "
        f"{6.0 / wc['radii'] ** wc['rounds']:.2g} m/s^2 in L-infinity: equal seeds often "
        f"share a radius), {wc['budget_per_ball']} episodes per ball, every seed. "
        "L-infinity in m/s^2 (the largest |a| of the profile), L2 = sqrt(sum a^2 dt) in "
        "m/s^1.5. Mean ± 95 % interval over the seeds "
        "where a collision was found (how many of all). A smaller value means a weaker "
        "disturbance suffices; what is found is an upper bound on the true minimum. "
        "Beside it, the paper's safety regions (HDV 1 braking, HDV 3 surging): the "
        "smallest grid magnitude with an unsafe cell.",
        "",
        markdown_table(columns, rows),
        "",
    ]


def _reward_name(reward: dict) -> str:
    from jaxplatoon.config import REWARD_PRESETS, config_to_dict

    def plain(d):  # as JSON has it (tuples become lists)
        return json.loads(json.dumps(d))

    for name, preset in REWARD_PRESETS.items():
        if plain(config_to_dict(preset)) == plain({**config_to_dict(preset), **reward}):
            return name
    return "custom"


def _train_wall_sentence(walls) -> str:
    if not walls:
        return ""
    return (
        "Training runs used (their own wall-clock when trained, compilation included): "
        + ", ".join(f"{k} {'unrecorded' if v is None else f'{v:.0f} s'}" for k, v in walls.items())
        + "."
    )


def write_report(metrics: dict, out) -> str:
    """``out/REPORT.md`` from ``metrics``; raises ``ValueError`` naming what is missing
    and writes nothing when the inputs are incomplete."""
    rows = table(metrics)  # validates first: nothing is written on bad input
    stages = metrics["stages"]
    lines = [
        "# Reproduction report",
        "",
        f"Machine: {metrics['machine']}. Budget: {metrics['config']['budget']}.",
        "",
        "Stage wall-clock: " + ", ".join(f"{k} {v:.0f} s" for k, v in stages.items()) + ".",
        _train_wall_sentence(metrics.get("train_wall_s")),
        "",
        "Values are means over seeds with a 95 % Student-t interval (± half-width).",
        "",
        markdown_table(["claim", "paper", "ours", "holds", "note"], rows),
        "",
        *ablation_section(metrics),
        *worst_case_section(metrics),
        *robust_section(metrics),
        *baselines.section(metrics.get("baselines")),
        *in_sumo.section(metrics.get("sumo")),
        *platoons.section(metrics.get("platoons")),
        "## Figures",
        "",
        *[f"- `{name}`" for name in metrics.get("figures", [])],
        "",
        "## Statistics beyond the paper",
        "",
        "Training scenario (head random walk), "
        f"{metrics['config']['stats_episodes']} episodes per controller and population.",
        "",
    ]
    stat_rows = []
    for name, per in metrics["statistics"].items():
        for pop, st in per.items():
            stat_rows.append(
                {"controller": name, "drivers": pop, **{k: fmt_ci(v) for k, v in st.items()}}
            )
    lines += [markdown_table(["controller", "drivers", *STAT_KEYS], stat_rows), ""]
    text = "\n".join(lines)
    atomic_write_text(Path(out) / "REPORT.md", text)
    return text
