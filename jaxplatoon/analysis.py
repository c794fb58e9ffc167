"""The paper's analyses as pure, vectorised functions: case studies, safety regions,
collision steps and intervals over seeds.

Every function takes a policy ``(key, obs, state, params) -> (u, extras)`` (see
:mod:`jaxplatoon.controllers`) and :class:`~jaxplatoon.env.EnvParams`, and runs under
``jit``; a safety region is one vmapped call over its grid of disturbances.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import env as env_lib
from jaxplatoon.barriers import barrier_values
from jaxplatoon.collisions import first_collision
from jaxplatoon.rollout import Trajectory, rollout
from jaxplatoon.scenarios import grid_cell, no_disturbance

# The paper's safety-region grid: magnitude 0-6 m/s^2 x duration 0-8 s, step 0.1.
REGION_MAGNITUDES = np.round(np.arange(61) * 0.1, 1)
REGION_DURATIONS = np.round(np.arange(81) * 0.1, 1)
# The paper's two safety regions as (vehicle, sign): HDV 1 brakes, HDV 3 surges (its case
# studies: jaxplatoon.scenarios.case_studies).
REGIONS = {"S1": (1, -1.0), "S2": (3, 1.0)}


def collision_step(traj: Trajectory) -> jax.Array:
    """The first step whose transition leaves a spacing <= 0 (0-based), or -1 for none.

    Step t moves state t to state t + 1, so a collision at step t shows in ``traj.s[t+1]``.
    """
    return first_collision(traj.s)[0]


def case_study(
    policy, params: env_lib.EnvParams, key, steps: int | None = None, state=None
) -> dict:
    """One platoon's rollout (from ``state``, default a reset) as the time series the
    paper plots.

    Returns arrays: ``t`` (T+1,) s; ``s``, ``v`` (T+1, n); ``a`` (T, n); ``u``, ``u_rl``,
    ``u_safe`` (T,) (``u_rl`` is what the policy asked for before the safety layer,
    ``u_safe = u - u_rl``); ``h_cav`` (T+1,), the CAV's barrier (``s_c - tau v_c`` for the
    paper's; :func:`jaxplatoon.barriers.barrier_values`); ``h_followers`` (T+1, n_f), the
    reduced-order ``h_j = s_j - s_c - tau (v_j - v_c)``; ``collision_step`` (), the first
    collision's step (-1: none), ``collision_by`` (n,), whose own gaps closed then
    (:func:`jaxplatoon.collisions.first_collision`), and ``cav`` (), the CAV's index.
    Several CAVs: ``u``, ``u_rl``, ``u_safe`` (T, k), ``h_cav`` (T+1, k) every CAV's
    barrier, ``h_followers`` every CAV's followers' (:func:`jaxplatoon.barriers.
    barrier_values`) and ``cav`` (k,) their indices.
    """
    T = params.episode_steps if steps is None else int(steps)
    traj = rollout(policy, key, params, T, state)
    h_cav, h_f = jax.vmap(lambda s, v: barrier_values(s, v, params))(traj.s, traj.v)
    step, by = first_collision(traj.s)
    u_safe = traj.extras.get("u_safe", jnp.zeros_like(traj.u))
    return {
        "t": jnp.arange(T + 1) * params.dt,
        "s": traj.s,
        "v": traj.v,
        "a": traj.a,
        "u": traj.u,
        "u_rl": traj.u - u_safe,
        "u_safe": u_safe,
        "h_cav": h_cav,
        "h_followers": h_f,
        "collision_step": step,
        "collision_by": by,
        "cav": jnp.asarray(params.cavs or params.cav, jnp.int32),
    }


STATE_SERIES = ("t", "s", "v", "h_cav", "h_followers")  # (T+1, ...): one entry per state
ACTION_SERIES = ("a", "u", "u_rl", "u_safe")  # (T, ...): one entry per step


def until_collision(study: dict) -> dict:
    """One :func:`case_study` (no batch axis) as NumPy arrays that end at its first
    collision: the states up to the one where a gap closed, the steps up to the one that
    closed it, and ``"collided"``, who ran into whom (None: no collision; then nothing is
    cut). What the simulator does after a collision (vehicles passing through each
    other) is not drawn."""
    from jaxplatoon.collisions import describe

    out = {k: np.asarray(v) for k, v in study.items()}
    step = int(out["collision_step"])
    cav = int(out["cav"]) if out["cav"].ndim == 0 else tuple(out["cav"].tolist())
    out["collided"] = describe(out["collision_by"], cav) if "collision_by" in out else None
    if step >= 0:
        for k in STATE_SERIES:
            out[k] = out[k][: step + 2]
        for k in ACTION_SERIES:
            out[k] = out[k][: step + 1]
    return out


def safety_region(
    policy,
    params: env_lib.EnvParams,
    key,
    *,
    vehicle: int,
    sign: float,
    magnitudes=REGION_MAGNITUDES,
    durations=REGION_DURATIONS,
    steps: int | None = None,
    by_vehicle: bool = False,
) -> jax.Array:
    """Boolean map (M, D): the platoon stays collision-free when ``vehicle`` accelerates at
    ``sign * magnitude`` for the first half of a ``duration`` window (then holds its speed;
    :func:`jaxplatoon.scenarios.grid_cell`), over a ``steps``-step episode. With
    ``by_vehicle`` instead (M, D, n): whose own gaps closed at each cell's first collision
    (:func:`jaxplatoon.collisions.first_collision`; all False where it is safe), for the
    map of each kind (:func:`jaxplatoon.collisions.kinds`).

    ``params`` is one scenario (head noise off: :func:`jaxplatoon.env.scenario_params`);
    every cell runs from the same key, so cells differ only in their disturbance.

    This is the authors' cell (``SafeRegion.py``, ``test_safe``): from equilibrium, the
    head at constant speed, a cell is unsafe when some spacing becomes negative within 400
    steps; the window's first half accelerates, the second holds (``ovm.py``). They test
    ``spacing < 0`` and we ``<= 0`` (:func:`collision_step`), which differ only on a set
    of measure zero.
    """
    T = params.episode_steps if steps is None else int(steps)
    M, D = jnp.meshgrid(jnp.asarray(magnitudes), jnp.asarray(durations), indexing="ij")
    cells = jax.vmap(lambda m, d: grid_cell(vehicle, m, d, sign, params.dt))(M.ravel(), D.ravel())

    def cell(disturbance):
        traj = rollout(policy, key, params.replace(disturbance=disturbance), T)
        step, by = first_collision(traj.s)
        return by if by_vehicle else step < 0

    out = jax.vmap(cell)(cells)
    return out.reshape(*M.shape, *out.shape[1:])


def safe_durations(safe, durations=REGION_DURATIONS) -> np.ndarray:
    """Per magnitude, the longest duration d such that every cell up to d is safe (M,);
    0 where even the shortest window collides."""
    safe = np.asarray(safe, bool)
    n_ok = np.cumprod(safe, axis=-1).sum(-1)
    d = np.asarray(durations, np.float64)
    return np.where(n_ok > 0, d[np.maximum(n_ok - 1, 0)], 0.0)


def region_summary(safe, durations=REGION_DURATIONS) -> dict:
    """Safe cells, their share in percent, and the safe duration per magnitude."""
    safe = np.asarray(safe, bool)
    return {
        "safe_cells": int(safe.sum()),
        "cells": int(safe.size),
        "safe_percent": float(100.0 * safe.mean()),
        "safe_duration_s": safe_durations(safe, durations).tolist(),
    }


def paper_regions(
    policy, params, key, *, magnitudes, durations, steps=None, by_vehicle=False
) -> jax.Array:
    """The paper's two safety regions (:data:`REGIONS`: HDV 1 brakes, HDV 3 surges) of one
    policy as one vmapped :func:`safety_region` call: boolean (2, M, D), in REGIONS order
    (with ``by_vehicle``, (2, M, D, n): who collided in each cell). ``params`` are any
    EnvParams of the platoon; the scenario is set here."""
    base = env_lib.scenario_params(params, no_disturbance())  # each cell sets its own
    vehicles = jnp.array([v for v, _ in REGIONS.values()])
    signs = jnp.array([s for _, s in REGIONS.values()])

    def one(v, s):
        return safety_region(
            policy,
            base,
            key,
            vehicle=v,
            sign=s,
            magnitudes=magnitudes,
            durations=durations,
            steps=steps,
            by_vehicle=by_vehicle,
        )

    return jax.vmap(one)(vehicles, signs)


# Student-t 97.5 % quantiles for 1..30 degrees of freedom (two-sided 95 % intervals).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def mean_ci(x, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean over ``axis`` and the half-width of its 95 % Student-t interval (NaN for a
    single sample: an interval needs at least two seeds)."""
    x = np.asarray(x, np.float64)
    n = x.shape[axis]
    mean = x.mean(axis=axis)
    if n < 2:
        return mean, np.full_like(mean, np.nan)
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    return mean, t * x.std(axis=axis, ddof=1) / np.sqrt(n)


def fmt_ci(values, digits: int = 3) -> str:
    """``mean ± half-width`` of the 95 % interval over seeds (the mean alone for one)."""
    m, h = mean_ci(np.asarray(values, np.float64))
    if np.ndim(m):
        raise ValueError("expected one value per seed")
    if np.isnan(h):
        return f"{m:.{digits}g}"
    if h <= 1e-9 * max(1.0, abs(m)):  # equal seeds: the round-off of their spread, not data
        h = 0.0
    return f"{m:.{digits}g} ± {h:.2g}"
