"""The reproduction's figures (``results/figures/``): every figure of the paper, and the
coupling ablation's. Each figure is its own function; :func:`reproduction_figures` draws
them all."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxplatoon.analysis import mean_ci
from jaxplatoon.figures import LABELS, mean_band, pyplot, save_figure

DRAWN = ("car_following", "ppo", "safe_rl", "safe_rl_si")  # in the case figures
S2_CASES = (("S2_hdv3_surges", "HDV 3 surges"), ("S2_hdv4_surges", "HDV 4 surges"))


def training_reward(plt, curves, seeds: int):
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for name, c in curves.items():
        mean_band(ax, c["episodes"], c["mean_return"], LABELS.get(name, name))
    ax.set_xlabel("training episodes (400 steps each)")
    ax.set_ylabel("reward per episode")
    ax.set_title(f"Training reward, mean and 95 % interval over {seeds} seeds")
    ax.legend()
    ax.grid(alpha=0.3)
    return fig


def si_vs_rls(plt, si, dt: float = 0.1):
    pos = si["positions"]
    followers = [p for p in pos if p > min(pos)][:2]
    fig, axes = plt.subplots(len(followers), 1, figsize=(7, 2.6 * len(followers)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, veh in zip(axes, followers, strict=True):
        j = pos.index(veh)
        t = np.arange(len(si["learned"]["trace_true"])) * dt
        ax.plot(t, np.asarray(si["learned"]["trace_true"])[:, j], "k", lw=1.5, label="true")
        ax.plot(t, np.asarray(si["learned"]["trace_pred"])[:, j], lw=1, label="learned SI")
        ax.plot(t, np.asarray(si["rls"]["trace_pred"])[:, j], "--", lw=1, label="RLS")
        ax.set_ylabel(f"vehicle {veh} accel. (m/s$^2$)")
        ax.grid(alpha=0.3)
    axes[0].legend(ncol=3)
    axes[-1].set_xlabel("time (s)")
    axes[0].set_title("Acceleration prediction on a held-out rollout")
    return fig


def safety_region(plt, regions, region: str, title: str, magnitudes, durations):
    from matplotlib.colors import ListedColormap

    mags, durs = np.asarray(magnitudes), np.asarray(durations)
    base = np.asarray(regions["ppo"][region][0], bool)
    layer = np.asarray(regions["safe_rl_si"][region][0], bool)
    img = np.where(base, 2, np.where(layer, 1, 0)).T  # durations on the vertical axis
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    ax.imshow(
        img, origin="lower", aspect="auto",
        cmap=ListedColormap(["white", "#9ecae1", "#08519c"]), vmin=0, vmax=2,
        extent=(mags[0], mags[-1], durs[0], durs[-1]), interpolation="nearest",
    )  # fmt: skip
    ax.set_xlabel("disturbance magnitude (m/s$^2$)")
    ax.set_ylabel("disturbance duration (s)")
    ax.set_title(f"Safety region, {title}\ndark: PPO; light: added by the safety layer")
    return fig


def cbf_s1(plt, cases, drawn):
    fig, ax = plt.subplots(figsize=(6.5, 3.5))
    for name in drawn:
        r = _seed0(cases[name]["S1_hdv1_brakes"])
        ax.plot(r["t"], r["h_cav"], lw=1.2, label=LABELS[name])
    ax.axhline(0.0, color="r", ls=":", lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("CAV CBF $h_c = s_c - \\tau v_c$ (m)")
    ax.set_title("S1: HDV 1 brakes at -4 m/s$^2$")
    ax.legend()
    ax.grid(alpha=0.3)
    return fig


def cbf_s2(plt, cases, drawn):
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    for ax, (case, title) in zip(axes, S2_CASES, strict=True):
        for name in drawn:
            r = _seed0(cases[name][case])
            first = int(r["cav"]) + 1
            for j, ls in ((0, "-"), (1, "--")):
                label = f"{LABELS[name]}, veh. {first + j}"
                ax.plot(r["t"], r["h_followers"][:, j], ls, lw=1, label=label)
        ax.axhline(0.0, color="r", ls=":", lw=1)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("follower CBF $h_j$ (m)")
        ax.set_title(f"S2: {title} at +1 m/s$^2$")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=6, ncol=2)
    return fig


def _seed0(r: dict) -> dict:
    """Seed 0 of a case's results, ending at its first collision
    (:func:`jaxplatoon.analysis.until_collision`)."""
    from jaxplatoon.analysis import until_collision

    return until_collision({k: np.asarray(v)[0] for k, v in r.items()})


def _state_row(row, r, name: str, title: str, limits, dt: float) -> None:
    """One controller's spacing, speed and acceleration panels in a case (seed 0), up to
    its first collision."""
    r = _seed0(r)
    t = r["t"]
    cav = int(r["cav"])
    for i in range(r["s"].shape[-1]):  # one colour per vehicle in every panel
        kw = dict(lw=1.6 if i == cav else 1, color=f"C{i}")
        label = f"veh. {i}" + (" (CAV)" if i == cav else "")
        if i > 0:
            row[0].plot(t, r["s"][:, i], **kw)
        row[1].plot(t, r["v"][:, i], label=label, **kw)
        row[2].plot(t[1:], r["a"][:, i], **kw)
    for lim in limits:
        row[2].axhline(lim, color="r", ls=":", lw=1)
    step = int(r["collision_step"])
    status = f"{r['collided']} at {(step + 1) * dt:.1f} s" if step >= 0 else "no collision"
    row[0].set_ylabel(f"{LABELS[name]}\nspacing to leader (m)")
    row[1].set_ylabel("speed (m/s)")
    row[2].set_ylabel("accel. (m/s$^2$)")
    row[1].set_title(f"{title}: {LABELS[name]}, {status}", fontsize=9)
    for ax in row:
        ax.grid(alpha=0.3)


def states(plt, cases, drawn, case: str, title: str, limits, dt: float):
    fig, axes = plt.subplots(len(drawn), 3, figsize=(12, 2.4 * len(drawn)), squeeze=False)
    for row, name in zip(axes, drawn, strict=True):
        _state_row(row, cases[name][case], name, title, limits, dt)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0][1].legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return fig


def reproduction_figures(out, *, curves, si, cases, regions, rc) -> list[str]:
    """Every figure of the paper from the reproduction's results; returns the file names.

    ``cases[controller][case]`` holds :func:`jaxplatoon.analysis.case_study` arrays with a
    leading seed axis (seed 0 is drawn); ``regions[controller][S1|S2]`` boolean maps
    (seeds, magnitudes, durations).
    """
    plt = pyplot()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pc = rc.train.platoon
    drawn = [c for c in DRAWN if c in cases]
    figures = {
        "training_reward.png": lambda: training_reward(plt, curves, rc.seeds),
        "si_vs_rls.png": lambda: si_vs_rls(plt, si, pc.dt),
        **{
            f"safety_region_{region}.png": (
                lambda region=region, title=title: safety_region(
                    plt, regions, region, title, rc.magnitudes, rc.durations
                )
            )
            for region, title in (("S1", "HDV 1 decelerates"), ("S2", "HDV 3 accelerates"))
        },
        "cbf_S1.png": lambda: cbf_s1(plt, cases, drawn),
        "cbf_S2.png": lambda: cbf_s2(plt, cases, drawn),
        **{
            f"states_{case}.png": (
                lambda case=case, title=title: states(
                    plt, cases, drawn, case, title, (pc.a_min, pc.a_max), pc.dt
                )
            )
            for case, title in (
                ("S1_hdv1_brakes", "S1, HDV 1 brakes"),
                *((c, f"S2, {t}") for c, t in S2_CASES),
            )
        },
    }
    for name, draw in figures.items():
        fig = draw()
        save_figure(fig, out / name)
        plt.close(fig)
    return list(figures)


def ablation_figure(doc: dict, path) -> None:
    """The coupling ablation (:mod:`jaxplatoon.paper.ablation`): per variant, the training-scenario
    return against the layer's mean correction |u - mu| (mean and 95 % interval over
    seeds), filled where S2 is safe in both cases in at least the required share of seeds,
    with PPO's return per reward as horizontal lines."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9.5, 4.5))
    markers = {
        "consistent": "o",
        "authors": "s",
        "mean_penalty": "^",
        "mean_penalty_actor": "v",
        "reward_penalty": "D",
    }
    colors = {}
    for r in doc["variants"].values():
        v = r["variant"]
        x, xh = mean_ci(r["correction"])
        y, yh = mean_ci(r["return"])
        key = f"{v['controller']} / {v['reward']} reward"
        color = colors.setdefault(key, f"C{len(colors)}")
        safe = r["verdict"]["S2 safe (both cases)"]
        ax.errorbar(x, y, xerr=np.nan_to_num(xh), yerr=np.nan_to_num(yh), color=color, alpha=0.5)
        ax.scatter(
            [x], [y], marker=markers[v["coupling"]], s=60, edgecolors=color, linewidths=1.5,
            facecolors=color if safe else "white", zorder=3,
        )  # fmt: skip
        w = v.get("weight")
        if w is not None:
            ax.annotate(f"{w:g}", (x, y), textcoords="offset points", xytext=(5, 4), fontsize=7)
    for i, (name, p) in enumerate(doc["ppo"].items()):
        ax.axhline(np.mean(p["return"]), color="gray", ls=("--", ":")[i % 2], lw=1, label=name)
    for key, color in colors.items():
        ax.plot([], [], color=color, label=key)
    for c, m in markers.items():
        ax.scatter([], [], marker=m, color="k", facecolors="white", label=c)
    ax.set_xscale("symlog", linthresh=0.1)
    xlabel = "mean |u - mu| on the training scenario (m/s^2)"
    _finish_return_plot(
        plt, fig, ax, path, xlabel, "Coupling ablation (filled: S2 safe in both cases)"
    )


def _finish_return_plot(plt, fig, ax, path, xlabel: str, title: str) -> None:
    """Label a plot of the training-scenario return against ``xlabel``, legend outside,
    and save it."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel("return on the training scenario")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    save_figure(fig, path)
    plt.close(fig)


def baselines_figure(doc: dict, path) -> None:
    """ "Against shielding and constrained RL" (:mod:`jaxplatoon.paper.baselines`): return
    against episode cost on the training scenario, mean and 95 % interval over seeds, per
    learner (filled: it never collides in the cases)."""
    from jaxplatoon.paper.baselines import case_collisions

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.4))
    for i, (name, r) in enumerate(doc["rows"].items()):
        (x, xh), (y, yh) = mean_ci(r["cost"]), mean_ci(r["return"])
        color = f"C{i}"
        ax.errorbar(x, y, xerr=np.nan_to_num(xh), yerr=np.nan_to_num(yh), color=color, alpha=0.5)
        face = color if case_collisions(r) == 0 else "white"
        ax.scatter([x], [y], s=70, edgecolors=color, facecolors=face, linewidths=1.5,
                   label=LABELS.get(name, name), zorder=3)  # fmt: skip
    xlabel = "episode cost on the training scenario (barrier violations + collisions)"
    title = "Against shielding and constrained RL (filled: no case collision)"
    _finish_return_plot(plt, fig, ax, path, xlabel, title)


def robust_figure(doc: dict, path) -> None:
    """ "Robust to the car ahead" (:mod:`jaxplatoon.paper.robust`): per controller and
    barrier, the training-scenario return (mean and 95 % interval over seeds) against each
    safety region's share of cells with no collision (filled) and with the CAV not at
    fault (open)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    markers = {"safe_rl": "o", "safe_rl_si": "D"}
    colors: dict = {}
    for ax, region in zip(axes, ("S1", "S2"), strict=True):
        for r in doc["rows"].values():
            b = r["barrier"]
            label = "paper" if b["barrier"] == "paper" else f"robust, b_lead {b['b_lead']:g}"
            color = colors.setdefault(label, f"C{len(colors)}")
            y, yh = mean_ci(r["return"])
            reg = r["regions"][region]
            for key, face in (("safe_cells", color), ("cav_not_at_fault_cells", "white")):
                x, xh = mean_ci(100.0 * np.asarray(reg[key], np.float64) / reg["cells"])
                ax.errorbar(x, y, xerr=np.nan_to_num(xh), yerr=np.nan_to_num(yh),
                            color=color, alpha=0.4)  # fmt: skip
                ax.scatter([x], [y], marker=markers[r["controller"]], s=60, edgecolors=color,
                           facecolors=face, linewidths=1.5, zorder=3)  # fmt: skip
        ax.set_xlabel(f"{region} region, % of cells: no collision (filled), CAV not at fault")
        ax.grid(alpha=0.3)
    for label, color in colors.items():
        axes[1].plot([], [], color=color, label=label)
    for c, m in markers.items():
        axes[1].scatter([], [], marker=m, color="k", label=c)
    axes[0].set_ylabel("return on the training scenario")
    fig.suptitle("Robust to the car ahead")
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    save_figure(fig, path)
    plt.close(fig)
