"""In SUMO: the shipped controllers and the car-following CAV among SUMO's drivers, beside
the same episodes in our simulator (:mod:`jaxplatoon.sumo`).

Per controller of :attr:`Settings.controllers` (a shipped one, :mod:`jaxplatoon.pretrained`,
or ``car_following``), per scenario (the training scenario, ``training_episodes`` random
walks of the head, and the four case studies) and per world (ours with the controller's
OVM drivers; SUMO with each of :attr:`Settings.drivers`): collisions by responsibility,
the minimum gap, the minimum of the CAV's barrier h_c and its steps below 0, the share of
steps the layer acts, the SI's one-step error on the drivers' own steps, string stability
and the return. Before them, the cross-check of the two simulators: every vehicle on IDM
(:func:`jaxplatoon.sumo.check.idm_agreement`), with both position updates.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np

from jaxplatoon import collisions
from jaxplatoon.controllers import CONTROLLERS
from jaxplatoon.io import markdown_table
from jaxplatoon.sumo import check, drive
from jaxplatoon.sumo.world import INSTALL, available, sumo_version

CASES = ("S1_hdv1_brakes", "S1_head_brakes", "S2_hdv3_surges", "S2_hdv4_surges")


@dataclass(frozen=True)
class Settings:
    """What the section runs."""

    drivers: tuple = ("krauss", "idm")
    controllers: tuple = ("car_following", "ppo", "safe_rl_si")
    cases: tuple = CASES
    training_episodes: int = 5
    agreement: tuple = check.SCENARIOS
    steps: int | None = None  # per episode (None: the platoon's episode_steps, 400)


def _agent(name: str):
    if name in CONTROLLERS and CONTROLLERS[name].policy is not None:
        from jaxplatoon.config import PlatoonConfig

        return drive.builtin_agent(name), PlatoonConfig()
    from jaxplatoon.pretrained import load_pretrained

    ctrl = load_pretrained(name)
    return drive.trained_agent(ctrl.config, ctrl.parts), ctrl.config.platoon


def _episodes(agent, platoon, scenario: str, key, s: Settings) -> dict:
    """One episode per world: ``{"ours": metrics, "<drivers>": metrics, ...}``."""
    params = drive.scenario_params(platoon, scenario)
    steps = params.episode_steps if s.steps is None else s.steps
    S, V, ex, err, v_head, ov = drive.run_ours(agent, params, steps, key)
    out = {"ours": drive.score(S, V, ex, err, ov[0], params)}
    for d in s.drivers:
        S2, V2, ex2, err2, _ = drive.run_sumo(agent, params, platoon, d, v_head, ov)
        out[d] = drive.score(S2, V2, ex2, err2, ov[0], params)
    return out


def run(s: Settings, report) -> dict:
    """Every episode of ``s`` and the cross-check: ``metrics["sumo"]``. Where SUMO is not
    installed, ``{"skipped": why}``."""
    if not available():
        report(f"[sumo] skipped: SUMO is not installed ({INSTALL})")
        return {"skipped": f"SUMO is not installed: {INSTALL}"}
    agreement = [
        check.idm_agreement(sc, pu, steps=s.steps)
        for sc in s.agreement
        for pu in ("semi_implicit", "explicit")
    ]
    rows = {}
    for name in s.controllers:
        report(f"[sumo] {name}: {s.training_episodes} training episodes and {len(s.cases)} cases")
        agent, platoon = _agent(name)
        keys = jax.random.split(jax.random.key(0), s.training_episodes)
        eps = {f"training {i}": _episodes(agent, platoon, "training", k, s)
               for i, k in enumerate(keys)}  # fmt: skip
        eps.update({c: _episodes(agent, platoon, c, keys[0], s) for c in s.cases})
        rows[name] = {"cav": platoon.cav, "episodes": eps}
    doc = {"drivers": list(s.drivers), "agreement": agreement, "rows": rows}
    doc.update(sumo_version=sumo_version(), reading=reading(doc))
    return doc


def _worlds(doc: dict) -> list[str]:
    return ["ours", *doc["drivers"]]


def summary(doc: dict, name: str, world: str) -> dict:
    """One controller's episodes in one world, summed up."""
    eps = [e[world] for e in doc["rows"][name]["episodes"].values()]
    cav = doc["rows"][name]["cav"]
    train = [e[world] for k, e in doc["rows"][name]["episodes"].items() if k.startswith("training")]
    return {
        "episodes": len(eps),
        "collisions": sum(e["collision"] for e in eps),
        "cav_at_fault": sum(e["collision_cav_at_fault"] for e in eps),
        "who": sorted(
            {collisions.describe(np.asarray(e["collision_by"]), cav) or "" for e in eps} - {""}
        ),  # fmt: skip
        "min_gap": min(min(e["min_spacing"]) for e in eps),
        "min_h_cav": min(e["min_h_cav"] for e in eps),
        "h_negative_steps": sum(e["steps_h_negative"] for e in eps),
        "layer_acts": float(np.mean([e.get("layer_acts", 0.0) for e in eps])),
        "si_mse": float(np.mean([e["si_mse"] for e in eps])),
        "training_return": float(np.mean([e["return"] for e in train])) if train else None,
    }


def reading(doc: dict) -> dict:
    """Per controller: the collisions and the barrier's minimum in each world, and what
    carries over (no collision in ours that SUMO adds; the barrier kept in every world)."""
    out = {}
    for name in doc["rows"]:
        per = {w: summary(doc, name, w) for w in _worlds(doc)}
        out[name] = {
            "collisions": {w: per[w]["collisions"] for w in per},
            "cav_at_fault": {w: per[w]["cav_at_fault"] for w in per},
            "barrier_kept": {w: per[w]["min_h_cav"] >= -1e-4 for w in per},
            "si_error_ratio": {
                w: per[w]["si_mse"] / per["ours"]["si_mse"] if per["ours"]["si_mse"] else None
                for w in doc["drivers"]
            },
        }
    return out


def words(doc: dict) -> list[str]:
    """:func:`reading` in plain sentences, one per controller."""
    out = []
    for name, r in doc["reading"].items():
        label = CONTROLLERS[name].label
        col = ", ".join(f"{w} {r['collisions'][w]} ({r['cav_at_fault'][w]} CAV at fault)"
                        for w in r["collisions"])  # fmt: skip
        kept = [w for w, k in r["barrier_kept"].items() if k]
        lost = [w for w, k in r["barrier_kept"].items() if not k]
        line = f"- **{label}**: collisions in {col}."
        if CONTROLLERS[name].layer:
            line += (f" Its CAV barrier h_c stays >= 0 in {', '.join(kept) or 'no world'}"
                     + (f" and falls below 0 in {', '.join(lost)}." if lost else "."))  # fmt: skip
            ratios = {w: x for w, x in r["si_error_ratio"].items() if x is not None}
            if ratios:
                line += (
                    " Its SI's one-step error is "
                    + ", ".join(
                        f"{x:.1f}x ours among SUMO's {w} drivers" for w, x in ratios.items()
                    )
                    + "."
                )
        out.append(line)
    return out


COLUMNS = ("controller", "world", "episodes", "collisions (CAV at fault)", "who", "min gap m",
           "min h_c m", "h_c < 0 steps", "layer acts %", "SI error m²/s⁴",
           "training return")  # fmt: skip


def table(doc: dict) -> str:
    rows = []
    for name in doc["rows"]:
        for w in _worlds(doc):
            x = summary(doc, name, w)
            rows.append([
                CONTROLLERS[name].label, "ours (OVM)" if w == "ours" else f"SUMO {w}",
                x["episodes"], f"{x['collisions']} ({x['cav_at_fault']})",
                "; ".join(x["who"]) or "-", f"{x['min_gap']:.2f}", f"{x['min_h_cav']:.3f}",
                x["h_negative_steps"], f"{100 * x['layer_acts']:.1f}", f"{x['si_mse']:.3g}",
                "-" if x["training_return"] is None else f"{x['training_return']:.0f}",
            ])  # fmt: skip
    return markdown_table(list(COLUMNS), rows)


def agreement_table(doc: dict) -> str:
    rows = [[a["scenario"], a["position_update"], f"{a['max_gap_error']:.2e}",
             f"{a['max_speed_error']:.2e}", f"{a['steps']['ours']} / {a['steps']['sumo']}"]
            for a in doc["agreement"]]  # fmt: skip
    cols = ["scenario", "our position update", "max gap error m", "max speed error m/s",
            "steps ours / SUMO"]  # fmt: skip
    return markdown_table(cols, rows)


def section(doc: dict | None) -> list[str]:
    """The report's "In SUMO" section (empty without it)."""
    if doc is None:
        return []
    if "skipped" in doc:
        return ["## In SUMO", "", f"Skipped: {doc['skipped']}.", ""]
    ran = f" Run on {doc['machine']}." if "machine" in doc else ""
    return [
        "## In SUMO",
        "",
        f"SUMO {doc['sumo_version']} (`jaxplatoon.sumo`): a straight single-lane road, every "
        "vehicle 5 m long, stepped at our dt of 0.1 s with SUMO's default (semi-implicit "
        "Euler) update. First the two simulators on the same drivers: every vehicle on IDM "
        "with our parameters, the head's speeds and the scenario's overrides replayed into "
        "SUMO. SUMO moves a vehicle by its speed at t + 1, ours by its speed at t; with "
        '`PlatoonConfig(position_update="semi_implicit")` ours is SUMO\'s update.',
        "",
        agreement_table(doc),
        "",
        "Then the shipped controllers (paper preset, seed 0) and the car-following CAV among "
        f"SUMO's {' and '.join(doc['drivers'])} drivers (SUMO's default parameters for "
        "Krauss, ours for IDM), beside the same episodes in our simulator with the OVM "
        "drivers they were trained among: the head's random walk (one episode per key) and "
        "the four case studies. The controller, its safety layer and its SI (learning "
        "online, from SUMO's transitions there) act on SUMO's state at every step; the CAV "
        "drives at the speed it commands (SUMO's speed checks off), and SUMO reports the "
        "collisions. The car-following CAV is each world's own driver. An episode ends at "
        f"its first collision. The SI error is on the drivers' own steps.{ran}",
        "",
        table(doc),
        "",
        *words(doc),
        "",
        "![in SUMO](figures/sumo.png)",
        "",
    ]


def figure(doc: dict, path) -> None:
    """Per controller, the minimum gap of each episode in each world."""
    from jaxplatoon.figures import pyplot, save_figure

    plt = pyplot()
    if "skipped" in doc:
        fig, ax = plt.subplots(figsize=(6, 1.5))
        ax.text(0.5, 0.5, f"In SUMO: skipped ({doc['skipped']})", ha="center", va="center")
        ax.set_axis_off()
        save_figure(fig, path)
        plt.close(fig)
        return
    names = list(doc["rows"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 3.8), sharey=True)
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        eps = doc["rows"][name]["episodes"]
        x = np.arange(len(eps))
        for j, w in enumerate(_worlds(doc)):
            gaps = [min(e[w]["min_spacing"]) for e in eps.values()]
            ax.bar(x + 0.8 * j / len(_worlds(doc)), gaps, 0.8 / len(_worlds(doc)), label=w)
        ax.set_xticks(x + 0.3, list(eps), rotation=60, fontsize=7)
        ax.set_title(CONTROLLERS[name].label, fontsize=9)
        ax.axhline(0.0, color="k", lw=0.5)
    np.atleast_1d(axes)[0].set_ylabel("minimum gap (m)")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.suptitle("In SUMO: each episode's minimum gap, ours and among SUMO's drivers")
    save_figure(fig, path)
    plt.close(fig)
