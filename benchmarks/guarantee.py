"""The hard guarantee at scale: the CAV's CBF against a million adversarial episodes.

The adversary (:func:`jaxplatoon.falsify.guarantee`) is an evolution strategy that
minimises the episode's smallest ``h_c = s_c - tau v_c`` over piecewise-constant overrides
of every HDV and the head in [-6, 6] m/s^2, perturbed initial states, drivers within the
heterogeneous ranges, and the CAV's own command ``u_rl`` in [a_min, a_max] (1-s segments
over the 400-step episode), restarted every 25 generations. The safety layer (IPM, the
paper's initial gains) filters the command with the oracle estimate (the true HDV
accelerations); then with the nominal (1, 1, 1) and the learned estimate (trained online
for ``--si-steps`` steps on 64 platoons) on fewer episodes. Every step is checked: a
violation is a step with a feasible QP and ``h_c >= -1e-4`` m before it, ``h_c < -1e-4``
after it. A throughput row first compares one device with the batch split over every
host device, on the same episodes.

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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=10**6, help="with the oracle estimate")
    ap.add_argument("--other-episodes", type=int, default=10**5, help="nominal and learned")
    ap.add_argument("--batch", type=int, default=8192)
    ap.add_argument("--throughput-generations", type=int, default=8)
    ap.add_argument("--si-steps", type=int, default=2000)
    args = ap.parse_args()
    params = jp.make_params()
    meta = machine()
    devices = jax.device_count()
    rows = []
    # throughput: the same generations on one device and split over every device
    for split in [False, True] if devices > 1 else [False]:
        r = falsify.guarantee(
            params, jax.random.key(0), episodes=args.throughput_generations * args.batch,
            batch=args.batch, split=split,
        )  # fmt: skip
        rows.append(
            {
                "run": f"throughput, {devices if split else 1} device(s)",
                "estimate": "oracle",
                "episodes": r["episodes"],
                "episodes_per_s": r["episodes_per_s"],
                "steady_episodes_per_s": r["steady_episodes_per_s"],
                "first_generation_s": r["first_generation_seconds"],
                "wall_s": r["seconds"],
                "violations": r["violations"],
            }
        )
    print(rows, flush=True)
    examples = {}
    for name, layer in layers(args.si_steps).items():
        episodes = args.episodes if name == "oracle" else args.other_episodes
        r = falsify.guarantee(
            params, jax.random.key(1), layer=layer, episodes=episodes, batch=args.batch,
            split=devices > 1, report=lambda m, name=name: print(f"{name}: {m}", flush=True),
        )  # fmt: skip
        examples[name] = {k: r[k] for k in ("infeasible_examples", "violation_examples")}
        rows.append(
            {
                "run": "guarantee",
                "estimate": name,
                "episodes": r["episodes"],
                "episodes_per_s": r["episodes_per_s"],
                "steady_episodes_per_s": r["steady_episodes_per_s"],
                "wall_s": r["seconds"],
                "first_generation_s": r["first_generation_seconds"],
                "checked_steps": r["checked"],
                "violations": r["violations"],
                "infeasible_steps": r["infeasible"],
                "infeasible_leader_beyond_a_min": r["infeasible_leader_beyond_a_min"],
                "episodes_with_infeasible": r["episodes_with_infeasible"],
                "episodes_colliding": r["collided"],
                "min_h_cav": r["min_h_cav"],
                "min_h_cav_after_collisions": r["min_h_cav_after_collisions"],
                "min_h_cav_checked": r["min_h_cav_checked"],
            }
        )
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "guarantee_examples.json").write_text(json.dumps(examples, indent=1))
    notes = (
        f"{args.batch} episodes per generation of 400 steps, n = 5; the safety layer's IPM "
        f"with the paper's initial gains; {devices} host device(s). violations: steps with "
        "a feasible QP and h_c >= -1e-4 m before, h_c < -1e-4 m after. infeasible_steps: "
        "QPs with no action in [a_min, a_max] meeting the hard rows (the layer brakes at "
        "a_min); infeasible_leader_beyond_a_min: of those, steps where the preceding "
        "vehicle brakes harder than a_min (an override down to -6 m/s^2). episodes_colliding: "
        "episodes where some spacing reaches 0. min_h_cav: up to the first collision, "
        "infeasible steps included (the adversary's objective); min_h_cav_after_collisions: "
        "over every step, the episode running on through collisions (every step is "
        "checked); min_h_cav_checked: after checked steps. The "
        "throughput rows run the same generations on 1 device and split over every device; "
        "steady_episodes_per_s leaves out the first generation (it compiles)."
    )
    cols = ["run", "estimate", "episodes", "episodes_per_s", "steady_episodes_per_s", "wall_s",
            "first_generation_s",
            "checked_steps", "violations", "infeasible_steps", "infeasible_leader_beyond_a_min",
            "episodes_with_infeasible", "episodes_colliding", "min_h_cav",
            "min_h_cav_after_collisions", "min_h_cav_checked"]  # fmt: skip
    save("guarantee", meta, rows, cols, notes)


if __name__ == "__main__":
    main()
