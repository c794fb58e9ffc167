"""Animations of rollouts: the platoon on a road, frame by frame (``python -m jaxplatoon
animate``, :func:`animate`), and the single frame the Gymnasium adapter's ``render()``
draws (:func:`frame_image`).

A frame shows one platoon per row, several controllers on the same scenario one above the
other:

- the road, in a frame moving at the equilibrium speed v* (a vehicle drawn standing still
  drives at v*; lane marks pass at the platoon's true speed); the head in grey, the HDVs
  in blue, the CAV in red (every CAV, each with its own arrows and barrier, in a platoon
  of several: a longer platoon gets a longer road); each gap labelled with its spacing
  (red once it closes);
- the CAV's executed acceleration u as an arrow, with the policy's request u_rl beside it
  (dashed) and the CAV outlined in orange while the safety layer moves it (|u - u_rl| >
  :data:`ACTS`);
- the CBF values, h_c of the CAV's barrier (``s_c - tau v_c`` for the paper's) and the
  reduced-order h_j of each follower, as bars (green >= 0, red < 0) and as time series
  up to the frame;
- a rollout ends at its first collision, its last frame marked with who ran into whom
  (a row that ended holds that frame while the others go on).

The numbers of a frame are a :class:`Scene` (pure numpy, tested on its own); drawing
only reads them. Files are GIF (pillow) or MP4 (ffmpeg, where it is on the PATH), written
atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxplatoon.io import atomic_write

VEHICLE_LENGTH = 4.5  # m, as drawn (the model's spacing is the gap between bumpers)
ACTS = 0.01  # m/s^2: the layer counts as acting above this correction
LANE_MARK = 12.0  # m between lane marks (3 m dash, 9 m gap)
ARROW = 8.0  # m of arrow per m/s^2
COLORS = {"head": "0.45", "HDV": "tab:blue", "CAV": "tab:red"}
LAYER_COLOR = "tab:orange"


class Scene(NamedTuple):
    """The numbers of one frame of one platoon (vehicle axis first)."""

    t: float  # s
    front: np.ndarray  # (n,) front bumpers, m, in the frame moving at v*
    v: np.ndarray  # (n,) m/s
    s: np.ndarray  # (n,) spacings, m (s[0], the head's, unused)
    roles: tuple  # (n,) "head", "HDV" or "CAV"
    names: tuple  # (n,) "head", "HDV 1", "CAV", ...
    h: dict  # {"h_c": ..., "h_3": ...}: the CBF values, m
    u: float | np.ndarray | None  # the CAV's executed acceleration, m/s^2 (one per CAV)
    u_rl: float | np.ndarray | None  # the policy's request before the safety layer, m/s^2
    road: float  # m the head has driven (places the lane marks)
    crash: str | None = None  # who ran into whom, on a rollout's last (collision) frame

    @property
    def acting(self) -> np.ndarray:
        """(k,) bool: where the safety layer moves each CAV's command."""
        if self.u is None or self.u_rl is None:
            return np.zeros(self.roles.count("CAV"), bool)
        return np.abs(np.ravel(self.u) - np.ravel(self.u_rl)) > ACTS

    @property
    def layer_acts(self) -> bool:
        return bool(np.any(self.acting))

    @property
    def collided(self) -> bool:
        return bool(np.any(self.s[1:] <= 0.0))


def roles(n: int, cav) -> tuple[tuple, tuple]:
    """``(roles, names)`` of a platoon of ``n`` with the CAV at ``cav`` (or the CAVs, a
    tuple: each named ``CAV i``)."""
    from jaxplatoon.collisions import vehicle_name

    cavs = (cav,) if isinstance(cav, int) else tuple(cav)
    role = tuple("head" if i == 0 else "CAV" if i in cavs else "HDV" for i in range(n))
    return role, tuple(vehicle_name(i, cav) for i in range(n))


def cbf_names(n: int, cav) -> tuple:
    """The CBF values' names: ``h_c`` and each follower's ``h_j``; several CAVs: each
    CAV's ``h_c<i>``, then every CAV's followers' (:func:`jaxplatoon.barriers.barrier_values`)."""
    if isinstance(cav, int):
        return ("h_c", *(f"h_{j}" for j in range(cav + 1, n)))
    from jaxplatoon.config import sub_platoon_spans

    followers = [j for first, e in sub_platoon_spans(n, cav) for j in range(first + 2, e)]
    return (*(f"h_c{c}" for c in cav), *(f"h_{j}" for j in followers))


def scene(s, v, cav: int, tau: float, *, t=0.0, head=0.0, road=0.0, u=None, u_rl=None,
          h=None, crash=None) -> Scene:  # fmt: skip
    """One frame from a state: spacings ``s`` and speeds ``v`` (n,), the head's front
    bumper at ``head`` m in the moving frame and ``road`` m driven; ``h`` the CBF values
    (h_c, then each follower's; default the paper's at ``tau``), ``crash`` who ran into
    whom on a collision frame."""
    from jaxplatoon.cbf import cbf_values

    s, v = np.asarray(s, np.float64), np.asarray(v, np.float64)
    gaps = np.concatenate([[0.0], np.cumsum(s[1:] + VEHICLE_LENGTH)])
    if h is None:
        h_c, h_f = (np.asarray(x, np.float64) for x in cbf_values(s, v, cav, tau))
        h = np.concatenate([[h_c], h_f])
    values = np.asarray(h, np.float64)
    role, names = roles(len(s), cav)
    u, u_rl = (None if x is None else float(x) if np.ndim(x) == 0 else np.asarray(x, float)
               for x in (u, u_rl))  # fmt: skip
    return Scene(float(t), head - gaps, v, s, role, names,
                 dict(zip(cbf_names(len(s), cav), values.tolist(), strict=True)),
                 u, u_rl, float(road), crash)  # fmt: skip


def scenes(study: dict, tau: float, v_star: float) -> list[Scene]:
    """Every frame of a :func:`jaxplatoon.analysis.case_study` (T + 1 states) up to its
    first collision (:func:`jaxplatoon.analysis.until_collision`; the last frame marked
    with who ran into whom): the head placed by integrating its speed, relative to a
    frame moving at ``v_star``; the CBF values the study's (its barrier's)."""
    from jaxplatoon.analysis import until_collision

    study = until_collision(study)
    t = np.asarray(study["t"], np.float64)
    v0 = np.asarray(study["v"], np.float64)[:, 0]
    dt = t[1] - t[0] if len(t) > 1 else 0.1
    road = np.concatenate([[0.0], np.cumsum(v0[:-1] * dt)])
    head = road - v_star * t
    u, u_rl = np.asarray(study["u"]), np.asarray(study["u_rl"])
    cav = np.asarray(study["cav"])  # the CAV's index, or the CAVs' (several)
    cav = int(cav) if cav.ndim == 0 else tuple(cav.tolist())
    h_cav = np.asarray(study["h_cav"])
    h = np.concatenate([h_cav[:, None] if h_cav.ndim == 1 else h_cav, study["h_followers"]], 1)
    out = []
    for i in range(len(t)):
        k = min(i, len(u) - 1)  # the command taken from state i (the last state: the last)
        crash = study["collided"] if i == len(t) - 1 else None
        out.append(scene(study["s"][i], study["v"][i], cav, tau, t=t[i], head=head[i],
                         road=road[i], u=u[k], u_rl=u_rl[k], h=h[i], crash=crash))  # fmt: skip
    return out


class Limits(NamedTuple):
    """Axis ranges shared by every frame (and every row) of an animation."""

    x: tuple
    h: tuple
    t: tuple


def limits(rows: list[list[Scene]]) -> Limits:
    fronts = np.concatenate([np.stack([sc.front for sc in r]).ravel() for r in rows])
    hs = np.array([x for r in rows for sc in r for x in sc.h.values()])
    ts = [sc.t for r in rows for sc in r]
    lo, hi = fronts.min() - VEHICLE_LENGTH - 6.0, fronts.max() + 10.0
    h_lo, h_hi = min(hs.min(), 0.0), max(hs.max(), 1.0)
    pad = 0.08 * (h_hi - h_lo)
    return Limits((lo, hi), (h_lo - pad, h_hi + pad), (min(ts), max(ts)))


class View:
    """One platoon's panels for the frames ``row``: the road (``road``), the CBF bars
    (``bars``) and, in an animation, the CBF values over time (``history``). The artists
    and the time series are made once; :meth:`show` moves the artists, which is what
    makes a frame cheap to draw."""

    def __init__(self, road, bars, history, row: list[Scene], lim: Limits, title: str = ""):
        from matplotlib.patches import Rectangle

        self.row, self.lim, self.title = row, lim, title
        first = row[0]
        n = len(first.front)
        road.set_xlim(*lim.x)
        road.set_ylim(-1.6, 3.3)
        road.set_yticks([])
        road.tick_params(labelsize=6)
        road.set_xlabel("m, in a frame moving at v* (speeds in m/s under the vehicles)",
                        fontsize=6)  # fmt: skip
        road.add_patch(Rectangle((lim.x[0], -0.35), lim.x[1] - lim.x[0], 1.7, color="0.92",
                                 zorder=0))  # fmt: skip
        (self.marks,) = road.plot([], [], color="white", lw=2, zorder=1)
        self.boxes = [
            road.add_patch(Rectangle((0, 0), VEHICLE_LENGTH, 1.0, zorder=3,
                                     facecolor=COLORS[first.roles[i]], edgecolor="k", lw=0.5))
            for i in range(n)
        ]  # fmt: skip
        self.names = [
            road.text(0, 1.15, first.names[i], ha="center", fontsize=7,
                      weight="bold" if first.roles[i] == "CAV" else None)
            for i in range(n)
        ]  # fmt: skip
        self.speeds = [road.text(0, -0.75, "", ha="center", fontsize=6) for _ in range(n)]
        self.gaps = [road.text(0, 0.35, "", ha="center", fontsize=6) for _ in range(n)]
        self.cavs = [i for i, r in enumerate(first.roles) if r == "CAV"]
        self.arrows = [_arrows(road) for _ in self.cavs]  # per CAV: (u line, head, u_rl ...)
        self.said = road.text(lim.x[0] + 1, 2.75, "", fontsize=7)
        self.head = road.set_title("", fontsize=8, loc="left")
        self.bar_rects = None
        if bars is not None:
            names = list(first.h)
            self.bar_rects = bars.barh(names, np.zeros(len(names)))
            bars.axvline(0, color="k", lw=0.8)
            bars.set_xlim(*lim.h)
            bars.invert_yaxis()
            bars.tick_params(labelsize=6)
            bars.set_title("CBF values (m)", fontsize=7)
        self.lines = None
        if history is not None:
            history.axhline(0, color="k", lw=0.6)
            history.set_xlim(*lim.t)
            history.set_ylim(*lim.h)
            history.tick_params(labelsize=6)
            history.set_xlabel("t (s)", fontsize=6)
            self.t = np.array([x.t for x in row])
            self.h = {name: np.array([x.h[name] for x in row]) for name in first.h}
            self.acting = np.array([x.layer_acts for x in row])
            self.lines = {name: history.plot([], [], lw=1.1, label=name)[0] for name in first.h}
            for name, line in self.lines.items():  # the whole series, faint (not moved)
                history.plot(self.t, self.h[name], lw=0.6, alpha=0.25, color=line.get_color())
            (self.acts,) = history.plot([], [], color=LAYER_COLOR, lw=4,
                                        solid_capstyle="butt", label="layer acts")  # fmt: skip
            self.cursor = history.axvline(lim.t[0], color="0.3", lw=0.6)
            history.legend(fontsize=5, loc="upper right", ncol=4)

    def artists(self) -> list:
        """What :meth:`show` moves, in drawing order."""
        out = [self.marks, *self.boxes, *self.names, *self.speeds, *self.gaps[1:]]
        out += [a for arrows in self.arrows for a in arrows] + [self.said, self.head]
        out += list(self.bar_rects or ())
        if self.lines is not None:
            out += [*self.lines.values(), self.acts, self.cursor]
        return out

    def show(self, i: int) -> None:
        """Draw frame ``i`` of the row (the time series up to it)."""
        sc = self.row[i]
        lo, hi = self.lim.x
        # lane marks stand at multiples of LANE_MARK on the road: in the moving frame,
        # where the head (driven ``road`` m) is drawn at front[0], at k L + front[0] - road
        first = np.floor(lo / LANE_MARK) * LANE_MARK - LANE_MARK
        starts = np.arange(first, hi + LANE_MARK, LANE_MARK) + (sc.front[0] - sc.road) % LANE_MARK
        xs = np.stack([starts, starts + 3.0, np.full_like(starts, np.nan)], 1).ravel()
        self.marks.set_data(xs, np.where(np.isnan(xs), np.nan, -0.35))
        acts = dict(zip(self.cavs, sc.acting, strict=True))
        for k, x in enumerate(sc.front):
            acting = bool(acts.get(k, False))
            box = self.boxes[k]
            box.set_x(x - VEHICLE_LENGTH)
            box.set_edgecolor(LAYER_COLOR if acting else "k")
            box.set_linewidth(3 if acting else 0.5)
            self.names[k].set_x(x - VEHICLE_LENGTH / 2)
            self.speeds[k].set_position((x - VEHICLE_LENGTH / 2, -0.75))
            self.speeds[k].set_text(f"{sc.v[k]:.1f}")
            if k > 0:  # the gap ahead of vehicle k
                self.gaps[k].set_position((x + sc.s[k] / 2, 0.35))
                self.gaps[k].set_text(f"{sc.s[k]:.1f} m")
                self.gaps[k].set_color("tab:red" if sc.s[k] <= 0 else "0.2")
        for j, c in enumerate(self.cavs):
            _show_arrows(self.arrows[j], sc.front[c] - VEHICLE_LENGTH / 2, _at(sc.u, j),
                         _at(sc.u_rl, j))  # fmt: skip
        if sc.u is not None:
            self.said.set_text(_said(sc))
            self.said.set_color(LAYER_COLOR if sc.layer_acts else "0.2")
        crash = f"  COLLISION: {sc.crash}" if sc.crash else "  COLLISION" if sc.collided else ""
        self.head.set_text(f"{self.title}   t = {sc.t:5.1f} s{crash}".strip())
        self.head.set_color("tab:red" if sc.collided else "k")
        if self.bar_rects is not None:
            for rect, value in zip(self.bar_rects, sc.h.values(), strict=True):
                rect.set_width(value)
                rect.set_color("tab:green" if value >= 0 else "tab:red")
        if self.lines is not None:
            t = self.t[: i + 1]
            for name, line in self.lines.items():
                line.set_data(t, self.h[name][: i + 1])
            y0 = self.lim.h[0] + 0.03 * (self.lim.h[1] - self.lim.h[0])
            self.acts.set_data(t, np.where(self.acting[: i + 1], y0, np.nan))
            self.cursor.set_xdata([t[-1], t[-1]])


def _arrows(road) -> tuple:
    """One CAV's arrows: its executed u (line, head) and its request u_rl (dashed)."""
    (u_line,) = road.plot([], [], color="tab:red", lw=2.5, zorder=4, solid_capstyle="butt")
    (u_head,) = road.plot([], [], marker=">", color="tab:red", ms=5, zorder=4, ls="")
    (rl_line,) = road.plot([], [], color="0.35", lw=1.2, ls="--", zorder=4)
    (rl_head,) = road.plot([], [], marker=">", color="0.35", ms=4, zorder=4, ls="", mfc="none")
    return u_line, u_head, rl_line, rl_head


def _at(u, j: int):
    """CAV ``j``'s entry of a command (a float for one CAV), or None."""
    return None if u is None else float(np.ravel(u)[j])


def _show_arrows(arrows, centre: float, u, u_rl) -> None:
    """Place one CAV's arrows from its centre: u at 1.95, u_rl at 2.3 above the road."""
    u_line, u_head, rl_line, rl_head = arrows
    for line, head, value, y in ((u_line, u_head, u, 1.95), (rl_line, rl_head, u_rl, 2.3)):
        if value is None:
            line.set_data([], [])
            head.set_data([], [])
            continue
        tip = centre + ARROW * value
        line.set_data([centre, tip], [y, y])
        head.set_data([tip], [y])
        head.set_marker(">" if value >= 0 else "<")


def _said(sc: Scene) -> str:
    """The commands in words: ``u +1.00  u_rl +3.00 m/s^2   layer -2.00 m/s^2`` (one CAV),
    or each CAV's u, with the layer's corrections where it acts."""
    if np.ndim(sc.u) == 0:
        said = f"u {sc.u:+.2f}" + ("" if sc.u_rl is None else f"  u_rl {sc.u_rl:+.2f}")
        layer = f"   layer {sc.u - sc.u_rl:+.2f} m/s^2" if sc.layer_acts else ""
        return said + " m/s^2" + layer
    names = [n for n, r in zip(sc.names, sc.roles, strict=True) if r == "CAV"]
    parts = [f"{n} {u:+.2f}" for n, u in zip(names, np.ravel(sc.u), strict=True)]
    said = "u " + ", ".join(parts) + " m/s^2"
    if sc.layer_acts:
        fix = np.ravel(sc.u) - np.ravel(sc.u_rl)
        said += "   layer " + ", ".join(f"{n} {d:+.2f}" for n, d, a in
                                         zip(names, fix, sc.acting, strict=True) if a)  # fmt: skip
    return said


def _figure(rows: int, width: float = 9.0, row_height: float = 2.6):
    """A figure with ``rows`` platoons' panels: ``(fig, [(road, bars, history), ...])``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, row_height * rows))
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2 * rows, 2, width_ratios=(4.2, 1), height_ratios=(1.25, 1) * rows,
                            hspace=0.9, wspace=0.12, left=0.04, right=0.98, top=0.95,
                            bottom=0.07)  # fmt: skip
    axes = [(fig.add_subplot(grid[2 * r, 0]), fig.add_subplot(grid[2 * r, 1]),
             fig.add_subplot(grid[2 * r + 1, :])) for r in range(rows)]  # fmt: skip
    return fig, axes


def frame_image(s, v, cav: int, tau: float, *, t=0.0, u=None, title="", width=800,
                h=None) -> np.ndarray:  # fmt: skip
    """An RGB image (height, width, 3) of one state: the road and the CBF bars of an
    animation's frame (the Gymnasium adapter's ``render()``; ``h`` as :func:`scene`)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    sc = scene(s, v, cav, tau, t=t, u=u, h=h)
    fig = Figure(figsize=(width / 100, 1.9), dpi=100)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(1, 2, width_ratios=(4.2, 1), wspace=0.12, left=0.03, right=0.98,
                            top=0.85, bottom=0.25)  # fmt: skip
    road, bars = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
    View(road, bars, None, [sc], limits([[sc]]), title).show(0)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def animate(studies: dict, path, *, tau: float, v_star: float, fps: int = 10,
            stride: int = 1, dpi: int = 80) -> Path:  # fmt: skip
    """Write the rollouts ``studies`` (``{title: case_study(...)}``, one row each, on the
    same time axis) as an animation at ``path`` (``.gif`` or ``.mp4``), one frame per
    ``stride`` steps; returns the path."""
    import shutil

    path = Path(path)
    if path.suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: write a .gif or a .mp4")
    if path.suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise ValueError(f"{path}: an MP4 needs ffmpeg on the PATH; write a .gif instead")
    if not studies:
        raise ValueError("animate: no rollout to draw")
    if stride < 1 or fps < 1:
        raise ValueError(f"animate: stride and fps must be >= 1, got {stride} and {fps}")
    rows = [scenes(st, tau, v_star) for st in studies.values()]
    frames = list(render_frames(rows, list(studies), range(0, max(map(len, rows)), stride), dpi))
    write = _write_gif if path.suffix == ".gif" else _write_mp4
    atomic_write(path, lambda tmp: write(frames, tmp, fps))
    return path


def render_frames(rows: list[list[Scene]], titles, frames, dpi: int = 80):
    """RGB images (height, width, 3) of ``frames`` (indices) of ``rows``, one platoon per
    row. The panels' axes and labels are drawn once; each frame restores them and draws
    only the moving artists (matplotlib's blitting)."""
    lim = limits(rows)
    n = len(rows[0][0].front)  # a longer platoon gets a longer road
    fig, axes = _figure(len(rows), width=max(9.0, 1.1 * n))
    fig.set_dpi(dpi)
    views = [View(*ax, r, lim, t) for ax, r, t in zip(axes, rows, titles, strict=True)]
    moving = [a for v in views for a in v.artists()]
    for a in moving:
        a.set_animated(True)
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    for i in frames:
        canvas.restore_region(background)
        for view in views:
            view.show(min(i, len(view.row) - 1))
        for a in moving:
            fig.draw_artist(a)
        yield np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _write_gif(frames, path, fps: int, colors: int = 64) -> None:
    """The frames on one palette of ``colors``, taken from a sample of them (a figure has
    few colours: a third of the size of per-frame palettes, and no flicker)."""
    from PIL import Image

    sample = np.concatenate(frames[:: max(1, len(frames) // 12)], axis=0)
    palette = Image.fromarray(sample).quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE)
              for f in frames]  # fmt: skip
    images[0].save(path, format="GIF", save_all=True, append_images=images[1:],
                   duration=round(1000 / fps), loop=0, optimize=True)  # fmt: skip


def _write_mp4(frames, path, fps: int) -> None:
    import subprocess

    h, w, _ = frames[0].shape
    cmd = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{w}x{h}", "-r", str(fps), "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
           "-pix_fmt", "yuv420p", "-vcodec", "libx264", "-f", "mp4", path]  # fmt: skip
    subprocess.run(cmd, input=b"".join(f.tobytes() for f in frames), check=True)


def animate_controllers(controllers: dict, path, *, disturbance=None, platoon=None, key=None,
                        steps: int = 200, **kw) -> Path:  # fmt: skip
    """Roll out each of ``controllers`` (``{title: controller}``, anything
    :func:`jaxplatoon.simulate` takes) from the same reset on the same scenario
    (``disturbance``, default none: the training scenario's random head) for ``steps``
    steps and :func:`animate` them side by side; ``kw`` goes to :func:`animate`."""
    import jax

    from jaxplatoon import env
    from jaxplatoon.analysis import case_study
    from jaxplatoon.config import PlatoonConfig
    from jaxplatoon.controllers import as_policy

    platoon = PlatoonConfig() if platoon is None else platoon
    params = env.make_params(platoon.replace(heterogeneous=False))
    if disturbance is not None:
        params = env.scenario_params(params, disturbance)
    key = jax.random.key(0) if key is None else key
    run = jax.jit(lambda pol, k: case_study(pol, params, k, steps), static_argnums=0)
    studies = {title: jax.device_get(run(as_policy(c), key)) for title, c in controllers.items()}
    return animate(studies, path, tau=float(params.tau), v_star=float(params.v_star), **kw)
