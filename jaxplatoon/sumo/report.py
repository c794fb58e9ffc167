"""A controller in SUMO beside our simulator: both episodes, their table, figure and files.

:func:`compare_worlds` runs one controller through one scenario in our simulator and then
in SUMO among its drivers (:mod:`jaxplatoon.sumo.drive`); :func:`write` puts into a folder

- ``sumo.json``: both worlds' metrics, the scenario, the drivers, the versions;
- ``sumo.md``: the table (collisions by responsibility, minimum gaps, the minimum of h_c and
  its steps below 0, the layer's activity, the SI error, string stability, the return);
- ``sumo.png``: gaps, speeds and h_c over time, SUMO's beside ours;
- ``trajectories.npz``: both worlds' gaps, speeds and the CAV's commands.

Every file is computed before any is written, and each is written atomically: a SUMO
error mid-run leaves nothing behind.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import collisions
from jaxplatoon.barriers import barrier_values
from jaxplatoon.io import atomic_write, atomic_write_text, format_cell, markdown_table
from jaxplatoon.sumo import drive
from jaxplatoon.sumo.world import sumo_version

COLUMNS = ("world", "steps", "collision", "min gap (m)", "min h_c (m)", "h_c < 0 steps",
           "layer acts", "SI error (m²/s⁴)", "string stability", "return")  # fmt: skip


def compare_worlds(agent, platoon, scenario, drivers, key, seed=0, step_method="euler") -> dict:
    """Both episodes of ``agent`` (:class:`~jaxplatoon.sumo.drive.Agent`) in ``scenario``:
    ``{"ours": episode, "sumo": episode}``, each a dict of the arrays ``s``, ``v``, ``u``,
    ``extras`` and its ``metrics`` (:func:`~jaxplatoon.sumo.drive.score`)."""
    params = drive.scenario_params(platoon, scenario)
    steps = params.episode_steps
    S, V, ex, err, v_head, overrides = drive.run_ours(agent, params, steps, key)
    S2, V2, ex2, err2, reported = drive.run_sumo(
        agent, params, platoon, drivers, v_head, overrides, seed, step_method
    )
    out = {}
    for world, (s, v, e, r) in {"ours": (S, V, ex, err), "sumo": (S2, V2, ex2, err2)}.items():
        m = drive.score(s, v, e, r, overrides[0], params)
        out[world] = {"s": s, "v": v, "extras": e, "metrics": m}
    out["sumo"]["metrics"]["sumo_reported"] = [
        {"step": t, "collider": collisions.vehicle_name(a, platoon.cavs or platoon.cav),
         "victim": collisions.vehicle_name(b, platoon.cavs or platoon.cav)}
        for t, a, b in reported
    ]  # fmt: skip
    return out


def _row(world: str, m: dict, cav) -> dict:
    """One world's row; with several CAVs (``cav`` a tuple) the smallest barrier, the
    steps below 0 summed and the return per CAV averaged over the CAVs."""
    return {
        "world": world,
        "steps": m["steps"],
        "collision": collisions.describe(np.asarray(m["collision_by"]), cav) or "none",
        "min gap (m)": min(m["min_spacing"]),
        "min h_c (m)": float(np.min(m["min_h_cav"])),
        "h_c < 0 steps": int(np.sum(m["steps_h_negative"])),
        "layer acts": m.get("layer_acts", "-"),
        "SI error (m²/s⁴)": m["si_mse"],
        "string stability": m["string_stability"],
        "return": float(np.mean(m["return"])),
    }


def table(result: dict, platoon, drivers: str) -> str:
    """The markdown table of :func:`compare_worlds`'s result."""
    ours = f"ours ({platoon.model.upper()} drivers)"
    cav = platoon.cavs or platoon.cav
    rows = [
        _row(ours, result["ours"]["metrics"], cav),
        _row(f"SUMO ({drivers} drivers)", result["sumo"]["metrics"], cav),
    ]
    return markdown_table(COLUMNS, rows, format_cell)


def _color(i: int, cav) -> str:
    """The CAV red (C3; every CAV, ``cav`` a tuple), the others the rest of the cycle."""
    others = [c for c in range(10) if c != 3]
    return "C3" if i in np.atleast_1d(cav) else f"C{others[i % len(others)]}"


def figure(result: dict, platoon, title: str, path) -> None:
    """Gaps, speeds and h_c over time: SUMO's solid, ours dashed."""
    from jaxplatoon.figures import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    params = drive.scenario_params(platoon, "training")
    h_cav = jax.vmap(lambda s, v: barrier_values(s, v, params)[0])  # every CAV's
    cav = platoon.cavs or platoon.cav
    for world, style in (("sumo", "-"), ("ours", "--")):
        ep = result[world]
        t = np.arange(len(ep["s"])) * platoon.dt
        for i in range(1, platoon.n):
            label = f"{collisions.vehicle_name(i, cav)} ({world})"
            axes[0].plot(t, ep["s"][:, i], style, color=_color(i, cav), label=label, lw=1)
        for i in range(platoon.n):
            axes[1].plot(t, ep["v"][:, i], style, color=_color(i, cav), lw=1)
        h = np.asarray(h_cav(jnp.asarray(ep["s"]), jnp.asarray(ep["v"])))
        for j, column in enumerate(h.reshape(len(t), -1).T):
            axes[2].plot(t, column, style, color="C3", label=None if j else world)
    axes[0].set_ylabel("gap (m)")
    axes[1].set_ylabel("speed (m/s)")
    axes[2].set_ylabel("CAV barrier h_c (m)")
    axes[2].axhline(0.0, color="k", lw=0.5)
    axes[2].set_xlabel("time (s)")
    axes[0].legend(fontsize=6, ncol=2)
    axes[2].legend(fontsize=8)
    axes[0].set_title(title)
    save_figure(fig, path)
    plt.close(fig)


def write(out, result: dict, platoon, meta: dict) -> None:
    """``sumo.json``, ``sumo.md``, ``sumo.png`` and ``trajectories.npz`` in ``out``."""
    out = Path(out)
    title = f"{meta['controller']} in {meta['scenario']}: SUMO ({meta['drivers']}) vs ours"
    md = f"# {title}\n\n{table(result, platoon, meta['drivers'])}\n"
    data = {
        **meta,
        "sumo_version": sumo_version(),
        **{w: result[w]["metrics"] for w in ("ours", "sumo")},
    }
    arrays = {f"{w}_{k}": result[w][k] for w in ("ours", "sumo") for k in ("s", "v")}
    for w in ("ours", "sumo"):
        if "u_safe" in result[w]["extras"]:
            arrays[f"{w}_u_safe"] = result[w]["extras"]["u_safe"]

    def npz(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    out.mkdir(parents=True, exist_ok=True)
    figure(result, platoon, title, out / "sumo.png")
    atomic_write(out / "trajectories.npz", npz)
    atomic_write_text(out / "sumo.json", json.dumps(data, indent=2))
    atomic_write_text(out / "sumo.md", md)
