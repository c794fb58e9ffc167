"""The hard guarantee at scale: the CAV's barrier against a million adversarial episodes.

The adversary (:func:`jaxplatoon.falsify.guarantee`) is an evolution strategy that
minimises the episode's smallest CAV barrier ``h_c`` over piecewise-constant overrides of
every HDV and the head in [-6, 6] m/s^2, perturbed initial states, drivers within the
heterogeneous ranges, and the CAV's own command ``u_rl`` in [a_min, a_max] (1-s segments
over the 400-step episode), restarted every 25 generations. The car ahead of the CAV (HDV
1) is kept within [-b_lead, a_max] (:func:`jaxplatoon.falsify.bounded_lead_space`), the
robust barrier's one assumption. The safety layer (IPM, the initial gains ``train``
starts from, ``safety.initial_theta``: the paper's, the robust CAV row's 1/dt) filters
the command with each estimate: the oracle (the true HDV accelerations), the nominal
(1, 1, 1) model and the learned one (trained online for ``--si-steps`` steps on 64
platoons). Rows: the robust barrier (b_lead = 5 m/s^2) with the oracle on ``--episodes``
episodes and the nominal and learned estimates on ``--estimate-episodes``; on
``--sweep-episodes`` each: the paper's barrier with every
estimate under the same adversary, the robust barrier at b_lead = 6 and 8, and under the
unbounded adversary (HDV 1 down to -6 m/s^2, beyond its bound).
Collisions are counted by who ran into whom (:mod:`jaxplatoon.collisions`). A throughput
row first compares one device with the batch split over every host device.

Run: ``python benchmarks/guarantee.py [--episodes 1000000]`` (it starts with one host
device per core). Writes ``results/guarantee.json`` / ``.md`` and the infeasible steps'
examples to ``results/guarantee_examples.json``.
"""

from __future__ import annotations

import argparse
import json

from jaxplatoon.process import use_host_devices

use_host_devices()  # before JAX starts

import jax
from _common import RESULTS, machine, save

import jaxplatoon as jp
from jaxplatoon import falsify, si
from jaxplatoon.si.evaluate import train_online


def layers(si_steps: int):
    """The safety layer with each estimate: ``{name: base -> policy}``."""
    pc = jp.PlatoonConfig()
    nominal = si.make("nominal", pc)
    learned = si.make("learned", pc)
    state, _ = jax.jit(
        lambda k: train_online(k, learned, jp.make_params(pc), num_platoons=64, steps=si_steps)
    )(jax.random.key(3))
    return {
        "oracle": falsify.oracle_layer,
        "nominal": lambda base: jp.safe_policy(base, estimator=nominal, si_state=None),
        "learned": lambda base: jp.safe_policy(base, estimator=learned, si_state=state),
    }


COLUMNS = {  # row key -> the guarantee's result key
    "episodes": "episodes",
    "episodes_per_s": "episodes_per_s",
    "steady_episodes_per_s": "steady_episodes_per_s",
    "wall_s": "seconds",
    "first_generation_s": "first_generation_seconds",
    "checked_steps": "checked",
    "violations": "violations",
    "started_outside": "started_outside",
    "infeasible_steps": "infeasible",
    "infeasible_inside": "infeasible_inside",
    "episodes_colliding": "collided",
    "cav_at_fault": "collided_cav_at_fault",
    "cav_at_fault_inside": "collided_cav_at_fault_inside",
    "cav_rear_ended": "collided_cav_rear_ended",
    "other_collisions": "collided_other",
    "min_h_cav": "min_h_cav",
    "min_h_cav_checked": "min_h_cav_checked",
}


def runs(args):
    """``(run, barrier, b_lead, adversary, estimates, episodes)`` of every guarantee row."""
    every = ("oracle", "nominal", "learned")
    out = [("guarantee", "robust", 5.0, "bounded", ("oracle",), args.episodes)]
    out.append(("guarantee", "robust", 5.0, "bounded", every[1:], args.estimate_episodes))
    out.append(("the paper's barrier", "paper", 5.0, "bounded", every, args.sweep_episodes))
    out += [("b_lead sweep", "robust", b, "bounded", ("oracle",), args.sweep_episodes)
            for b in (6.0, 8.0)]  # fmt: skip
    out.append(("beyond the bound", "robust", 5.0, "unbounded", ("oracle",), args.sweep_episodes))
    return out


def merged(rows: list, examples: dict) -> tuple[list, dict]:
    """The saved table's rows with ``rows`` in place of those of the same run, barrier,
    b_lead, adversary and estimate, and the saved examples updated with ``examples``."""

    def key(r):
        return tuple(r.get(k) for k in ("run", "barrier", "b_lead", "adversary", "estimate"))

    new = {key(r): r for r in rows}
    saved = json.loads((RESULTS / "guarantee.json").read_text())["rows"]
    out = [new.pop(key(r), r) for r in saved] + list(new.values())
    path = RESULTS / "guarantee_examples.json"
    old = json.loads(path.read_text()) if path.is_file() else {}
    return out, old | examples


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=10**6, help="robust, oracle estimate")
    ap.add_argument("--estimate-episodes", type=int, default=10**6, help="robust, the others")
    ap.add_argument("--sweep-episodes", type=int, default=10**5, help="the other rows")
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--throughput-generations", type=int, default=8)
    ap.add_argument("--si-steps", type=int, default=2000)
    ap.add_argument(
        "--only", default="", help="comma-separated estimates: rerun only the robust "
        "guarantee rows of these (e.g. nominal,learned) and merge them into the saved table",
    )  # fmt: skip
    args = ap.parse_args()
    meta, devices, rows, examples = machine(), jax.device_count(), [], {}
    only = tuple(e for e in args.only.split(",") if e)
    # throughput: the same generations on one device and split over every device
    for split in ([False, True] if devices > 1 else [False]) if not only else []:
        r = falsify.guarantee(
            jp.make_params(jp.PlatoonConfig(barrier="paper")), jax.random.key(0),
            batch=args.batch, split=split,
            episodes=args.throughput_generations * args.batch,
        )  # fmt: skip
        row = {"run": f"throughput, {devices if split else 1} device(s)", "barrier": "paper"}
        rows.append(row | {k: r[COLUMNS[k]] for k in list(COLUMNS)[:5]} | {"estimate": "oracle"})
    print(rows, flush=True)
    layer_of = layers(args.si_steps)
    for run, barrier, b_lead, adversary, estimates, episodes in runs(args):
        if only:
            if (run, barrier, adversary) != ("guarantee", "robust", "bounded"):
                continue
            estimates = tuple(e for e in estimates if e in only)
        pc = jp.PlatoonConfig(barrier=barrier, b_lead=b_lead)
        space = falsify.SearchSpace(cav_command=True)
        space = falsify.bounded_lead_space(pc, space) if adversary == "bounded" else space
        for name in estimates:
            tag = f"{barrier}, b_lead {b_lead:g}, {adversary}, {name}"
            r = falsify.guarantee(
                jp.make_params(pc), jax.random.key(1), layer=layer_of[name], platoon=pc,
                space=space, episodes=episodes, batch=args.batch, split=devices > 1,
                report=lambda m, tag=tag: print(f"{tag}: {m}", flush=True),
            )  # fmt: skip
            examples[tag] = {k: r[k] for k in ("infeasible_examples", "violation_examples")}
            head = {"run": run, "barrier": barrier, "b_lead": b_lead, "adversary": adversary}
            rows.append(head | {"estimate": name} | {k: r[v] for k, v in COLUMNS.items()})
    RESULTS.mkdir(parents=True, exist_ok=True)
    if only:  # the saved rows and examples, these rows replaced
        rows, examples = merged(rows, examples)
    (RESULTS / "guarantee_examples.json").write_text(json.dumps(examples, indent=1))
    save(
        "guarantee",
        meta,
        rows,
        ["run", "barrier", "b_lead", "adversary", "estimate", *COLUMNS],
        NOTES.format(batch=args.batch, devices=devices),
    )


NOTES = (
    "{batch} episodes per generation of 400 steps, n = 5; the safety layer's IPM with the "
    "initial gains train starts from (the paper's; the robust CAV row's 1/dt, gamma = 1); "
    "{devices} host device(s). adversary: bounded keeps HDV 1 (the "
    "car ahead of the CAV) within [-b_lead, a_max], unbounded lets it brake to -6 m/s^2 "
    "like every other vehicle. h_c is the row's barrier (robust: h_r, docs/method.md; "
    "paper: s_c - tau v_c). violations: steps with a feasible QP and h_c >= -1e-4 m "
    "before, h_c < -1e-4 m after. started_outside: episodes whose initial state has h_c "
    "< 0 (the adversary perturbs it by up to 2 m and 2 m/s). infeasible_steps: QPs with "
    "no action in [a_min, a_max] meeting the hard rows (the layer brakes at a_min); "
    "infeasible_inside: of those, in episodes that start in the safe set. "
    "episodes_colliding: some spacing reaches 0; by who ran into whom at the first "
    "collision (one may be two kinds): cav_at_fault (the CAV into HDV 1; _inside: of the "
    "episodes that start in the safe set), cav_rear_ended (HDV 3 into the CAV), "
    "other_collisions (HDV 1 into the head, HDV 4 into HDV 3): the adversary drives the "
    "head and the followers at up to 6 m/s^2, so those it can always cause. min_h_cav: "
    "up to the first collision (the adversary's objective); min_h_cav_checked: after "
    "checked steps. The throughput rows run the same generations on 1 device and split "
    "over every device; steady_episodes_per_s leaves out the first generation (it "
    "compiles)."
)


if __name__ == "__main__":
    main()
