"""The SUMO bridge's speed against our simulator on the same episodes.

The training scenario (the head's random walk, key 0), 400 steps, one platoon:

- **SUMO world**: :class:`jaxplatoon.sumo.SumoWorld` stepped with every HDV and the CAV
  SUMO's IDM drivers and the head's speeds replayed (SUMO in process, libsumo), start and
  placement excluded: what the bridge costs per step;
- **bridge loop**: :func:`jaxplatoon.sumo.drive.run_sumo`, the controller read and applied
  at every step (the car-following CAV, then the shipped safe_rl_si with its layer and
  online SI), SUMO started each episode;
- **our loop**: :func:`jaxplatoon.sumo.drive.run_ours`, the same loop on our simulator;
- **our simulator**: :func:`jaxplatoon.simulate`, one jitted scan over the episode, for
  one platoon and for 1,024 at once (platoon-steps per second).

Each row is the best of 3 episodes after a warm-up one (the compile), with its ratio to
the SUMO world's steps per second. Run: ``python benchmarks/sumo_bridge.py`` (needs the
sumo extra).
"""

from __future__ import annotations

import time

import jax
import numpy as np
from _common import machine, save

import jaxplatoon as jp
from jaxplatoon.sumo import drive
from jaxplatoon.sumo.world import SumoWorld, sumo_version

STEPS = 400
BATCH = 1024


def best(fn, repeats: int = 3) -> float:
    """Best seconds of ``fn()`` over ``repeats`` calls after a warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def sumo_world_seconds(platoon, params, v_head) -> float:
    eq = jp.equilibrium(params)
    driven = np.zeros(platoon.n, bool)
    driven[0] = True
    target = np.full(platoon.n, np.nan)

    def episode():
        with SumoWorld(platoon, "idm", eq.s, eq.v, driven) as world:
            t0 = time.perf_counter()
            for t in range(STEPS):
                target[0] = v_head[t + 1]
                world.step(target)
            return time.perf_counter() - t0

    episode()
    return min(episode() for _ in range(3))


def main():
    platoon = jp.PlatoonConfig(model="idm", position_update="semi_implicit")
    params = drive.scenario_params(platoon, "training")
    key = jax.random.key(0)
    cf = drive.builtin_agent("car_following")
    _, _, _, _, v_head, ov = drive.run_ours(cf, params, STEPS, key)
    from jaxplatoon.pretrained import load_pretrained

    ctrl = load_pretrained("safe_rl_si")
    si_agent = drive.trained_agent(ctrl.config, ctrl.parts)
    si_params = drive.scenario_params(ctrl.config.platoon, "training")
    _, _, _, _, si_head, si_ov = drive.run_ours(si_agent, si_params, STEPS, key)
    one = jax.random.split(key, 1)
    many = jax.random.split(key, BATCH)

    def simulate(keys):
        return lambda: jax.block_until_ready(jp.simulate("car_following", params, keys)[1])

    seconds = {
        ("SUMO world", "SUMO IDM (CAV too)", 1): sumo_world_seconds(platoon, params, v_head),
        ("bridge loop", "car_following", 1): best(
            lambda: drive.run_sumo(cf, params, platoon, "idm", v_head, ov)
        ),
        ("bridge loop", "safe_rl_si (layer, online SI)", 1): best(
            lambda: drive.run_sumo(si_agent, si_params, ctrl.config.platoon, "idm", si_head, si_ov)
        ),
        ("our loop", "car_following", 1): best(lambda: drive.run_ours(cf, params, STEPS, key)),
        ("our loop", "safe_rl_si (layer, online SI)", 1): best(
            lambda: drive.run_ours(si_agent, si_params, STEPS, key)
        ),
        ("our simulator (jitted scan)", "car_following", 1): best(simulate(one)),
        ("our simulator (jitted scan)", "car_following", BATCH): best(simulate(many)),
    }
    base = STEPS / seconds[("SUMO world", "SUMO IDM (CAV too)", 1)]
    rows = []
    for (what, controller, platoons), s in seconds.items():
        rate = STEPS * platoons / s
        rows.append({"what": what, "controller": controller, "platoons": platoons,
                     "episode_s": s, "platoon_steps_per_s": rate,
                     "ratio_to_sumo_world": rate / base})  # fmt: skip
    meta = dict(machine(), sumo=sumo_version(), steps=STEPS)
    notes = (
        f"SUMO {meta['sumo']} in process (libsumo); the training scenario, {STEPS} steps; "
        "best of 3 episodes after a warm-up. Ratios to the SUMO world's steps/s."
    )
    save("sumo_bridge", meta, rows, list(rows[0]), notes)


if __name__ == "__main__":
    main()
