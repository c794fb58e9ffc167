"""Command line: ``python -m jaxplatoon train|sweep|evaluate|si-eval|reproduce ...``.

Bad options give a one-line message on stderr and exit code 2.

Compiled programs are kept in JAX's persistent compilation cache, so a second run of the
same graphs (a resumed run, another seed or run directory, the evaluation at the end, a
second ``make reproduce``) loads them instead of compiling again. The folder is
``$JAX_COMPILATION_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxplatoon/xla`` (default
``~/.cache/jaxplatoon/xla``); ``--no-compile-cache`` turns it off. A cached executable is
the same binary XLA would build, so results do not change.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from jaxplatoon.config import REWARD_PRESETS
from jaxplatoon.controllers import BUILTIN, LEARNING_CONTROLLERS
from jaxplatoon.ppo.config import COUPLINGS
from jaxplatoon.safety import FILTER_METHODS
from jaxplatoon.si import ESTIMATORS

PRESET_NAMES = ("fast", "paper")

_OVERRIDES = {
    "total_timesteps": "total_timesteps",
    "num_envs": "num_envs",
    "num_steps": "num_steps",
    "update_epochs": "update_epochs",
    "num_minibatches": "num_minibatches",
    "lr": "lr",
    "qp": "qp_method",
    "estimator": "estimator",
    "updates_per_chunk": "updates_per_chunk",
    "nominal_alphas": "nominal_alphas",
    "slack_weight": "slack_weight",
    "coupling": "coupling",
    "correction_weight": "correction_weight",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _add_config_options(t) -> None:
    """The training options ``train`` and ``sweep`` share."""
    t.add_argument(
        "--preset",
        choices=PRESET_NAMES,
        default="fast",
        help="fast: many platoons, large batches (default); paper: the paper's "
        "hyperparameters and budget (200k steps, 2048 per update, minibatch 64, 10 epochs)",
    )
    t.add_argument(
        "--controller",
        choices=LEARNING_CONTROLLERS,
        default="safe_rl_si",
        help="what to train (default: safe_rl_si, the paper's method)",
    )
    t.add_argument("--total-timesteps", type=int, help="environment steps in all")
    t.add_argument("--num-envs", type=int, help="platoons simulated in parallel")
    t.add_argument("--num-steps", type=int, help="rollout steps per platoon per update")
    t.add_argument("--update-epochs", type=int, help="PPO epochs per update")
    t.add_argument("--num-minibatches", type=int, help="minibatches per epoch")
    t.add_argument("--lr", type=float, help="Adam learning rate (linearly decayed)")
    t.add_argument(
        "--qp",
        choices=FILTER_METHODS,
        help="QP solver of the safety layer (qpax: comparison only, it calls LAPACK)",
    )
    t.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        help="HDV model in the CBFs (default: nominal for safe_rl, learned for safe_rl_si)",
    )
    t.add_argument(
        "--shard",
        action="store_true",
        help="split the platoons (train) or the members (sweep) over all JAX devices "
        "(jax.sharding; on a CPU, "
        "XLA_FLAGS=--xla_force_host_platform_device_count=N makes N devices)",
    )
    t.add_argument(
        "--heterogeneous",
        action="store_true",
        help="heterogeneous OVM drivers (one SI model per platoon)",
    )
    t.add_argument(
        "--nominal-alphas",
        type=float,
        nargs=3,
        metavar=("A1", "A2", "A3"),
        help="coefficients of the nominal HDV model a1 ds - a2 dv + a3 dv_prev used "
        "without SI (default 1 1 1; the authors' test script uses 3 3 3)",
    )
    t.add_argument(
        "--slack-weight",
        type=float,
        help="penalty b_j on the follower slacks in the safety layer's QP (paper: 1)",
    )
    t.add_argument(
        "--coupling",
        choices=COUPLINGS,
        help="how PPO is coupled to the safety layer: consistent (the sample and its "
        "log-prob, ratio 1), authors (their code: the executed action with the sample's "
        "log-prob, biased), mean_penalty (consistent plus correction_weight E[(mu_s - mu)^2] "
        "in the loss), reward_penalty (consistent, correction_weight (u - a)^2 off the "
        "reward)",
    )
    t.add_argument(
        "--correction-weight",
        type=float,
        help="the weight lambda of the mean_penalty and reward_penalty couplings",
    )
    t.add_argument(
        "--reward",
        choices=tuple(REWARD_PRESETS),
        help="reward shaping: paper (spec section 3) or authors (follower TTC terms 0.5 and "
        "0.1, stability over the CAV and HDV 3, no collision penalty, no termination)",
    )
    t.add_argument("--updates-per-chunk", type=int, help="updates between checkpoints")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxplatoon", description="Safe RL for mixed-autonomy platoons in JAX.")
    p.add_argument(
        "--watchdog",
        type=float,
        metavar="SECONDS",
        help="dump every thread's Python stack to stderr each SECONDS, "
        "to see where a run that seems stuck is waiting",
    )
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="do not keep compiled programs in the CLI's cache folder between runs "
        "(JAX_COMPILATION_CACHE_DIR, where set, still applies)",
    )
    p.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        help="join a run of several processes (hosts) through jax.distributed.initialize: "
        "process 0's address; give --num-processes and --process-id too, and the same "
        "command with --shard and a shared --run-dir on every process",
    )
    p.add_argument("--num-processes", type=int, help="processes in all (with --coordinator)")
    p.add_argument("--process-id", type=int, help="this process, 0.. (with --coordinator)")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    t = sub.add_parser(
        "train",
        help="train a controller into a run directory",
        description="Train a CAV controller with PPO (through the safety layer and with "
        "online SI where the controller has them). Options override the preset. The run "
        "directory receives config.json, metrics.jsonl, checkpoints/<update>/, "
        "training_curve.png, eval.json, eval.md and status.json; an interrupted run "
        "resumes from its last checkpoint when started again with the same options.",
    )
    _add_config_options(t)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--run-dir", help="default: runs/<controller>_<preset>_seed<seed>")

    w = sub.add_parser(
        "sweep",
        help="train a grid of hyperparameters and seeds as one vmapped program",
        description="Train every combination of the --grid values, each with --seeds "
        "seeds, as one vmapped, jitted program (the static options below are shared). The "
        "run directory receives sweep.json, members.json, metrics.jsonl (every metric a list "
        "over the members), checkpoints/<update>/, summary.json and summary.md (members "
        "ranked by collisions, then return, over the last quarter of the updates), best/ "
        "(the best member as a run directory of its own, for evaluate --run-dir) and "
        "status.json; an interrupted sweep resumes like train.",
    )
    _add_config_options(w)
    w.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="NAME=V1,V2,...",
        help="values of one hyperparameter (repeat for more); NAME is one of "
        "lr, ent_coef, clip_eps, vf_coef, init_log_std, init_k_cbf, init_k_feas, tau, "
        "slack_weight, correction_weight, coupling (names, e.g. "
        "coupling=consistent,authors,mean_penalty)",
    )
    w.add_argument("--seeds", type=int, default=1, help="seeds per grid point (default 1)")
    w.add_argument("--seed", type=int, default=0, help="the first seed (default 0)")
    w.add_argument("--run-dir", help="default: runs/sweep_<controller>_<preset>")

    e = sub.add_parser("evaluate", help="evaluate a trained run or a built-in controller")
    e.add_argument("--run-dir", help="a run directory (its newest checkpoint is evaluated)")
    e.add_argument(
        "--controller",
        default="car_following",
        help="a built-in controller, when no --run-dir is given",
    )

    s = sub.add_parser("si-eval", help="acceleration-prediction MSE of learned SI and RLS")
    s.add_argument("--steps", type=int, default=5000, help="online training steps")
    s.add_argument("--platoons", type=int, default=64, help="platoons trained at once")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default="benchmarks/results", help="folder for si_mse.json/.md")
    s.add_argument(
        "--drivers",
        nargs="+",
        choices=("identical", "heterogeneous", "idm"),
        default=("identical", "heterogeneous", "idm"),
        help="driver populations (rows of the table): identical OVM (the paper's), "
        "heterogeneous OVM, IDM; default all",
    )
    r = sub.add_parser(
        "reproduce",
        help="train the paper's controllers over seeds and regenerate its evidence",
        description="Train PPO, safe RL and safe RL with SI (paper preset, 5 seeds each, "
        "vmapped), run the case studies, safety regions, statistics and SI comparison, and "
        "write OUT/figures/, OUT/metrics.json and OUT/REPORT.md. Complete runs in "
        "OUT/runs/ are reused.",
    )
    r.add_argument("--out", default="results", help="output folder (default: results)")
    r.add_argument("--smoke", action="store_true", help="a tiny budget that runs every stage")
    r.add_argument("--seeds", type=int, help="seeds per controller (default 5; smoke 2)")
    r.add_argument(
        "--slack-weight",
        type=float,
        help="penalty b_j on the follower slacks of the safety layer (paper: 1); the S2 "
        "case studies hold here with 10",
    )
    r.add_argument(
        "--coupling",
        choices=COUPLINGS,
        help="the coupling of the safe controllers (default: TrainConfig's; consistent is "
        "the paper's literal estimator)",
    )
    r.add_argument("--correction-weight", type=float, help="lambda of a penalty coupling")
    r.add_argument("--no-ablation", action="store_true", help="skip the coupling ablation stage")
    return p


def _reproduce(args) -> int:
    import dataclasses

    from jaxplatoon.paper import FULL, SMOKE, reproduce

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
    try:
        rc = dataclasses.replace(rc, train=rc.train.replace(**changes))
    except ValueError as err:
        return _error(str(err))
    if args.no_ablation:
        rc = dataclasses.replace(rc, ablation=())
    reproduce(args.out, rc, report=lambda msg: print(msg, flush=True))
    return 0


def _error(message: str) -> int:
    print(f"jaxplatoon: error: {message}", file=sys.stderr)
    return 2


def _print_progress(update: int, row: dict) -> None:
    """One line per chunk (:func:`jaxplatoon.ppo.loop.progress_row`); with several members
    the return is their mean and the best one's, the rates are over all of them."""

    def num(x, fmt="9.1f"):
        return f"{'-':>9}" if x is None else format(x, fmt)

    ret = f"return {num(row['mean_return'])}"
    if row["members"] > 1:
        ret = f"return mean {num(row['mean_return'])} best {num(row['best_return'])}"
    print(
        f"update {update:4d}/{row['num_updates']}  steps {row['env_steps']:8d}  "
        f"episodes {row['episodes']:5d}  {ret}  "
        f"collisions {row['collisions']:3d}  infeasible {row['infeasible']:3d}  "
        f"{row['steps_per_s_chunk']:8.0f} steps/s (chunk)  "
        f"{row['steps_per_s_run']:8.0f} steps/s (run)",
        flush=True,
    )


def _config(args):
    """The preset with the options given; ``ValueError`` on an invalid combination."""
    from jaxplatoon.ppo import PRESETS

    changes = {"controller": args.controller}
    for opt, fld in _OVERRIDES.items():
        if getattr(args, opt) is not None:
            value = getattr(args, opt)
            changes[fld] = tuple(value) if isinstance(value, list) else value
    cfg = PRESETS[args.preset]
    platoon = cfg.platoon
    if args.heterogeneous:
        platoon = platoon.replace(heterogeneous=True)
    if args.reward is not None:
        platoon = platoon.replace(reward=REWARD_PRESETS[args.reward])
    if platoon != cfg.platoon:
        changes["platoon"] = platoon
    return cfg.replace(**changes)


def _mesh(args, make):
    if not args.shard:
        return None
    mesh = make()
    print(f"split over {mesh.devices.size} devices", flush=True)
    return mesh


def _train(args) -> int:
    from jaxplatoon.ppo.run import train_run
    from jaxplatoon.runs import finish_run

    try:
        cfg = _config(args)
    except ValueError as err:
        return _error(str(err))
    run_dir = Path(args.run_dir or f"runs/{cfg.controller}_{args.preset}_seed{args.seed}")
    if (run_dir / "status.json").exists():
        print(f"{run_dir} is complete (delete it or give --run-dir to train again):")
        print((run_dir / "eval.md").read_text())
        return 0
    print(
        f"training {cfg.controller} ({args.preset} preset): {cfg.num_updates} updates x "
        f"{cfg.batch_size} transitions ({cfg.num_envs} platoons x {cfg.num_steps} steps), "
        f"QP {cfg.qp_method}, estimator {cfg.estimator_kind}; run directory {run_dir}"
    )
    from jaxplatoon.ppo.sharding import platoon_mesh

    mesh = _mesh(args, platoon_mesh)
    print("compiling (the first chunk includes jit compilation) ...", flush=True)
    try:
        train_run(
            cfg,
            run_dir,
            seed=args.seed,
            progress=_print_progress,
            report=lambda s: print(s, flush=True),
            finish=finish_run,
            mesh=mesh,
        )
    except ValueError as err:
        return _error(str(err))
    print(f"done: {run_dir}")
    return 0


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
    from jaxplatoon.runs import finish_run

    if args.seeds < 1:
        return _error(f"--seeds must be >= 1, got {args.seeds}")
    try:
        sweep = Sweep(
            _config(args), _parse_grid(args.grid), tuple(range(args.seed, args.seed + args.seeds))
        )
    except ValueError as err:
        return _error(str(err))
    cfg = sweep.base
    run_dir = Path(args.run_dir or f"runs/sweep_{cfg.controller}_{args.preset}")
    if (run_dir / "status.json").exists():
        print(f"{run_dir} is complete (delete it or give --run-dir to sweep again):")
        print((run_dir / "summary.md").read_text())
        return 0
    n = len(sweep.members())
    print(
        f"sweeping {cfg.controller} ({args.preset} preset): {n} members "
        f"({len(sweep.points())} grid points x {len(sweep.seeds)} seeds), {cfg.num_updates} "
        f"updates x {cfg.batch_size} transitions each; run directory {run_dir}"
    )
    mesh = _mesh(args, member_mesh)
    print("compiling (the first chunk includes jit compilation) ...", flush=True)

    try:
        sweep_run(
            sweep,
            run_dir,
            progress=_print_progress,
            report=lambda m: print(m, flush=True),
            finish=finish_run,
            mesh=mesh,
        )
    except ValueError as err:
        return _error(str(err))
    print(f"done: {run_dir} (best member: {run_dir / 'best'})")
    return 0


def _evaluate(args) -> int:
    import jax

    from jaxplatoon.config import PlatoonConfig
    from jaxplatoon.evaluation import eval_markdown, evaluate_controllers

    if args.run_dir is None:
        if args.controller not in BUILTIN:
            return _error(
                f"unknown controller {args.controller!r}; built-in: {sorted(BUILTIN)} "
                "(or give --run-dir)"
            )
        ev = evaluate_controllers(
            {args.controller: args.controller}, PlatoonConfig(), jax.random.key(1234)
        )
        print(eval_markdown(ev))
        return 0
    from jaxplatoon.ppo.checkpoint import load_run
    from jaxplatoon.ppo.train import trained_policy

    try:
        cfg, runner = load_run(args.run_dir, report=lambda s: print(s, file=sys.stderr))
    except ValueError as err:
        return _error(str(err))
    ev = evaluate_controllers(
        {cfg.controller: trained_policy(runner, cfg), "car_following": "car_following"},
        cfg.platoon,
        jax.random.key(1234),
    )
    print(eval_markdown(ev))
    return 0


def _si_eval(args) -> int:
    import json

    import jax

    from jaxplatoon.io import atomic_write_text, markdown_table
    from jaxplatoon.si.evaluate import mse_table

    if args.steps < 1 or args.platoons < 1:
        return _error("--steps and --platoons must be >= 1")
    names = {"identical": "identical OVM", "heterogeneous": "heterogeneous OVM", "idm": "IDM"}
    rows = mse_table(
        jax.random.key(args.seed),
        steps=args.steps,
        num_platoons=args.platoons,
        drivers=tuple(names[d] for d in args.drivers),
    )
    cols = [
        "drivers",
        "estimator",
        "mse_vehicle_1",
        "mse_vehicle_3",
        "mse_vehicle_4",
        "paper_vehicle_4",
    ]
    lines = [
        "# Acceleration-prediction MSE (m^2/s^4), held-out 200-step rollouts",
        "",
        f"Online training: {args.steps} steps x {args.platoons} platoons of the training "
        "scenario (head random walk, CAV car-following plus N(0, 0.5^2) exploration), paper "
        "hyperparameters (Adam 1e-4, batch 256, buffer 10,000; per-platoon models buffer "
        "2,000, batch 64; RLS forgetting 0.99, initial weights 0.5). "
        f"Command: `python -m jaxplatoon si-eval --steps {args.steps} --platoons "
        f"{args.platoons}`.",
        "",
        'The paper reports the MSE of "vehicle 4", but the authors\' `Compare_SI.py` scores '
        "their first follower model, vehicle 3 here: `paper_vehicle_4` may belong to either "
        "follower column.",
        "",
        markdown_table(cols, rows, lambda x: f"{x:.2e}" if isinstance(x, float) else str(x)),
    ]
    out = Path(args.out)
    atomic_write_text(out / "si_mse.json", json.dumps(rows, indent=2))
    atomic_write_text(out / "si_mse.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


class _Watchdog:
    """Dump every thread's Python stack to stderr each ``seconds`` while a command runs.

    A Python daemon thread calls ``faulthandler.dump_traceback`` holding the GIL, so no
    other thread's frames change under it. ``faulthandler.dump_traceback_later`` reads them
    from a C thread without the GIL and can crash a busy process (it segfaulted here while
    XLA compiled). A stalled run waits in XLA with the GIL released, so this thread runs.
    """

    def __init__(self, seconds: float):
        import threading

        self._seconds, self._stop = seconds, threading.Event()
        self._thread = threading.Thread(target=self._run, name="jaxplatoon-watchdog", daemon=True)

    def _run(self):
        import faulthandler

        while not self._stop.wait(self._seconds):
            print(f"jaxplatoon watchdog: stacks after {self._seconds:g} s", file=sys.stderr)
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()  # never fire during shutdown
        self._thread.join()


def compile_cache_dir() -> Path | None:
    """Where the CLI keeps compiled programs: None where ``JAX_COMPILATION_CACHE_DIR`` is
    set (JAX then uses it as it is), else ``$XDG_CACHE_HOME/jaxplatoon/xla``."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxplatoon" / "xla"


def _use_compile_cache() -> None:
    import jax

    folder = compile_cache_dir()
    if folder is not None:
        jax.config.update("jax_compilation_cache_dir", str(folder))
    if not os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
        # programs that compile in under a second are cheaper to compile than to look up
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _distributed(coordinator: str, num_processes: int, process_id: int) -> None:
    """``jax.distributed.initialize``; CPU devices talk through gloo."""
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if not args.no_compile_cache:
        _use_compile_cache()
    if args.watchdog is not None and not args.watchdog > 0:
        return _error(f"--watchdog must be > 0 seconds, got {args.watchdog}")
    if args.coordinator is not None:
        if args.num_processes is None or args.process_id is None:
            return _error("--coordinator needs --num-processes and --process-id")
        if not 0 <= args.process_id < args.num_processes:
            return _error(
                f"--process-id must be in [0, {args.num_processes}), got {args.process_id}"
            )
        _distributed(args.coordinator, args.num_processes, args.process_id)
    watchdog = _Watchdog(args.watchdog) if args.watchdog is not None else contextlib.nullcontext()
    with watchdog:
        if args.command == "train":
            return _train(args)
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "evaluate":
            return _evaluate(args)
        if args.command == "reproduce":
            return _reproduce(args)
        return _si_eval(args)
