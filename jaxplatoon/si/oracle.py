"""The oracle estimator: the true car-following model and scenario overrides (tests,
analysis, an upper bound on what identification can give the safety layer)."""

from __future__ import annotations

from jaxplatoon.si.base import Estimator, positions, stateless


def make(n: int, cav: int, per_platoon: bool = False) -> Estimator:
    """F_hat = what every HDV will do at this step (:func:`jaxplatoon.env.true_accelerations`)."""
    from jaxplatoon.env import true_accelerations

    return stateless(true_accelerations, len(positions(n, cav)), per_platoon)
