"""Train identification online on the training scenario and measure prediction error.

:func:`train_online` runs B platoons (head random walk, CAV by car-following plus a
little exploration noise) for T steps with auto-reset and feeds every valid transition to
the estimator, all in one ``lax.scan``. :func:`prediction_mse` rolls out held-out 200-step
episodes and returns the acceleration-prediction MSE per HDV position, the quantity the
paper reports for vehicle 4 (0.0019 learned, 0.0024 RLS).

With ``per_platoon=True`` the params carry a leading platoon axis (heterogeneous drivers)
and one model per platoon and position is trained on that platoon's data alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplatoon import controllers, env, si


def _actions(key, states, params, p_axis, cav_noise):
    def act(st, p):
        return controllers.car_following(None, None, st, p)[0]

    u = jax.vmap(act, in_axes=(0, p_axis))(states, params)
    return u + cav_noise * jax.random.normal(key, u.shape)


def train_online(
    key,
    kind: str,
    params: env.EnvParams,
    *,
    num_platoons: int = 64,
    steps: int = 2000,
    cav_noise: float = 0.5,
    per_platoon: bool = False,
    learned_cfg=si.LearnedSIConfig(),
    rls_cfg=si.RLSConfig(),
):
    """Online identification; returns ``(si_state, loss_history (steps, n_pos))``."""
    B = num_platoons
    p_axis = 0 if per_platoon else None
    k_init, k_reset, k_run = jax.random.split(key, 3)
    si_state = si.init(
        k_init,
        kind,
        params.n,
        params.cav,
        num_platoons=B,
        per_platoon=per_platoon,
        learned_cfg=learned_cfg,
        rls_cfg=rls_cfg,
    )
    _, states = jax.vmap(env.reset, in_axes=(0, p_axis))(jax.random.split(k_reset, B), params)
    opts = dict(learned_cfg=learned_cfg, rls_cfg=rls_cfg)

    def body(carry, k):
        states, si_state = carry
        k_pol, k_env, k_si = jax.random.split(k, 3)
        u = _actions(k_pol, states, params, p_axis, cav_noise)
        step = jax.vmap(env.step, in_axes=(0, 0, 0, p_axis))
        _, nxt, _, term, _, info = step(jax.random.split(k_env, B), states, u, params)
        x, y = jax.vmap(
            lambda st, a, p: si.transitions(st.s, st.v, st.v + p.dt * a, p), in_axes=(0, 0, p_axis)
        )(states, info["accel"], params)
        # x (B, n_pos, 3), y (B, n_pos); a terminal step's acceleration is still observed,
        # but a collision corrupts it, so those rows are dropped
        si_state, loss = si.observe_platoons(
            k_si, si_state, kind, x, y, ~term, per_platoon=per_platoon, params=params, **opts
        )
        return (nxt, si_state), loss

    (_, si_state), losses = jax.lax.scan(body, (states, si_state), jax.random.split(k_run, steps))
    return si_state, losses


def prediction_mse(
    key,
    si_state,
    kind: str,
    params,
    *,
    num_platoons: int = 64,
    steps: int = 200,
    cav_noise: float = 0.5,
    per_platoon: bool = False,
):
    """Acceleration-prediction MSE per position on held-out 200-step rollouts, (n_pos,)."""
    B = num_platoons
    p_axis = 0 if per_platoon else None
    k_reset, k_run = jax.random.split(key)
    _, states = jax.vmap(env.reset, in_axes=(0, p_axis))(jax.random.split(k_reset, B), params)
    pos = jnp.array(si.positions(params.n, params.cav))

    def body(states, k):
        k_pol, k_env = jax.random.split(k)
        u = _actions(k_pol, states, params, p_axis, cav_noise)
        f_hat = jax.vmap(
            lambda st, p, m: si.estimate(si.SIState(m), kind, st, p), in_axes=(0, p_axis, p_axis)
        )(states, params, si_state.models)
        _, nxt, _, _, _, info = jax.vmap(env.step_env, in_axes=(0, 0, 0, p_axis))(
            jax.random.split(k_env, B), states, u, params
        )
        return nxt, (f_hat[:, pos], info["accel"][:, pos])

    _, (f_hat, a_obs) = jax.lax.scan(body, states, jax.random.split(k_run, steps))
    return jnp.mean((f_hat - a_obs) ** 2, axis=(0, 1))


PAPER_MSE_VEHICLE_4 = {"learned": 0.0019, "rls": 0.0024}


def mse_table(key, *, steps: int = 5000, num_platoons: int = 64, eval_platoons: int = 64):
    """Acceleration-prediction MSE of learned SI and RLS under three driver populations.

    Rows: identical OVM drivers (the paper's setting, shared models), heterogeneous OVM
    drivers (one model per platoon), IDM drivers (shared). Each estimator is trained
    online for ``steps`` steps of ``num_platoons`` platoons of the training scenario with
    the default (paper) hyperparameters, then scored on held-out 200-step rollouts.
    Per-platoon models see one transition per step, so they use a smaller buffer (2,000)
    and minibatch (64); that also bounds their cost.
    """
    from jaxplatoon.config import PlatoonConfig
    from jaxplatoon.env import make_params

    populations = {
        "identical OVM": (make_params(PlatoonConfig()), False),
        "heterogeneous OVM": (
            jax.vmap(lambda k: make_params(PlatoonConfig(heterogeneous=True), key=k))(
                jax.random.split(jax.random.key(123), num_platoons)
            ),
            True,
        ),
        "IDM": (make_params(PlatoonConfig(model="idm")), False),
    }
    rows = []
    for name, (params, per_platoon) in populations.items():
        n_eval = num_platoons if per_platoon else eval_platoons
        for kind in ("learned", "rls"):
            k_train, k_eval = jax.random.split(jax.random.fold_in(key, len(rows)))
            lc = si.LearnedSIConfig(buffer=2000, batch=64) if per_platoon else si.LearnedSIConfig()
            state, _ = jax.jit(
                lambda k, p, kind=kind, pp=per_platoon, lc=lc: train_online(
                    k,
                    kind,
                    p,
                    num_platoons=num_platoons,
                    steps=steps,
                    per_platoon=pp,
                    learned_cfg=lc,
                )
            )(k_train, params)
            mse = jax.jit(
                lambda k, s, p, kind=kind, pp=per_platoon, ne=n_eval: prediction_mse(
                    k, s, kind, p, num_platoons=ne, per_platoon=pp
                )
            )(k_eval, state, params)
            pos = si.positions(params.n, params.cav)
            row = {"drivers": name, "estimator": kind}
            row.update({f"mse_vehicle_{j}": float(m) for j, m in zip(pos, mse, strict=True)})
            row["paper_vehicle_4"] = PAPER_MSE_VEHICLE_4[kind] if name == "identical OVM" else ""
            rows.append(row)
    return rows
