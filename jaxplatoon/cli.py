"""Command line: ``python -m jaxplatoon train|sweep|evaluate|falsify|compare|animate|si-eval|
sumo|reproduce ...``.

The subcommands are the rows of :data:`COMMANDS` (each its options and its handler); the
training options are generated from :class:`~jaxplatoon.ppo.config.TrainConfig`'s fields
(:mod:`jaxplatoon.cli_options`: ``--num-envs`` sets ``num_envs``, its type and choices
from the field). Bad options give a one-line message on stderr and exit code 2. The process
infrastructure (watchdog, compilation cache, ``jax.distributed``) is
:mod:`jaxplatoon.process`.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

from jaxplatoon import process
from jaxplatoon.cli_options import (
    CONFIG_OPTIONS,
    add_barrier_options,
    add_config_options,
    add_field,
    with_barrier,
)
from jaxplatoon.cli_options import train_config as _config
from jaxplatoon.controllers import BUILTIN, SHIELDS
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.trained import add_trained_options, load_trained, parts_from_args


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _error(message: str) -> int:
    print(f"jaxplatoon: error: {message}", file=sys.stderr)
    return 2


def _print_progress(update: int, row: dict) -> None:
    from jaxplatoon.ppo.loop import progress_line

    print(progress_line(update, row), flush=True)


def _say(message) -> None:
    print(message, flush=True)


def _mesh(make):
    """``make()``'s mesh where there are several devices (None: one device)."""
    import jax

    if make is None or jax.device_count() == 1:
        return None
    mesh = make()
    what = {"models": "the SI models", "members": "the members"}.get(mesh.axis_names[0])
    print(f"{what or 'the platoons'} split over {mesh.devices.size} devices", flush=True)
    return mesh


def _launch(args, run_dir: Path, what: str, table: str, headline: str, make_mesh, run,
            config=None) -> int:  # fmt: skip
    """Print a complete run's ``table`` instead of training it again; else the headline,
    the devices of ``make_mesh()`` (None: one), then ``run(mesh, progress=, report=,
    finish=)``, the evaluation of ``config`` (where given) compiling meanwhile."""
    from jaxplatoon.runs import finish_run, prepare_finish

    if (run_dir / "status.json").exists():
        print(f"{run_dir} is complete (delete it or give --run-dir to {what} again):")
        if (run_dir / table).exists():
            print((run_dir / table).read_text())
        return 0
    print(headline)
    mesh = _mesh(make_mesh)
    if config is not None:
        prepare_finish(config)
    print("compiling (the first chunk includes jit compilation) ...", flush=True)
    run(mesh, progress=_print_progress, report=_say, finish=finish_run)
    print(f"done: {run_dir}")
    return 0


# ---- train ------------------------------------------------------------------------------


def _train_args(t) -> None:
    add_config_options(t)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--run-dir", help="default: runs/<controller>_<preset>_seed<seed>")
    t.add_argument(
        "--shard", action="store_true", help="split the platoons over every JAX device (off "
        "by default: one run's large operations already use every core)",
    )  # fmt: skip
    t.add_argument(
        "--split-si", action=argparse.BooleanOptionalAction, default=True, help="train the "
        "identified vehicles' SI models on different JAX devices, bitwise the one-device "
        "run (default where there are several devices and a learned or RLS estimator)",
    )  # fmt: skip


def _train_mesh(args, cfg: TrainConfig):
    """What splits a ``train`` run over the devices: ``--shard`` the platoons; by default
    the SI models where the config has them to split (one process); else nothing."""
    import jax

    from jaxplatoon.ppo import sharding

    if args.shard:
        return sharding.platoon_mesh
    if args.split_si and sharding.splits_models(cfg) and jax.process_count() == 1:
        return sharding.model_mesh
    return None


def _train(args) -> int:
    from jaxplatoon.ppo.run import train_run

    cfg = _config(args)
    run_dir = Path(args.run_dir or f"runs/{cfg.controller}_{args.preset}_seed{args.seed}")
    headline = (
        f"training {cfg.controller} ({args.preset} preset): {cfg.num_updates} updates x "
        f"{cfg.batch_size} transitions ({cfg.num_envs} platoons x {cfg.num_steps} steps), "
        f"QP {cfg.qp_method}, estimator {cfg.estimator_kind}; run directory {run_dir}"
    )
    return _launch(
        args, run_dir, "train", "eval.md", headline, _train_mesh(args, cfg),
        lambda mesh, **io: train_run(
            cfg, run_dir, seed=args.seed, mesh=mesh, tensorboard=args.tensorboard, **io
        ),
        config=cfg,
    )  # fmt: skip


# ---- sweep ------------------------------------------------------------------------------


def _sweep_args(w) -> None:
    from jaxplatoon.ppo.loop import BATCHINGS
    from jaxplatoon.ppo.sweep import SWEEPABLE

    add_config_options(w)
    w.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="NAME=V1,V2,...",
        help=f"values of one hyperparameter (repeat for more); NAME is one of "
        f"{', '.join(SWEEPABLE)} (coupling takes names)",
    )
    w.add_argument("--seeds", type=int, default=1, help="seeds per grid point (default 1)")
    w.add_argument("--seed", type=int, default=0, help="the first seed (default 0)")
    w.add_argument("--run-dir", help="default: runs/sweep_<controller>_<preset>")
    w.add_argument(
        "--batching", choices=BATCHINGS, default="map", help="map: members one after another "
        "on each device, each bitwise its own train --seed (default); vmap: at once",
    )  # fmt: skip
    w.add_argument(
        "--shard", action=argparse.BooleanOptionalAction, default=True, help="split the "
        "members over every JAX device, padded with copies where uneven (default; "
        "--no-shard runs them on one)",
    )  # fmt: skip


def _parse_grid(items) -> tuple:
    from jaxplatoon.ppo.sweep import CATEGORICAL

    grid = []
    for item in items:
        name, sep, values = item.partition("=")
        kind = "names" if name in CATEGORICAL else "numbers"
        try:
            parsed = tuple((str if name in CATEGORICAL else float)(v) for v in values.split(","))
        except ValueError:
            parsed = ()
        if not sep or not name or not parsed or not all(parsed):
            raise ValueError(f"--grid {item!r}: expected NAME=V1,V2,... with {kind}")
        grid.append((name, parsed))
    return tuple(grid)


def _sweep(args) -> int:
    from jaxplatoon.ppo.sharding import member_mesh
    from jaxplatoon.ppo.sweep import Sweep, sweep_run

    if args.seeds < 1:
        return _error(f"--seeds must be >= 1, got {args.seeds}")
    seeds = tuple(range(args.seed, args.seed + args.seeds))
    sweep = Sweep(_config(args), _parse_grid(args.grid), seeds, batching=args.batching)
    cfg = sweep.base
    run_dir = Path(args.run_dir or f"runs/sweep_{cfg.controller}_{args.preset}")
    headline = (
        f"sweeping {cfg.controller} ({args.preset} preset): {len(sweep.members())} members "
        f"({len(sweep.points())} grid points x {len(sweep.seeds)} seeds), {cfg.num_updates} "
        f"updates x {cfg.batch_size} transitions each; run directory {run_dir}"
    )
    return _launch(
        args, run_dir, "sweep", "summary.md", headline + " (the best member goes to best/)",
        member_mesh if args.shard else None,
        lambda mesh, **io: sweep_run(
            sweep, run_dir, mesh=mesh, tensorboard=args.tensorboard, **io
        ),
        config=None if sweep.names else cfg,  # seeds only: the best member's is the base's
    )  # fmt: skip


# ---- evaluate, si-eval, reproduce ---------------------------------------------------------


def _evaluate_args(e) -> None:
    add_trained_options(e, "evaluated")
    e.add_argument(
        "--controller", default="car_following", help="a built-in controller, when no "
        "--run-dir or --pretrained is given; with one, a shield (ppo_shielded: the trained "
        "actor behind the safety layer, with the run's SI)",
    )  # fmt: skip
    add_barrier_options(e)


def _evaluate(args) -> int:
    import jax

    from jaxplatoon.config import PlatoonConfig
    from jaxplatoon.controllers import car_following
    from jaxplatoon.evaluation import WithParts, eval_markdown, evaluate_controllers

    trained = parts_from_args(args)
    if trained is None:
        if args.controller not in BUILTIN:
            return _error(
                f"unknown controller {args.controller!r}; built-in: {sorted(BUILTIN)} "
                "(or give --run-dir or --pretrained)"
            )
        controllers, platoon = {args.controller: args.controller}, PlatoonConfig()
    else:  # one program per configuration: the run's arrays are its arguments
        cfg, make, parts = trained
        policy = make(parts) if cfg.platoon.cavs else WithParts(make, parts)
        controllers = {cfg.controller: policy, "car_following": "car_following"}
        platoon = cfg.platoon
    platoon = with_barrier(platoon, args)  # a run's controller behind another barrier
    if platoon.cavs:  # several CAVs (jaxplatoon.multi.evaluate)
        from jaxplatoon.multi import evaluate as multi_eval

        controllers["car_following"] = car_following
        print(
            multi_eval.eval_markdown(
                multi_eval.evaluate(controllers, platoon, jax.random.key(1234))
            )
        )
        return 0
    print(eval_markdown(evaluate_controllers(controllers, platoon, jax.random.key(1234))))
    return 0


def _si_eval_args(s) -> None:
    from jaxplatoon.si.evaluate import DRIVER_FLAGS

    s.add_argument("--steps", type=int, default=5000, help="online training steps")
    s.add_argument("--platoons", type=int, default=64, help="platoons trained at once")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default="benchmarks/results", help="folder for si_mse.json/.md")
    s.add_argument(
        "--drivers", nargs="+", choices=tuple(DRIVER_FLAGS), default=tuple(DRIVER_FLAGS),
        help="driver populations (rows of the table); default all",
    )  # fmt: skip


def _si_eval(args) -> int:
    import json

    import jax

    from jaxplatoon.io import atomic_write_text
    from jaxplatoon.si.evaluate import DRIVER_FLAGS, mse_report, mse_table

    if args.steps < 1 or args.platoons < 1:
        return _error("--steps and --platoons must be >= 1")
    rows = mse_table(
        jax.random.key(args.seed),
        steps=args.steps,
        num_platoons=args.platoons,
        drivers=tuple(DRIVER_FLAGS[d] for d in args.drivers),
    )
    text = mse_report(rows, steps=args.steps, num_platoons=args.platoons)
    out = Path(args.out)
    atomic_write_text(out / "si_mse.json", json.dumps(rows, indent=2))
    atomic_write_text(out / "si_mse.md", text)
    print(text, end="")
    return 0


def _reproduce_args(r) -> None:
    r.add_argument("--out", default="results", help="output folder (default: results)")
    r.add_argument("--smoke", action="store_true", help="a tiny budget that runs every stage")
    r.add_argument("--seeds", type=int, help="seeds per controller (default 5; smoke 2)")
    for name in ("slack_weight", "coupling", "correction_weight"):
        add_field(r, name, CONFIG_OPTIONS[name] + " (the trained controllers')")
    r.add_argument("--no-ablation", action="store_true", help="skip the coupling ablation stage")
    r.add_argument(
        "--only", choices=("robust", "baselines", "sumo", "platoons"), help="run one stage "
        "into an earlier reproduction in --out: robust (the robust barrier's section), "
        "baselines (against shielding and constrained RL), sumo (in SUMO; the sumo extra) or "
        "platoons (several CAVs in longer platoons)",
    )  # fmt: skip


def _reproduce(args) -> int:
    import dataclasses

    from jaxplatoon.paper import FULL, SMOKE, reproduce, reproduce_only

    rc = SMOKE if args.smoke else FULL
    if args.seeds is not None:
        if args.seeds < 1:
            return _error(f"--seeds must be >= 1, got {args.seeds}")
        rc = dataclasses.replace(rc, seeds=args.seeds)
    changes = {
        k: getattr(args, k)
        for k in ("slack_weight", "coupling", "correction_weight")
        if getattr(args, k) is not None
    }
    rc = dataclasses.replace(rc, train=rc.train.replace(**changes))
    if args.no_ablation:
        rc = dataclasses.replace(rc, ablation=())
    if args.only is not None:
        reproduce_only(args.only, args.out, rc, report=_say)
    else:
        reproduce(args.out, rc, report=_say)
    return 0


def _falsify_args(f) -> None:
    from jaxplatoon.falsify import SEARCHERS

    add_trained_options(f, "falsified")
    f.add_argument(
        "--controller", help=f"a built-in controller ({', '.join(BUILTIN)}), when no "
        "--run-dir or --pretrained is given",
    )  # fmt: skip
    f.add_argument(
        "--layer", choices=("oracle", "nominal"), help="put the built-in controller behind "
        "the safety layer with this HDV estimate",
    )  # fmt: skip
    add_barrier_options(f)
    f.add_argument("--out", help="output folder (default: the run directory, or "
                   "runs/falsify_<controller> or runs/falsify_pretrained_<name>)")  # fmt: skip
    f.add_argument("--budget", type=int, default=2048, help="episodes per objective and "
                   "searcher (default 2048)")  # fmt: skip
    f.add_argument("--min-norm-budget", type=int, default=256, help="episodes per ball of "
                   "the minimum-norm search (default 256)")  # fmt: skip
    f.add_argument("--searchers", nargs="+", choices=SEARCHERS, default=SEARCHERS)
    f.add_argument("--steps", type=int, help="episode length (default: the platoon's, 400)")
    f.add_argument("--seed", type=int, default=0)


def _falsify(args) -> int:
    import jax

    from jaxplatoon import env, falsify
    from jaxplatoon.config import PlatoonConfig
    from jaxplatoon.controllers import CONTROLLERS

    given = [args.run_dir, args.pretrained]
    if args.controller not in SHIELDS:  # a shield is a run's actor: with one of the others
        given.append(args.controller)
    if sum(x is not None for x in given) != 1:
        return _error("give one of --run-dir, --pretrained or --controller")
    for name in ("budget", "min_norm_budget", "steps"):
        value = getattr(args, name)
        if value is not None and value < 1:
            return _error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.controller is None or args.controller in SHIELDS:
        if args.layer is not None:
            return _error("--layer applies to a built-in --controller (a run has its own)")
        cfg, policy, parts = parts_from_args(args)  # the parts: the search's arguments
        platoon, title = with_barrier(cfg.platoon, args), CONTROLLERS[cfg.controller].label
        if platoon.barrier != cfg.platoon.barrier:
            title += f" with the {platoon.barrier} barrier"
        out = Path(args.out or args.run_dir or f"runs/falsify_pretrained_{args.pretrained}")
        if args.out is None and cfg.controller in SHIELDS:  # beside the run's own result
            out = out / cfg.controller
    else:
        if args.controller not in BUILTIN:
            return _error(f"unknown controller {args.controller!r}; built-in: {sorted(BUILTIN)}")
        policy, platoon = args.controller, with_barrier(PlatoonConfig(), args)
        title = CONTROLLERS[args.controller].label
        if args.layer is not None:
            policy = _layered(args.controller, args.layer, platoon)
            title += f" behind the safety layer ({args.layer} estimate)"
        out, parts = Path(args.out or f"runs/falsify_{args.controller}"), None
    params = env.make_params(platoon.replace(heterogeneous=False))
    prob = falsify.problem(policy, params, platoon, steps=args.steps, args=parts)
    print(f"falsifying {title}: {args.budget} episodes per objective and searcher "
          f"({', '.join(args.searchers)}); output {out}", flush=True)  # fmt: skip
    result, traces = falsify.falsify(
        prob,
        jax.random.key(args.seed),
        budget=args.budget,
        searchers=tuple(args.searchers),
        min_norm_budget=args.min_norm_budget,
        report=_say,
    )
    result["controller"] = title
    falsify.write(result, traces, out, title)
    print((out / "falsify.md").read_text())
    return 0


def _compare_args(c) -> None:
    c.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run or sweep directories")
    c.add_argument("--out", default="runs/compare", help="output folder (default runs/compare)")


def _compare(args) -> int:
    from jaxplatoon.compare import compare

    compare(args.run_dirs, args.out)
    print((Path(args.out) / "compare.md").read_text())
    return 0


def _animate_args(a) -> None:
    from jaxplatoon.pretrained import NAMES
    from jaxplatoon.scenarios import case_studies

    a.add_argument(
        "controllers", nargs="*", metavar="CONTROLLER", default=list(NAMES), help="run "
        f"directories, shipped controllers ({', '.join(NAMES)}) or built-in ones "
        f"({', '.join(BUILTIN)}), one row each (default: the shipped {' and '.join(NAMES)})",
    )  # fmt: skip
    a.add_argument(
        "--scenario", choices=(*case_studies(), "training"), default="S2_hdv3_surges",
        help="a case study of the paper, or the training scenario's random head "
        "(default S2_hdv3_surges: HDV 3 surges at +1 m/s^2 behind the CAV)",
    )  # fmt: skip
    a.add_argument("--steps", type=int, default=200, help="steps simulated (default 200: 20 s)")
    a.add_argument("--stride", type=int, default=2, help="steps per frame (default 2)")
    a.add_argument("--fps", type=int, default=10, help="frames per second (default 10)")
    a.add_argument("--seed", type=int, default=0, help="the reset's (and the head's) key")
    a.add_argument("--out", help="a .gif or .mp4 (default runs/animate/<scenario>.gif)")


def _animate_controller(spec: str):
    """``(title, controller, platoon)`` of a run directory, a shipped or a built-in name (a
    built-in's platoon None: the others', or the paper's)."""
    from jaxplatoon.controllers import CONTROLLERS
    from jaxplatoon.pretrained import NAMES

    if Path(spec).is_dir():
        cfg, policy = load_trained(run_dir=spec)
        return f"{CONTROLLERS[cfg.controller].label} ({Path(spec).name})", policy, cfg.platoon
    if spec in NAMES:
        cfg, policy = load_trained(pretrained=spec)
        return f"{CONTROLLERS[spec].label} (shipped)", policy, cfg.platoon
    if spec in BUILTIN:
        return CONTROLLERS[spec].label, spec, None
    raise ValueError(
        f"{spec!r} is no run directory, shipped controller ({', '.join(NAMES)}) or built-in "
        f"one ({', '.join(BUILTIN)})"
    )


def _animate(args) -> int:
    import jax

    from jaxplatoon.animation import animate_controllers
    from jaxplatoon.scenarios import case_studies, describe

    for name in ("steps", "stride", "fps"):
        if getattr(args, name) < 1:
            return _error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if not args.controllers:
        return _error("give at least one controller")
    from jaxplatoon.config import PlatoonConfig

    rows = [_animate_controller(spec) for spec in args.controllers]
    platoons = {r[2] for r in rows} - {None} or {PlatoonConfig()}
    if len(platoons) > 1:
        return _error("the controllers were trained on different platoons; animate them apart")
    disturbance = None if args.scenario == "training" else case_studies()[args.scenario]
    what = "the training scenario" if disturbance is None else describe(disturbance)
    out = Path(args.out or f"runs/animate/{args.scenario}.gif")
    print(f"animating {', '.join(r[0] for r in rows)} in {what}: {args.steps} steps, "
          f"{-(-(args.steps + 1) // args.stride)} frames -> {out}", flush=True)  # fmt: skip
    animate_controllers(
        {title: c for title, c, _ in rows}, out, disturbance=disturbance,
        platoon=platoons.pop(), key=jax.random.key(args.seed), steps=args.steps,
        fps=args.fps, stride=args.stride,
    )  # fmt: skip
    print(f"wrote {out}")
    return 0


def _layered(controller: str, estimate: str, platoon):
    from jaxplatoon import si
    from jaxplatoon.safety import safe_policy

    if estimate == "oracle":
        return safe_policy(controller)
    est = si.make("nominal", platoon)
    return safe_policy(controller, estimator=est, si_state=est.init(None))


# ---- the table of subcommands -------------------------------------------------------------


class Command(NamedTuple):
    add_arguments: Callable
    run: Callable
    help: str
    description: str = ""


COMMANDS = {
    "train": Command(
        _train_args, _train, "train a controller into a run directory",
        "Train a CAV controller with PPO (through the safety layer and with online SI where "
        "the controller has them). Options override the preset. The run directory receives "
        "config.json, metrics.jsonl (and the same rows as TensorBoard events), "
        "checkpoints/<update>/, training_curve.png, eval.json, "
        "eval.md and status.json; an interrupted run resumes from its last checkpoint when "
        "started again with the same options.",
    ),
    "sweep": Command(
        _sweep_args, _sweep, "train a grid of hyperparameters and seeds as one program",
        "Train every combination of the --grid values, each with --seeds seeds, as one "
        "jitted program (the other options are shared). The run directory receives "
        "sweep.json, members.json, metrics.jsonl (every metric a list over the members), "
        "members/<label>/ (each member's TensorBoard events), checkpoints/<update>/, "
        "summary.json and summary.md (members ranked by collisions, "
        "then return), best/ (the best member as a run directory of its own) and "
        "status.json; an interrupted sweep resumes like train.",
    ),
    "evaluate": Command(
        _evaluate_args, _evaluate, "evaluate a trained run or a built-in controller"
    ),
    "falsify": Command(
        _falsify_args, _falsify, "search for the worst case of a trained or built-in controller",
        "Search the disturbances (piecewise-constant acceleration overrides of the HDVs and "
        "the head, initial perturbations, drivers) for the worst case of each safety "
        "objective (the CAV's CBF h_c, the CAV's and each follower's spacing) with gradient "
        "descent through the simulator, an evolution strategy and random search on the "
        "same budget, and for the smallest override of each vehicle that causes a "
        "collision. Writes falsify.json, falsify.md and falsify_worst_case.png to --out.",
    ),
    "compare": Command(
        _compare_args, _compare, "compare runs: curves overlaid, evaluations side by side",
        "Overlay the training curves of two or more run or sweep directories (a sweep's "
        "members as a mean with a 95 % band), and put their evaluations and the config "
        "fields that differ side by side. Writes compare.png and compare.md to --out.",
    ),
    "animate": Command(
        _animate_args, _animate, "animate controllers side by side on a scenario (GIF/MP4)",
        "Roll out each controller from the same reset on the same scenario and write an "
        "animation, one row per controller: the platoon on the road (the CAV in red, the "
        "HDVs in blue, the spacings), the CAV's executed acceleration and the policy's "
        "request (the CAV outlined in orange where the safety layer moves it), and the CBF "
        "values as bars and over time. A .gif needs nothing more; a .mp4 needs ffmpeg.",
    ),
    "si-eval": Command(
        _si_eval_args, _si_eval, "acceleration-prediction MSE of learned SI and RLS"
    ),
    "sumo": Command(
        lambda p: _sumo().add_arguments(p), lambda a: _sumo().run(a),
        "drive a controller among SUMO's drivers, beside our simulator",
        "Run one controller through one scenario in SUMO (the sumo extra: pip install "
        "'jaxplatoon[sumo]'), its HDVs driven by SUMO's car-following model, and in our "
        "simulator. The CAV's controller, safety layer and online SI act on SUMO's state at "
        "every step. Writes sumo.json, sumo.md (collisions by responsibility, gaps, h_c, "
        "the layer's activity, SI error, string stability), sumo.png and trajectories.npz "
        "to --out.",
    ),
    "reproduce": Command(
        _reproduce_args, _reproduce,
        "train the paper's controllers over seeds and regenerate its evidence",
        "Train PPO, safe RL and safe RL with SI (paper preset, 5 seeds each), run the case "
        "studies, safety regions, statistics, SI comparison and the coupling ablation, and "
        "write OUT/figures/, OUT/metrics.json and OUT/REPORT.md. Runs in OUT/runs/ resume "
        "and, once complete, are reused.",
    ),
}  # fmt: skip


def _sumo():
    from jaxplatoon.sumo import command

    return command


def _process_args(p) -> None:
    p.add_argument(
        "--host-devices", type=int, metavar="N", help="CPU devices JAX makes (default: one "
        "per core, unless JAX_NUM_CPU_DEVICES or XLA_FLAGS set a count; 1 opts out). Runs "
        "of several members split them over the devices",
    )  # fmt: skip
    p.add_argument(
        "--watchdog", type=float, metavar="SECONDS", help="dump every thread's Python stack "
        "to stderr each SECONDS, to see where a run that seems stuck is waiting",
    )  # fmt: skip
    p.add_argument(
        "--no-compile-cache", action="store_true", help="do not keep compiled programs in "
        "the CLI's cache folder between runs (JAX_COMPILATION_CACHE_DIR, where set, still "
        "applies)",
    )  # fmt: skip
    p.add_argument(
        "--coordinator", metavar="HOST:PORT", help="join a run of several processes "
        "(hosts) through jax.distributed.initialize: process 0's address; give "
        "--num-processes and --process-id too, and the same command with --shard and a "
        "shared --run-dir on every process",
    )  # fmt: skip
    p.add_argument("--num-processes", type=int, help="processes in all (with --coordinator)")
    p.add_argument("--process-id", type=int, help="this process, 0.. (with --coordinator)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="jaxplatoon",
        description="Safe RL for mixed-autonomy platoons in JAX. Compiled programs are "
        "kept in JAX's persistent compilation cache (JAX_COMPILATION_CACHE_DIR, else "
        "~/.cache/jaxplatoon/xla).",
    )
    _process_args(p)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name, cmd in COMMANDS.items():
        cmd.add_arguments(sub.add_parser(name, help=cmd.help, description=cmd.description))
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.host_devices is not None and args.host_devices < 1:
        return _error(f"--host-devices must be >= 1, got {args.host_devices}")
    try:
        process.use_host_devices(args.host_devices)  # before JAX starts
    except RuntimeError as err:  # JAX already runs in this process (main called in-process)
        if args.host_devices is not None:
            return _error(str(err))
    if not args.no_compile_cache:
        process.use_compile_cache()
    if args.watchdog is not None and not args.watchdog > 0:
        return _error(f"--watchdog must be > 0 seconds, got {args.watchdog}")
    try:
        if args.coordinator is not None:
            if args.num_processes is None or args.process_id is None:
                return _error("--coordinator needs --num-processes and --process-id")
            process.distributed(args.coordinator, args.num_processes, args.process_id)
        watchdog = process.Watchdog(args.watchdog) if args.watchdog else contextlib.nullcontext()
        with watchdog:
            return COMMANDS[args.command].run(args)
    except ValueError as err:  # a bad option or input file: one line, exit code 2
        return _error(str(err))
