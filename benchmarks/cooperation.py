"""Cooperating CAVs against independent ones (``PlatoonConfig.cooperation``): 8 vehicles
with CAVs 2, 3 and 4 (each behind a CAV but the first), the paper barrier (whose
feasibility row reads the leader's acceleration), the IPM, the oracle estimate of the
drivers, every CAV commanding its car-following acceleration plus 3 m/s^2 (so that the
layer has to hold it back), 300 steps, no head noise. Per case and mode: each CAV's
minimum barrier h_c, the smallest gap, and whether any gap closed.

Run: ``python benchmarks/cooperation.py``. Writes ``results/cooperation.json`` / ``.md``.
"""

from __future__ import annotations

import jax
import numpy as np
from _common import machine, save

import jaxplatoon as jp
from jaxplatoon import env, safety, si
from jaxplatoon.controllers import car_following
from jaxplatoon.multi import evaluate as multi_eval
from jaxplatoon.multi import layer
from jaxplatoon.rollout import rollout

CASES = {
    "HDV 1 brakes at -5 m/s^2 for 5 s": jp.brake_ahead(
        vehicle=1, decel=5.0, t_brake=5.0, t_hold=2.0
    ),  # fmt: skip
    "the head brakes at -5 m/s^2 for 6 s": jp.brake_ahead(
        vehicle=0, decel=5.0, t_brake=6.0, t_hold=2.0
    ),  # fmt: skip
}


def run(mode: str, disturbance) -> dict:
    pc = jp.PlatoonConfig(n=8, cavs=(2, 3, 4), barrier="paper", cooperation=mode)
    p = env.scenario_params(env.make_params(pc), disturbance)
    act, theta, est = safety.make_safe_action("ipm"), layer.initial_theta(p), si.make("oracle", pc)

    def policy(key, obs, state, params):
        u, _ = car_following(key, obs, state, params)
        f_hat = est.predict(None, state, params)
        return layer.cav_actions(act, theta, u + 3.0, state, f_hat, params)[0], {}

    m = jax.jit(lambda k: multi_eval.metrics(rollout(policy, k, p, 300), p))(jax.random.key(0))
    return {
        "min_h_cav": [round(float(x), 3) for x in np.asarray(m["min_h_cav"])],
        "min_gap": float(np.min(np.asarray(m["min_spacing"]))),
        "collision": bool(m["collision"]),
    }


def main() -> None:
    rows = []
    for case, d in CASES.items():
        for mode in ("independent", "cooperative"):
            r = run(mode, d)
            rows.append({"case": case, "cooperation": mode,
                         "min_h_c (CAVs 2, 3, 4)": " / ".join(f"{x:.2f}" for x in r["min_h_cav"]),
                         "min_gap": r["min_gap"], "collision": r["collision"]})  # fmt: skip
            print(rows[-1], flush=True)
    columns = ["case", "cooperation", "min_h_c (CAVs 2, 3, 4)", "min_gap", "collision"]
    notes = ("8 vehicles, CAVs 2, 3, 4, the paper barrier, IPM, oracle SI, each CAV commanding "
             "its car-following acceleration + 3 m/s^2, 300 steps, no head noise.")  # fmt: skip
    save("cooperation", machine(), rows, columns, notes)


if __name__ == "__main__":
    main()
