"""Our simulator against SUMO's: every vehicle driven by IDM with the same parameters.

The CAV drives by IDM too (the car-following controller, SUMO's IDM driver there). SUMO's
IDM integrates its speed in ``ceil(dt / stepping)`` sub-steps (``stepping`` 0.25 s by
default: one sub-step at our dt of 0.1 s), so its speed update is our explicit Euler
``v + dt a``; its ``minGap`` is IDM's s0 and its gaps are bumper to bumper, as our
spacings. What differs is the position update: SUMO moves a vehicle by its speed at t + 1,
we by its speed at t (``PlatoonConfig.position_update``). A position then differs by
``dt (v(t) - v(0))`` and a gap by dt times the change of the relative speed (1 m where
HDV 1 brakes by 10 m/s); with ``position_update="semi_implicit"`` the two simulators agree
to float32 round-off.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxplatoon.config import PlatoonConfig
from jaxplatoon.sumo import drive

SCENARIOS = ("training", "S1_hdv1_brakes", "S1_head_brakes", "S2_hdv3_surges", "S2_hdv4_surges")


def idm_agreement(scenario: str, position_update="semi_implicit", key=None, steps=None) -> dict:
    """Both simulators' IDM platoon through ``scenario``: the largest gap and speed
    differences over the episode (m, m/s; up to the shorter episode where one collides),
    each vehicle's, and both episodes' lengths and collisions."""
    platoon = PlatoonConfig(model="idm", position_update=position_update)
    params = drive.scenario_params(platoon, scenario)
    agent = drive.builtin_agent("car_following")
    steps = params.episode_steps if steps is None else steps
    key = jax.random.key(0) if key is None else key
    S, V, _, _, v_head, overrides = drive.run_ours(agent, params, steps, key)
    S2, V2, _, _, _ = drive.run_sumo(agent, params, platoon, "idm", v_head, overrides)
    k = min(len(S), len(S2))
    gap = np.abs(S[:k, 1:] - S2[:k, 1:]).max(axis=0)
    speed = np.abs(V[:k] - V2[:k]).max(axis=0)
    return {
        "scenario": scenario,
        "position_update": position_update,
        "max_gap_error": float(gap.max()),
        "max_speed_error": float(speed.max()),
        "gap_error": gap.tolist(),  # vehicles 1..n-1
        "speed_error": speed.tolist(),  # vehicles 0..n-1
        "steps": {"ours": len(S) - 1, "sumo": len(S2) - 1},
        "collided": {"ours": bool(np.any(S[-1, 1:] <= 0)), "sumo": bool(np.any(S2[-1, 1:] <= 0))},
    }
