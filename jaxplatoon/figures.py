"""Figures (PNG, matplotlib with the Agg backend), each written atomically."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from jaxplatoon.io import atomic_write_bytes


def _save(fig, path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(Path(path), buf.getvalue())


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def training_curve(rows: list[dict], path, title: str = "") -> None:
    """Mean episode return per update against environment steps (paper Fig. "training")."""
    plt = _plt()
    steps = np.array([r["env_steps"] for r in rows if r["episodes"] > 0])
    ret = np.array([r["mean_return"] for r in rows if r["episodes"] > 0])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, ret, marker=".", lw=1)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode return")
    ax.set_title(f"Training reward per episode {title}".strip())
    ax.grid(alpha=0.3)
    _save(fig, path)
    plt.close(fig)


LABELS = {
    "car_following": "car-following",
    "ppo": "PPO (no safety layer)",
    "safe_rl": "safe RL without SI",
    "safe_rl_si": "safe RL with SI",
}


def _mean_band(ax, x, ys, label):
    from jaxplatoon.analysis import mean_ci

    ys = np.asarray(ys, np.float64)
    ok = ~np.isnan(ys).any(axis=0)
    m, h = mean_ci(ys[:, ok])
    (line,) = ax.plot(np.asarray(x)[ok], m, lw=1.2, label=label)
    if not np.isnan(h).all():
        ax.fill_between(np.asarray(x)[ok], m - h, m + h, color=line.get_color(), alpha=0.2)


def reproduction_figures(out, *, curves, si, cases, regions, rc) -> list[str]:
    """Every figure of the paper from the reproduction's results; returns the file names.

    ``cases[controller][case]`` holds :func:`jaxplatoon.analysis.case_study` arrays with a
    leading seed axis (seed 0 is drawn); ``regions[controller][S1|S2]`` boolean maps
    (seeds, magnitudes, durations).
    """
    plt = _plt()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = []

    def save(fig, name):
        _save(fig, out / name)
        plt.close(fig)
        names.append(name)

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for name, c in curves.items():
        _mean_band(ax, c["episodes"], c["mean_return"], LABELS.get(name, name))
    ax.set_xlabel("training episodes (400 steps each)")
    ax.set_ylabel("reward per episode")
    ax.set_title(f"Training reward, mean and 95 % interval over {rc.seeds} seeds")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "training_reward.png")

    pos = si["positions"]
    followers = [p for p in pos if p > min(pos)][:2]
    fig, axes = plt.subplots(len(followers), 1, figsize=(7, 2.6 * len(followers)), sharex=True)
    for ax, veh in zip(np.atleast_1d(axes), followers, strict=True):
        j = pos.index(veh)
        t = np.arange(len(si["learned"]["trace_true"])) * 0.1
        ax.plot(t, np.asarray(si["learned"]["trace_true"])[:, j], "k", lw=1.5, label="true")
        ax.plot(t, np.asarray(si["learned"]["trace_pred"])[:, j], lw=1, label="learned SI")
        ax.plot(t, np.asarray(si["rls"]["trace_pred"])[:, j], "--", lw=1, label="RLS")
        ax.set_ylabel(f"vehicle {veh} accel. (m/s$^2$)")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].legend(ncol=3)
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    np.atleast_1d(axes)[0].set_title("Acceleration prediction on a held-out rollout")
    save(fig, "si_vs_rls.png")

    from matplotlib.colors import ListedColormap

    mags, durs = np.asarray(rc.magnitudes), np.asarray(rc.durations)
    for region, title in (("S1", "HDV 1 decelerates"), ("S2", "HDV 3 accelerates")):
        base = np.asarray(regions["ppo"][region][0], bool)
        layer = np.asarray(regions["safe_rl_si"][region][0], bool)
        img = np.where(base, 2, np.where(layer, 1, 0)).T  # durations on the vertical axis
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        ax.imshow(
            img,
            origin="lower",
            aspect="auto",
            cmap=ListedColormap(["white", "#9ecae1", "#08519c"]),
            vmin=0,
            vmax=2,
            extent=(mags[0], mags[-1], durs[0], durs[-1]),
            interpolation="nearest",
        )
        ax.set_xlabel("disturbance magnitude (m/s$^2$)")
        ax.set_ylabel("disturbance duration (s)")
        ax.set_title(f"Safety region, {title}\ndark: PPO; light: added by the safety layer")
        save(fig, f"safety_region_{region}.png")

    drawn = [c for c in ("car_following", "ppo", "safe_rl", "safe_rl_si") if c in cases]
    fig, ax = plt.subplots(figsize=(6.5, 3.5))
    for name in drawn:
        r = cases[name]["S1_hdv1_brakes"]
        ax.plot(r["t"][0], r["h_cav"][0], lw=1.2, label=LABELS[name])
    ax.axhline(0.0, color="r", ls=":", lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("CAV CBF $h_c = s_c - \\tau v_c$ (m)")
    ax.set_title("S1: HDV 1 brakes at -4 m/s$^2$")
    ax.legend()
    ax.grid(alpha=0.3)
    save(fig, "cbf_S1.png")

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    for ax, (case, title) in zip(
        axes, (("S2_hdv3_surges", "HDV 3 surges"), ("S2_hdv4_surges", "HDV 4 surges")), strict=True
    ):
        for name in drawn:
            r = cases[name][case]
            for j, ls in ((0, "-"), (1, "--")):
                ax.plot(
                    r["t"][0],
                    r["h_followers"][0][:, j],
                    ls,
                    lw=1,
                    label=f"{LABELS[name]}, veh. {3 + j}",
                )
        ax.axhline(0.0, color="r", ls=":", lw=1)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("follower CBF $h_j$ (m)")
        ax.set_title(f"S2: {title} at +1 m/s$^2$")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=6, ncol=2)
    save(fig, "cbf_S2.png")

    for case, title in (
        ("S1_hdv1_brakes", "S1, HDV 1 brakes"),
        ("S2_hdv3_surges", "S2, HDV 3 surges"),
        ("S2_hdv4_surges", "S2, HDV 4 surges"),
    ):
        fig, axes = plt.subplots(len(drawn), 3, figsize=(12, 2.4 * len(drawn)), squeeze=False)
        for row, name in zip(axes, drawn, strict=True):
            r = cases[name][case]
            t = r["t"][0]
            n = r["s"][0].shape[-1]
            cav = int(np.asarray(r["cav"]).flat[0])
            for i in range(n):  # one colour per vehicle in every panel
                kw = dict(lw=1.6 if i == cav else 1, color=f"C{i}")
                label = f"veh. {i}" + (" (CAV)" if i == cav else "")
                if i > 0:
                    row[0].plot(t, r["s"][0][:, i], **kw)
                row[1].plot(t, r["v"][0][:, i], label=label, **kw)
                row[2].plot(t[1:], r["a"][0][:, i], **kw)
            for lim in (-5.0, 5.0):
                row[2].axhline(lim, color="r", ls=":", lw=1)
            step = int(np.asarray(r["collision_step"])[0])
            status = "collision at %.1f s" % (step * 0.1) if step >= 0 else "no collision"
            row[0].set_ylabel(f"{LABELS[name]}\nspacing to leader (m)")
            row[1].set_ylabel("speed (m/s)")
            row[2].set_ylabel("accel. (m/s$^2$)")
            row[1].set_title(f"{title}: {LABELS[name]}, {status}", fontsize=9)
            for ax in row:
                ax.grid(alpha=0.3)
        for ax in axes[-1]:
            ax.set_xlabel("time (s)")
        axes[0][1].legend(fontsize=6, ncol=2)
        fig.tight_layout()
        save(fig, f"states_{case}.png")
    return names


def ablation_figure(doc: dict, path) -> None:
    """The coupling ablation (:mod:`jaxplatoon.ablation`): per variant, the training-scenario
    return against the layer's mean correction |u - mu| (mean and 95 % interval over
    seeds), filled where S2 is safe in both cases in at least the required share of seeds,
    with PPO's return per reward as horizontal lines."""
    from jaxplatoon.analysis import mean_ci

    plt = _plt()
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
    ax.set_xlabel("mean |u - mu| on the training scenario (m/s^2)")
    ax.set_ylabel("return on the training scenario")
    ax.set_title("Coupling ablation (filled: S2 safe in both cases)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3)
    _save(fig, path)
    plt.close(fig)
