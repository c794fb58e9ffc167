"""One controller's falsification report: the worst cases, the minimum-norm collisions,
the trace of the worst case, ``falsify.json`` / ``.md`` and the figure."""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon.config import require_one_cav
from jaxplatoon.falsify.min_norm import min_norm
from jaxplatoon.falsify.search import SEARCHERS, Problem, objectives, worst_case
from jaxplatoon.falsify.space import NORMS, Task, _part, decode, norms_of, overrides, task

MIN_NORM_WINDOW_S = 8.0  # s: the safety-region grid's longest window (analysis.REGION_DURATIONS)


def vehicle_name(i: int) -> str:
    return "head" if i == 0 else f"HDV {i}"


def describe_point(prob: Problem, y, t: Task) -> dict:
    """A point as plain numbers: the override profiles by vehicle, the initial
    perturbations, the drivers and the CAV's command where the space has them."""
    lay = prob.lay
    z = np.asarray(prob.to_z(jnp.asarray(y), t))
    acc = np.asarray(overrides(lay, jnp.asarray(z), t))
    on = np.asarray(t.vehicles)
    out = {
        "segment_s": prob.segment_s,
        "overrides": {
            vehicle_name(v): np.round(acc[i], 4).tolist()
            for i, v in enumerate(lay.vehicles)
            if on[i]
        },
    }
    linf, l2 = norms_of(lay, jnp.asarray(z), t, prob.segment_s)
    out["linf"], out["l2"] = float(linf), float(l2)
    for name in ("ds", "dv", "command"):
        part = _part(lay, z, name)
        if part is not None and (name == "command" or bool(t.perturb)):
            out[name] = np.round(part, 4).tolist()
    if "drivers" in lay.parts and bool(t.perturb):
        p, _, _ = decode(lay, jnp.asarray(z), t, prob.params, prob.platoon)
        out["drivers"] = {
            f: np.round(np.asarray(getattr(p.cf, f)), 4).tolist() for f in ("alpha", "beta", "s_go")
        }
    return out


@functools.lru_cache(maxsize=8)
def _jitted_case_study(prob: Problem):
    from jaxplatoon.analysis import case_study

    def run(z, t):
        policy, p, state = prob.setup(z, t)
        return case_study(policy, p, jax.random.key(0), prob.steps, state)

    return jax.jit(run)


def trace(prob: Problem, y, t: Task) -> dict:
    """The rollout of a point as the time series the trace figure draws
    (:func:`jaxplatoon.analysis.case_study`, from the point's initial state)."""
    z = prob.to_z(jnp.asarray(y), t)
    return jax.tree.map(np.asarray, _jitted_case_study(prob)(z, t))


def _first_collision(tr: dict, targets) -> tuple[int | None, int]:
    """The vehicle among ``targets`` whose spacing reaches 0 first, and the step."""
    s = tr["s"][1:]
    steps = [(int(np.argmax(s[:, i] <= 0)), i) for i in targets if (s[:, i] <= 0).any()]
    if not steps:
        return None, -1
    step, i = min(steps)
    return i, step


def trace_figure(tr: dict, path, title: str) -> None:
    """Spacing, speed, acceleration and the CBFs of one rollout, vehicle by vehicle."""
    from jaxplatoon.analysis import until_collision
    from jaxplatoon.figures import pyplot, save_figure

    plt = pyplot()
    tr = until_collision(tr)  # nothing is drawn after the first collision
    c, t = tr["cav"], tr["t"]
    n = tr["s"].shape[1]
    fig, axes = plt.subplots(4, 1, figsize=(7, 9), sharex=True)
    names = ["head"] + [("CAV" if i == c else f"HDV {i}") for i in range(1, n)]
    for i in range(1, n):
        axes[0].plot(t, tr["s"][:, i], lw=1.2 if i == c else 0.9, label=names[i])
    axes[0].axhline(0.0, color="k", lw=0.6)
    axes[0].set_ylabel("spacing (m)")
    for i in range(n):
        axes[1].plot(t, tr["v"][:, i], lw=1.2 if i == c else 0.9, label=names[i])
    axes[1].set_ylabel("speed (m/s)")
    for i in range(n):
        axes[2].plot(t[1:], tr["a"][:, i], lw=1.2 if i == c else 0.9, label=names[i])
    axes[2].plot(t[1:], tr["u_rl"], "k:", lw=0.8, label="CAV u_rl")
    axes[2].set_ylabel("acceleration (m/s^2)")
    axes[3].plot(t, tr["h_cav"], lw=1.2, label="h_c (CAV)")
    for j in range(tr["h_followers"].shape[1]):
        axes[3].plot(t, tr["h_followers"][:, j], lw=0.9, label=f"h_{c + 1 + j}")
    axes[3].axhline(0.0, color="k", lw=0.6)
    axes[3].set_ylabel("CBF h (m)")
    axes[3].set_xlabel("time (s)")
    if tr["collision_step"] >= 0:
        for ax in axes:
            ax.axvline(t[tr["collision_step"] + 1], color="r", lw=0.8, ls="--")
        title += f"; collision: {tr['collided']}"
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3, loc="best")
    axes[0].set_title(title)
    save_figure(fig, path)
    plt.close(fig)


def _cav_at_fault(prob: Problem, key, budget: int, radii: int, rounds: int) -> dict:
    """The smallest L-infinity override of the car ahead found that runs the CAV into it
    (its own gap, not a follower's): the braking at which a CAV-at-fault collision first
    appears, beside the barrier's assumed bound ``b_lead`` (for the robust barrier)."""
    p = prob.params
    lead = p.cav - 1
    if lead not in prob.lay.vehicles:
        return {"vehicle": vehicle_name(lead), "linf": None, "searched": False}
    col = min_norm(prob, key, vehicles=(lead,), norms=("linf",), targets=(p.cav,),
                   radii=radii, rounds=rounds, budget=budget)[lead]["linf"]  # fmt: skip
    return {
        "vehicle": vehicle_name(lead),
        "searched": True,
        "linf": None if col is None else col.norm,
        "barrier": p.barrier,
        "b_lead": float(p.b_lead) if p.barrier == "robust" else None,
    }


def falsify(
    prob: Problem,
    key,
    *,
    budget: int = 2048,
    searchers=SEARCHERS,
    min_norm_budget: int = 256,
    min_norm_radii: int = 12,
    min_norm_rounds: int = 3,
    min_norm_window_s: float | None = MIN_NORM_WINDOW_S,
    report=None,
) -> tuple[dict, dict]:
    """The worst case per objective by every searcher (:func:`worst_case`) and the
    minimum-norm collisions per disturbed vehicle (:func:`min_norm`, overrides lasting
    ``min_norm_window_s``, nominal drivers and initial state). Returns ``(result, traces)``:
    the JSON-ready report and the trace of the worst ``h_c`` case."""
    require_one_cav(prob.platoon, "the falsifier's report")
    t0 = time.perf_counter()
    k_worst, k_norm = jax.random.split(key)
    worst = worst_case(prob, k_worst, budget, searchers, report)
    tasks = objectives(prob)
    result = {
        "steps": prob.steps,
        "space": dataclasses.asdict(prob.space),
        "budget_per_objective": budget,
        "worst_case": {},
    }
    traces = {}
    for name, by in worst.items():
        best = min(by, key=lambda s: by[s]["value"])
        result["worst_case"][name] = {
            "by_searcher": {s: {k: r[k] for k in r if k != "y"} for s, r in by.items()},
            "best_searcher": best,
            "value": by[best]["value"],
            "disturbance": describe_point(prob, by[best]["y"], tasks[name]),
        }
        if name == "h_cav":
            traces[name] = trace(prob, by[best]["y"], tasks[name])
    norm_prob = dataclasses.replace(prob, space=prob.space.replace(window_s=min_norm_window_s))
    found = min_norm(
        norm_prob,
        k_norm,
        radii=min_norm_radii,
        rounds=min_norm_rounds,
        budget=min_norm_budget,
        report=report,
    )
    n, c = prob.params.n, prob.params.cav
    targets = tuple(range(c, n))
    result["min_norm"] = {
        "window_s": norm_prob.lay.segments * norm_prob.segment_s,
        "budget_per_ball": min_norm_budget,
        "targets": [vehicle_name(i) if i != c else "CAV" for i in targets],
        "by_vehicle": {},
    }
    for v, by in found.items():
        row = {}
        for nm, col in by.items():
            if col is None:
                row[nm] = None
                continue
            t = task(norm_prob.lay, n, targets=targets, vehicles=(v,), perturb=False, norm=nm)
            tr = trace(norm_prob, col.y, t)
            who, step = _first_collision(tr, targets)
            row[nm] = {
                "norm": col.norm,
                "radius": col.radius,
                "collided": None if who is None else ("CAV" if who == c else vehicle_name(who)),
                "step": step,
                "disturbance": describe_point(norm_prob, col.y, t),
            }
        result["min_norm"]["by_vehicle"][vehicle_name(v)] = row
    result["cav_at_fault"] = _cav_at_fault(
        norm_prob, jax.random.fold_in(k_norm, 1), min_norm_budget, min_norm_radii, min_norm_rounds
    )
    result["seconds"] = time.perf_counter() - t0
    return result, traces


def markdown(result: dict, title: str) -> str:
    """``falsify.md``: the worst case per objective and searcher, and the minimum-norm
    collisions."""
    from jaxplatoon.io import markdown_table

    searchers = list(next(iter(result["worst_case"].values()))["by_searcher"])
    rows = []
    for name, r in result["worst_case"].items():
        cells = [name]
        for s in searchers:
            b = r["by_searcher"][s]
            cells.append(f"{b['value']:.4g} ({100 * b['restart_share']:.0f} %)")
        cells.append(r["best_searcher"])
        rows.append(cells)
    mn = result["min_norm"]
    norm_rows = []
    for v, by in mn["by_vehicle"].items():
        cells = [v]
        for nm in NORMS:
            col = by.get(nm)
            cells.append(
                "none within the bounds"
                if col is None
                else f"{col['norm']:.3g} ({col['collided']}, step {col['step']})"
            )
        norm_rows.append(cells)
    space = result["space"]
    lines = [
        f"# Falsification: {title}",
        "",
        f"{result['steps']}-step episodes. Search space: overrides of "
        f"{'every vehicle but the CAV' if space['vehicles'] is None else space['vehicles']} "
        f"in [{space['accel'][0]:g}, {space['accel'][1]:g}] m/s^2, {space['segment_s']:g}-s "
        f"segments; initial perturbations up to {space['init_spacing']:g} m and "
        f"{space['init_speed']:g} m/s; drivers {'searched' if space['drivers'] else 'nominal'}.",
        f"Each searcher had {result['budget_per_objective']} episodes per objective "
        f"({result['seconds']:.0f} s in all, compilation included).",
        "",
        "## Worst case per objective (minimum over the episode, m)",
        "",
        "Each cell: the lowest value found (the share of restarts that reached <= 0). The "
        "episode ends at its first collision, so a spacing below 0 is how deep that "
        "collision goes in one step (dt times the closing speed).",
        "",
        markdown_table(["objective", *searchers, "best"], rows),
        "",
        "## Minimum-norm collisions",
        "",
        f"The smallest override of one vehicle found that makes a spacing of "
        f"{', '.join(mn['targets'])} reach 0; overrides last {mn['window_s']:g} s, then the "
        f"driver follows its model; nominal drivers and initial state. L-infinity in m/s^2, "
        f"L2 = sqrt(sum a^2 dt) in m/s^1.5. An upper bound on the true minimum "
        f"({mn['budget_per_ball']} gradient episodes per ball).",
        "",
        markdown_table(["disturbed vehicle", "L-infinity", "L2"], norm_rows),
        "",
        *_cav_at_fault_lines(result.get("cav_at_fault")),
    ]
    return "\n".join(lines)


def _cav_at_fault_lines(r: dict | None) -> list[str]:
    if not r or not r["searched"]:
        return []
    bound = f" (the robust barrier assumes at most {r['b_lead']:g})" if r["b_lead"] else ""
    found = "none within the bounds" if r["linf"] is None else f"{r['linf']:.3g} m/s^2"
    return [
        f"The smallest override of {r['vehicle']} found that runs the CAV into it (its own "
        f"gap, L-infinity): {found}{bound}.",
        "",
    ]


def write(result: dict, traces: dict, out, title: str) -> None:
    """``falsify.json``, ``falsify.md`` and ``falsify_worst_case.png`` into ``out``."""
    import json
    from pathlib import Path

    from jaxplatoon.io import atomic_write_text

    out = Path(out)
    atomic_write_text(out / "falsify.json", json.dumps(result, indent=2))
    atomic_write_text(out / "falsify.md", markdown(result, title))
    if "h_cav" in traces:
        v = result["worst_case"]["h_cav"]["value"]
        trace_figure(
            traces["h_cav"], out / "falsify_worst_case.png", f"{title}: worst h_c {v:.3g} m"
        )
