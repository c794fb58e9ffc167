"""``python -m jaxplatoon sumo``: a controller among SUMO's drivers, beside our simulator.

Examples::

    python -m jaxplatoon sumo --pretrained safe_rl_si --scenario S2 --drivers idm
    python -m jaxplatoon sumo --run-dir runs/x --scenario training --drivers krauss
    python -m jaxplatoon sumo --controller car_following --drivers eidm --out sumo_cf

Bad input (SUMO not installed, an unknown driver model or scenario, a platoon SUMO cannot
place) is a one-line error and exit code 2; a SUMO error mid-run stops with SUMO's message
and writes nothing.
"""

from __future__ import annotations

import jax

from jaxplatoon.sumo.world import DRIVERS, STEP_METHODS


def add_arguments(p) -> None:
    from jaxplatoon.sumo.drive import scenario_names
    from jaxplatoon.trained import add_trained_options

    add_trained_options(p, "driven")
    p.add_argument(
        "--controller", default="car_following", help="a built-in controller when no "
        "--run-dir or --pretrained is given (car_following: SUMO's driver drives the CAV "
        "too); with one, a shield (ppo_shielded)",
    )  # fmt: skip
    p.add_argument("--scenario", default="S2", choices=scenario_names(),
                   help="training (the head's random walk), a case study, or S1/S2 "
                   "(HDV 1 brakes, HDV 3 surges)")  # fmt: skip
    p.add_argument(
        "--drivers",
        default="idm",
        choices=sorted(DRIVERS),
        help="SUMO's car-following model of the HDVs (idm: ours, IDMConfig)",
    )
    p.add_argument(
        "--step-method",
        default="euler",
        choices=STEP_METHODS,
        help="SUMO's update (euler: semi-implicit, SUMO's default)",
    )
    p.add_argument("--seed", type=int, default=0, help="the head's random walk and SUMO's seed")
    p.add_argument("--out", default="sumo_out", help="folder of the files")


def _agent(args):
    from jaxplatoon.config import PlatoonConfig
    from jaxplatoon.sumo.drive import builtin_agent, trained_agent
    from jaxplatoon.trained import from_args, load_parts

    trained = from_args(args, load=load_parts)
    if trained is None:
        return args.controller, builtin_agent(args.controller), PlatoonConfig()
    cfg, parts = trained
    return cfg.controller, trained_agent(cfg, parts), cfg.platoon


def run(args) -> int:
    from jaxplatoon.sumo.report import compare_worlds, table, write
    from jaxplatoon.sumo.world import api

    api()  # SUMO installed, before anything is loaded or compiled
    name, agent, platoon = _agent(args)
    key = jax.random.key(args.seed)
    result = compare_worlds(
        agent, platoon, args.scenario, args.drivers, key, args.seed, args.step_method
    )
    meta = {"controller": name, "scenario": args.scenario, "drivers": args.drivers,
            "step_method": args.step_method, "seed": args.seed}  # fmt: skip
    write(args.out, result, platoon, meta)
    print(table(result, platoon, args.drivers))
    print(f"wrote {args.out}/sumo.json, sumo.md, sumo.png, trajectories.npz")
    return 0
