"""The robust barrier's guarantee with several CAVs, at scale (:mod:`jaxplatoon.multi.
guarantee`): random adversarial episodes where every human driver (the head too) does a
random piecewise-constant acceleration in [-b_lead, a_max + 5] (1-s segments) and every
CAV's RL command is random in [a_min, a_max], through each CAV's own robust layer (IPM).
Counted over the CAVs that start inside their robust safe set: those that leave it and
those whose own gap closes (the guarantee says 0 of each), and the infeasible QPs. The
paper barrier's layer on the same episodes and the same h_r shows that the count can be
non-zero.

Run: ``python benchmarks/multi_guarantee.py [--episodes 1000000]``. Writes
``results/multi_guarantee.json`` / ``.md``.
"""

from __future__ import annotations

import argparse
import time

import jax
from _common import machine, save

import jaxplatoon as jp
from jaxplatoon.multi.guarantee import guarantee


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=1_000_000)
    ap.add_argument("--other-episodes", type=int, default=100_000, help="the other rows'")
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    rows = []
    cases = [
        ("robust", 5.0, 10, (2, 5, 8), args.episodes),
        ("robust", 5.0, 8, (2, 3, 4), args.other_episodes),  # CAVs behind CAVs
        ("robust", 5.0, 20, (3, 9, 15), args.other_episodes),
        ("paper", 5.0, 10, (2, 5, 8), args.other_episodes),
    ]
    for barrier, b_lead, n, cavs, episodes in cases:
        pc = jp.PlatoonConfig(n=n, cavs=cavs, barrier=barrier, b_lead=b_lead)
        t0 = time.perf_counter()
        out = guarantee(pc, jax.random.key(0), episodes=episodes, steps=args.steps)
        wall = time.perf_counter() - t0
        rows.append({"barrier": barrier, "b_lead": b_lead, "vehicles": n,
                     "cavs": ",".join(map(str, cavs)), **out, "wall_s": wall,
                     "episodes_per_s": episodes / wall})  # fmt: skip
        print(rows[-1], flush=True)
    columns = ["barrier", "b_lead", "vehicles", "cavs", "episodes", "cavs_inside",
               "left_safe_set", "cav_at_fault_inside", "infeasible", "collided", "wall_s",
               "episodes_per_s"]  # fmt: skip
    notes = (f"{args.steps}-step episodes from random states (spacings 0.4-1.6 s*, speeds v* "
             "± 8 m/s); every driver's acceleration random in [-b_lead, a_max + 5] per 1-s "
             "segment, every CAV's command random in [a_min, a_max]; counts over the CAVs "
             "starting inside the robust safe set (cavs_inside); collided: episodes where "
             "any gap closed (the drivers' own collisions included).")  # fmt: skip
    save("multi_guarantee", machine(), rows, columns, notes)


if __name__ == "__main__":
    main()
