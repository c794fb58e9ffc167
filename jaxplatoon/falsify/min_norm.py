"""Minimum-norm collisions: per disturbed vehicle, the smallest override profile found
that makes a spacing reach 0."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

from jaxplatoon.falsify.search import Problem, _timed, search
from jaxplatoon.falsify.space import NORMS, norms_of, stack, task


class Collision(NamedTuple):
    """The smallest colliding disturbance found for one vehicle and norm (None: none in the
    bounds)."""

    norm: float
    radius: float  # of the ball it was found in
    y: np.ndarray


def _ball_tasks(lay, n: int, targets, batches, single: bool):
    """The tasks of one round: per member, a ball of each ``(vehicle, norm), radius``."""
    tasks = [
        stack([task(lay, n, targets=targets, vehicles=(p[0],), perturb=False, norm=p[1],
                    radius=rad) for p, rad in batch])
        for batch in batches
    ]  # fmt: skip
    return tasks[0] if single else stack(tasks)


def min_norm(
    prob: Problem,
    key,
    *,
    vehicles=None,
    norms=NORMS,
    radii: int = 12,
    rounds: int = 2,
    budget: int = 256,
    searcher: str = "gradient",
    targets=None,
    report=None,
):
    """Per disturbed vehicle and norm, the smallest override profile found that makes one
    of ``targets``' spacings (default: the CAV's and its followers') reach 0, with nominal
    drivers and initial state: ``{vehicle: {norm: Collision or None}}``, a list of them
    (one per member) where ``prob.members`` is set.

    Round one searches balls of ``radii`` radii up to the bounds' largest (L-infinity: the
    larger |accel| bound; L2: that over the whole window). Each further round searches
    ``radii`` radii between the largest clean radius and the smallest colliding one, or,
    where nothing collided yet, round one's radii again from new starts. Every ball gets
    ``budget`` episodes of ``searcher``; all balls of a round (of every member) are one
    program.
    """
    lay, n, c = prob.lay, prob.params.n, prob.params.cav
    M = 1 if prob.members is None else prob.members
    vehicles = lay.vehicles if vehicles is None else tuple(vehicles)
    targets = tuple(range(c, n)) if targets is None else tuple(targets)
    a_max = max(abs(x) for x in prob.space.accel)
    top = {"linf": a_max, "l2": a_max * math.sqrt(lay.segments * prob.segment_s)}
    pairs = [(v, nm) for v in vehicles for nm in norms]
    lo = [{p: 0.0 for p in pairs} for _ in range(M)]
    hi = [{p: top[p[1]] for p in pairs} for _ in range(M)]
    best: list[dict] = [{p: None for p in pairs} for _ in range(M)]
    norm_of = jax.jit(jax.vmap(lambda y, t: norms_of(lay, prob.to_z(y, t), t, prob.segment_s)))
    for r in range(rounds):
        grids = [
            [(p, np.linspace(lo[m][p], hi[m][p], radii + 1)[1:]) for p in pairs] for m in range(M)
        ]
        batches = [[(p, float(rad)) for p, g in grid for rad in g] for grid in grids]
        tasks = _ball_tasks(lay, n, targets, batches, prob.members is None)
        found, seconds = _timed(
            lambda r=r, tasks=tasks: search(
                prob, searcher, jax.random.fold_in(key, r), tasks, budget
            )
        )
        if prob.members is None:
            found, tasks = jax.tree.map(lambda x: x[None], (found, tasks))
        value = np.asarray(found.value)
        for m in range(M):
            task_m = jax.tree.map(lambda x, m=m: x[m], tasks)
            linf, l2 = map(np.asarray, norm_of(found.y[m], task_m))
            for i, (p, rad) in enumerate(batches[m]):
                b = best[m][p]
                if value[m, i] > 0:
                    if b is None or rad < b.radius:
                        lo[m][p] = max(lo[m][p], rad)
                    continue
                size = float(linf[i] if p[1] == "linf" else l2[i])
                if b is None or size < b.norm:
                    best[m][p] = Collision(size, rad, np.asarray(found.y[m, i]))
            for p in pairs:
                if best[m][p] is not None:
                    hi[m][p] = best[m][p].radius
                    lo[m][p] = min(lo[m][p], hi[m][p])
                else:
                    lo[m][p], hi[m][p] = 0.0, top[p[1]]
        if report is not None:
            hits = sum(b[p] is not None for b in best for p in pairs)
            report(
                f"minimum-norm collisions, round {r + 1}: {M} x {len(batches[0])} balls x "
                f"{budget} episodes ({searcher}), {seconds:.1f} s; {hits}/{M * len(pairs)} "
                "(member, vehicle, norm) cases collide"
            )
    out = [{v: {nm: b[(v, nm)] for nm in norms} for v in vehicles} for b in best]
    return out[0] if prob.members is None else out
