"""One report of the benchmarks: ``benchmarks/results/REPORT.md``.

It holds the machine, every benchmark table of ``benchmarks/results/`` (as the benchmarks
last wrote them), two scaling figures drawn from their JSON (environment throughput
against the number of platoons; CBF-QPs per second against the batch, per solver), and
the floating-point work of each learning controller against the machine's measured
matrix-multiply rate:

- FLOPs per environment transition, from XLA's cost analysis of the compiled programs
  (``compiled.cost_analysis()["flops"]``) of one environment step of all platoons (the
  policy, both safety-layer passes: a two-trip scan that XLA counts once, so one pass is
  counted on its own and added; the environment, the SI step) and of one minibatch
  step (loss through the layer, gradient, Adam), scaled by the paper preset's epochs and
  minibatch size. XLA counts a loop body once, so the IPM counts one iteration (it runs
  about 1.2 on average, ``qp_throughput``'s iterations column) and the rest is exact.
- The machine's peak: the best of a float32 1024 x 1024 matrix product, measured here.
- Achieved rate: FLOPs per transition times the steps per second of ``train_throughput``
  (1 seed), against that peak.
- Seeds: training steps per second of ppo and safe_rl (paper preset, IPM) with 1 to 64
  seeds vmapped, measured here, each as a ratio to 1 seed in the same run.

Run: ``python benchmarks/report.py`` (the last step of ``make bench``); with
``--tables-only`` it keeps the measured part and reads the tables again.
"""

from __future__ import annotations

import json
import time
from functools import partial

import jax
import jax.numpy as jnp
from _common import RESULTS, machine
from update_profile import flat_data, rollout

from jaxplatoon.io import atomic_write_text, format_cell, markdown_table
from jaxplatoon.ppo import PRESETS
from jaxplatoon.ppo import train as T

TABLES = (
    "env_throughput",
    "qp_throughput",
    "train_throughput",
    "update_profile",
    "memory",
    "si_mse",
    "compile_profile",
    "compile_phases",
    "sumo_bridge",
    "platoon_scale",
    "multi_guarantee",
    "cooperation",
)


def matmul_peak(n: int = 1024, repeats: int = 10) -> float:
    """Best float32 GFLOP/s of an n x n matrix product."""
    a = jax.random.normal(jax.random.key(0), (n, n))
    f = jax.jit(lambda x: x @ x)
    jax.block_until_ready(f(a))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a))
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def _flops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost["flops"])


def _layer_pass(c, r):
    """One safety-layer pass of every platoon at its state (u = 0, no HDV estimate)."""
    layer, n = T._layer(c, c.hyper), r.env_state.s.shape[-1]

    def one(state, ep):
        return layer(r.agent["cbf"], jnp.float32(0.0), state, jnp.zeros((n,)), ep)[0]

    return jax.vmap(one, in_axes=(0, T._platoon_axis(c)))(r.env_state, r.env_params)


def controller_flops(controller: str, cfg=None, flops=_flops) -> dict:
    """FLOPs of one environment step (all platoons) and one minibatch step, paper preset
    (or ``cfg``). XLA's count does not depend on the data, so the programs are lowered for
    abstract arguments (``jax.eval_shape``); ``flops(fn, *args)`` counts one program."""
    cfg = PRESETS["paper"].replace(controller=controller) if cfg is None else cfg
    c = T.components(cfg)
    runner = jax.eval_shape(partial(T.init_runner, c), jax.random.key(0))
    step = flops(lambda r, k: T.env_step(c, r, k), runner, jax.random.key(1))
    # its two layer passes are the two trips of one scan (safety.mean_then_sample), which
    # XLA counts once: one more pass of every platoon
    step += flops(partial(_layer_pass, c), runner)
    mb = cfg.batch_size // cfg.num_minibatches
    # one minibatch: the epoch and minibatch loops run once each on mb transitions
    mb_cfg = cfg.replace(num_steps=mb // cfg.num_envs, update_epochs=1, num_minibatches=1)
    c_mb = c._replace(config=mb_cfg)

    def flat_rollout(r):
        return flat_data(rollout(c_mb)(r)[1])

    minibatch = flops(
        lambda r, d: T.sgd_epochs(
            c_mb, T.hyper(mb_cfg), r.agent, r.opt_state, d, r.env_params, jax.random.key(3)
        ),
        runner,
        jax.eval_shape(flat_rollout, runner),
    )
    per_transition = step / cfg.num_envs + cfg.update_epochs * minibatch / mb
    return {
        "controller": controller,
        "env_step_flops_per_platoon": step / cfg.num_envs,
        "minibatch_flops_per_sample": minibatch / mb,
        "flops_per_transition": per_transition,
    }


SEEDS = (1, 2, 4, 8, 16, 32, 64)


def seed_scaling(controllers=("ppo", "safe_rl"), seeds=SEEDS) -> list[dict]:
    """Steps per second of one paper-preset update with S seeds vmapped (compiled apart,
    the best of two timed calls), and the ratio to 1 seed measured in the same run."""
    rows = []
    for controller in controllers:
        init, update = T.make_trainer(PRESETS["paper"].replace(controller=controller))
        batch = PRESETS["paper"].batch_size
        base = None
        for S in seeds:
            runner = jax.jit(jax.vmap(init))(jax.random.split(jax.random.key(0), S))
            step = jax.jit(jax.vmap(update)).lower(runner).compile()
            jax.block_until_ready(step(runner))
            best = float("inf")
            for _ in range(2):
                t0 = time.perf_counter()
                jax.block_until_ready(step(runner))
                best = min(best, time.perf_counter() - t0)
            rate = S * batch / best
            base = rate if base is None else base
            rows.append(
                {
                    "controller": controller,
                    "seeds": S,
                    "steps_per_s": rate,
                    "ratio_to_1_seed": rate / base,
                }
            )
            print(rows[-1], flush=True)
    return rows


def _plot(path, series: dict, xlabel: str, ylabel: str, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for label, (x, y) in series.items():
        ax.loglog(x, y, marker="o", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)


def _series(rows, group: str, x: str, y: str) -> dict:
    """``{rows' group value: ([x...], [y...])}`` in row order, for :func:`_plot`."""
    out = {}
    for r in rows:
        xs, ys = out.setdefault(r[group], ([], []))
        xs.append(r[x])
        ys.append(r[y])
    return out


def _load(name):
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def scaling_figures() -> list[str]:
    """The two scaling figures from the benchmarks' JSON; returns their file names."""
    names = []
    env = _load("env_throughput")
    if env:
        rows = [r for r in env["rows"] if r["mode"] != "python loop (baseline)"]
        base = [r for r in env["rows"] if r["mode"] == "python loop (baseline)"]
        series = {
            "jit scan, vmapped": (
                [r["platoons"] for r in rows],
                [r["platoon_steps_per_s"] for r in rows],
            )
        }
        if base:
            series["python loop of jitted steps (baseline)"] = (
                [r["platoons"] for r in base],
                [r["platoon_steps_per_s"] for r in base],
            )
        _plot(
            RESULTS / "env_scaling.png",
            series,
            "platoons",
            "platoon-steps per second",
            "Environment throughput (car-following CAV, head noise)",
        )
        names.append("env_scaling.png")
    qp = _load("qp_throughput")
    if qp:
        float32 = [r for r in qp["rows"] if r["dtype"] == "float32"]
        _plot(
            RESULTS / "qp_scaling.png",
            _series(float32, "method", "batch", "fwd_bwd_qp_per_s"),
            "CBF-QPs per call (batch)",
            "QPs per second, forward + backward",
            "CBF-QP solvers, float32",
        )
        names.append("qp_scaling.png")
    return names


def tables() -> list[str]:
    """Every benchmark table of :data:`TABLES` that exists, as the report's sections."""
    lines = []
    for name in TABLES:
        path = RESULTS / f"{name}.md"
        if path.exists():
            text = path.read_text().strip().splitlines()
            lines += ["", "## " + text[0].lstrip("# "), *text[1:]]
    return lines


def refresh_tables() -> None:
    """``--tables-only``: the report's measured part kept as it is, its tables read again
    (after one benchmark ran alone)."""
    old = (RESULTS / "REPORT.md").read_text().splitlines()
    new = tables()
    heads = {line for line in new if line.startswith("## ")}
    cut = next((i for i, line in enumerate(old) if line in heads), len(old))
    atomic_write_text(RESULTS / "REPORT.md", "\n".join(old[: max(cut - 1, 0)] + new) + "\n")
    print(f"wrote {RESULTS / 'REPORT.md'} (tables only)")


def main():
    import sys

    if "--tables-only" in sys.argv[1:]:
        return refresh_tables()
    meta = machine()
    peak = matmul_peak()
    print(f"matmul peak {peak:.1f} GFLOP/s", flush=True)
    train = _load("train_throughput")
    rate = {
        r["controller"]: r["env_steps_per_s"]
        for r in (train["rows"] if train else [])
        if r["seeds"] == 1 and r.get("devices", 1) == 1  # the share of one device's peak
    }
    rows = []
    for controller in ("ppo", "safe_rl", "safe_rl_si"):
        row = controller_flops(controller)
        if controller in rate:
            achieved = row["flops_per_transition"] * rate[controller] / 1e9
            row.update(
                steps_per_s=rate[controller],
                achieved_gflop_per_s=achieved,
                share_of_peak=achieved / peak,
            )
        rows.append(row)
        print(row, flush=True)
    figures = scaling_figures()
    seeds = seed_scaling()
    _plot(
        RESULTS / "seeds_scaling.png",
        _series(seeds, "controller", "seeds", "steps_per_s"),
        "seeds trained at once (vmap)",
        "environment steps per second (all seeds)",
        "Training throughput against seeds, paper preset",
    )
    figures.append("seeds_scaling.png")
    lines = [
        "# Benchmark report",
        "",
        f"Machine: {meta['cpu']}, {meta['cores']} cores, jax {meta['jax']} "
        f"({meta['backend']}), {meta['date']}. Each table below was written by its "
        "benchmark when it last ran (its own date and machine line); ratios are within one "
        "run. The machine's speed drifts by up to 2x within hours, so compare ratios.",
        "",
        "## Floating-point work against the hardware",
        "",
        f"Matrix-multiply peak measured now: {peak:.1f} GFLOP/s (float32, 1024 x 1024). "
        "FLOPs per transition: XLA's cost analysis of one environment step (policy, both "
        "layer passes, environment, SI step) per platoon, plus the paper preset's 10 epochs "
        "of the minibatch step (loss through the layer, gradient, Adam) per sample; the IPM "
        "counts one iteration (about 1.2 run). Achieved: that times the 1-seed steps per "
        "second of train_throughput. The peak is measured when this report runs and the "
        "steps per second when train_throughput ran, so under the drift the share of peak "
        "is good to about a factor of 2.",
        "",
        markdown_table(
            [
                "controller",
                "env_step_flops_per_platoon",
                "minibatch_flops_per_sample",
                "flops_per_transition",
                "steps_per_s",
                "achieved_gflop_per_s",
                "share_of_peak",
            ],
            rows,
            format_cell,
        ),
        "",
        "## Scaling",
        "",
        "Seeds: one paper-preset update of all seeds vmapped, steps per second over all "
        "seeds, ratio to 1 seed in this run (ppo; safe_rl with the IPM layer).",
        "",
        markdown_table(
            ["controller", "seeds", "steps_per_s", "ratio_to_1_seed"], seeds, format_cell
        ),
        "",
    ]
    lines += [f"![{n}]({n})" for n in figures]
    atomic_write_text(RESULTS / "REPORT.md", "\n".join(lines + tables()) + "\n")
    (RESULTS / "flops.json").write_text(
        json.dumps(
            {"machine": meta, "matmul_peak_gflop_per_s": peak, "rows": rows, "seeds": seeds},
            indent=2,
        )
    )
    print(f"wrote {RESULTS / 'REPORT.md'}")


if __name__ == "__main__":
    main()
