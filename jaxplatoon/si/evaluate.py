"""Train identification online on the training scenario and measure prediction error.

:func:`train_online` runs B platoons (head random walk, CAV by car-following plus a
little exploration noise) for T steps with auto-reset and feeds every valid transition to
the estimator, all in one ``lax.scan``. :func:`prediction_mse` rolls out held-out 200-step
episodes and returns the acceleration-prediction MSE per HDV position, the quantity the
paper reports for vehicle 4 (0.0019 learned, 0.0024 RLS).

With a per-platoon estimator the params carry a leading platoon axis (heterogeneous
drivers) and one model per platoon and position is trained on that platoon's data alone.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplatoon import controllers, env, si

# the --drivers names of the CLI and the populations they stand for
DRIVER_FLAGS = {"identical": "identical OVM", "heterogeneous": "heterogeneous OVM", "idm": "IDM"}
# per-platoon models see one transition per step: a smaller buffer and minibatch
PER_PLATOON_SI = {"buffer": 2000, "batch": 64}
CAV_NOISE = 0.5  # std of the exploration noise on the car-following CAV (m/s^2)
EVAL_STEPS = 200  # steps of a held-out rollout


def _actions(key, states, params, p_axis, cav_noise):
    def act(st, p):
        return controllers.car_following(None, None, st, p)[0]

    u = jax.vmap(act, in_axes=(0, p_axis))(states, params)
    return u + cav_noise * jax.random.normal(key, u.shape)


def train_online(
    key,
    estimator: si.Estimator,
    params: env.EnvParams,
    *,
    num_platoons: int = 64,
    steps: int = 2000,
    cav_noise: float = CAV_NOISE,
):
    """Online identification; returns ``(si_state, loss_history (steps, n_pos))``.

    With per-platoon models (``estimator.platoon_axis == 0``) ``params`` carries a leading
    platoon axis of size ``num_platoons`` (heterogeneous drivers).
    """
    B = num_platoons
    p_axis = estimator.platoon_axis
    k_init, k_reset, k_run = jax.random.split(key, 3)
    si_state = estimator.init(k_init, B)
    _, states = jax.vmap(env.reset, in_axes=(0, p_axis))(jax.random.split(k_reset, B), params)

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
        si_state, loss = estimator.observe(k_si, si_state, x, y, ~term)
        return (nxt, si_state), loss

    (_, si_state), losses = jax.lax.scan(body, (states, si_state), jax.random.split(k_run, steps))
    return si_state, losses


def predictions(
    key,
    estimator: si.Estimator,
    si_state,
    params,
    *,
    num_platoons: int = 64,
    steps: int = EVAL_STEPS,
    cav_noise: float = CAV_NOISE,
):
    """Held-out rollouts of the training scenario: ``(f_hat, a_obs)``, each
    (steps, num_platoons, n_pos), the estimate and the observed acceleration per position
    (:func:`jaxplatoon.si.positions`)."""
    B = num_platoons
    p_axis = estimator.platoon_axis
    k_reset, k_run = jax.random.split(key)
    _, states = jax.vmap(env.reset, in_axes=(0, p_axis))(jax.random.split(k_reset, B), params)
    pos = jnp.array(si.positions(params.n, params.cav))

    def body(states, k):
        k_pol, k_env = jax.random.split(k)
        u = _actions(k_pol, states, params, p_axis, cav_noise)
        f_hat = jax.vmap(estimator.predict, in_axes=(p_axis, 0, p_axis))(si_state, states, params)
        _, nxt, _, _, _, info = jax.vmap(env.step_env, in_axes=(0, 0, 0, p_axis))(
            jax.random.split(k_env, B), states, u, params
        )
        return nxt, (f_hat[:, pos], info["accel"][:, pos])

    _, (f_hat, a_obs) = jax.lax.scan(body, states, jax.random.split(k_run, steps))
    return f_hat, a_obs


def prediction_mse(key, estimator: si.Estimator, si_state, params, **kwargs):
    """Acceleration-prediction MSE per position on held-out 200-step rollouts, (n_pos,);
    keywords as :func:`predictions`."""
    f_hat, a_obs = predictions(key, estimator, si_state, params, **kwargs)
    return jnp.mean((f_hat - a_obs) ** 2, axis=(0, 1))


PAPER_MSE_VEHICLE_4 = {"learned": 0.0019, "rls": 0.0024}


DRIVER_POPULATIONS = ("identical OVM", "heterogeneous OVM", "IDM")


def mse_table(
    key,
    *,
    steps: int = 5000,
    num_platoons: int = 64,
    eval_platoons: int = 64,
    drivers: tuple[str, ...] = DRIVER_POPULATIONS,
):
    """Acceleration-prediction MSE of learned SI and RLS under three driver populations.

    Rows, for each population in ``drivers``: identical OVM drivers (the paper's setting,
    shared models), heterogeneous OVM drivers (one model per platoon), IDM drivers
    (shared). Each estimator is trained online for ``steps`` steps of ``num_platoons``
    platoons of the training scenario with the default (paper) hyperparameters, then
    scored on held-out 200-step rollouts.
    Per-platoon models see one transition per step, so they use a smaller buffer (2,000)
    and minibatch (64); that also bounds their cost.
    """
    from jaxplatoon.config import PlatoonConfig
    from jaxplatoon.env import make_params

    populations = {
        "identical OVM": (PlatoonConfig(), make_params(PlatoonConfig()), False),
        "heterogeneous OVM": (
            PlatoonConfig(heterogeneous=True),
            jax.vmap(lambda k: make_params(PlatoonConfig(heterogeneous=True), key=k))(
                jax.random.split(jax.random.key(123), num_platoons)
            ),
            True,
        ),
        "IDM": (PlatoonConfig(model="idm"), make_params(PlatoonConfig(model="idm")), False),
    }
    rows = []
    unknown = sorted(set(drivers) - set(populations))
    if unknown:
        raise ValueError(f"drivers must be among {DRIVER_POPULATIONS}, got {unknown[0]!r}")
    for name, (pc, params, per_platoon) in populations.items():
        if name not in drivers:
            continue
        n_eval = num_platoons if per_platoon else eval_platoons
        for kind in ("learned", "rls"):
            k_train, k_eval = jax.random.split(jax.random.fold_in(key, len(rows)))
            lc = si.LearnedSIConfig(**PER_PLATOON_SI) if per_platoon else si.LearnedSIConfig()
            est = si.make(kind, pc, per_platoon=per_platoon, learned_cfg=lc)
            state, _ = jax.jit(
                lambda k, p, est=est: train_online(
                    k, est, p, num_platoons=num_platoons, steps=steps
                )
            )(k_train, params)
            mse = jax.jit(
                lambda k, s, p, est=est, ne=n_eval: prediction_mse(k, est, s, p, num_platoons=ne)
            )(k_eval, state, params)
            pos = si.positions(pc.n, pc.cav)
            row = {"drivers": name, "estimator": kind}
            row.update({f"mse_vehicle_{j}": float(m) for j, m in zip(pos, mse, strict=True)})
            row["paper_vehicle_4"] = PAPER_MSE_VEHICLE_4[kind] if name == "identical OVM" else ""
            rows.append(row)
    return rows


def _sci(x: float) -> str:
    """1e-4, not 0.0001."""
    mantissa, exponent = f"{x:e}".split("e")
    return f"{float(mantissa):g}e{int(exponent)}"


def mse_report(rows: list[dict], *, steps: int, num_platoons: int) -> str:
    """The markdown report of :func:`mse_table`'s rows; every hyperparameter it names is
    read from the estimators' configs."""
    from jaxplatoon.config import PlatoonConfig
    from jaxplatoon.io import markdown_table
    from jaxplatoon.si.learned import LearnedSIConfig
    from jaxplatoon.si.rls import RLSConfig

    lc, per, rc = LearnedSIConfig(), LearnedSIConfig(**PER_PLATOON_SI), RLSConfig()
    cols = [k for k in rows[0] if k.startswith("mse_vehicle_")] if rows else []
    cols = ["drivers", "estimator", *cols, "paper_vehicle_4"]
    return "\n".join(
        [
            f"# Acceleration-prediction MSE (m^2/s^4), held-out {EVAL_STEPS}-step rollouts",
            "",
            f"Online training: {steps} steps x {num_platoons} platoons of the training "
            f"scenario (head random walk, CAV car-following plus N(0, {CAV_NOISE:g}^2) "
            f"exploration), paper hyperparameters (Adam {_sci(lc.lr)}, batch {lc.batch}, buffer "
            f"{lc.buffer:,}; per-platoon models buffer {per.buffer:,}, batch {per.batch}; RLS "
            f"forgetting {rc.forgetting:g}, initial weights {rc.w_init:g}). Command: "
            f"`python -m jaxplatoon si-eval --steps {steps} --platoons {num_platoons}`.",
            "",
            'The paper reports the MSE of "vehicle 4", but the authors\' `Compare_SI.py` '
            f"scores their first follower model, vehicle {PlatoonConfig().cav + 1} here: "
            "`paper_vehicle_4` may belong to either follower column.",
            "",
            markdown_table(cols, rows, lambda x: f"{x:.2e}" if isinstance(x, float) else str(x)),
            "",
        ]
    )
