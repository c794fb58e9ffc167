"""Online identification of the human drivers the safety layer depends on (spec section 6).

The CAV needs ``F_hat_j`` for the preceding HDV (feasibility constraint) and for every
follower (their CBFs): the *positions* ``cav - 1`` (when it is an HDV) and ``cav + 1 ..
n - 1``. Four estimators feed the safety filter through one function, :func:`estimate`:

- ``"oracle"``: the true model and scenario overrides (tests, analysis);
- ``"nominal"``: the linear part with the untrained coefficients (1, 1, 1), no bias: the
  paper's "safe RL without SI";
- ``"rls"``: recursive least squares on the linear features (:mod:`.rls`);
- ``"learned"``: physics plus MLP bias trained online with Adam (:mod:`.learned`).

An :class:`SIState` holds one model per position, shared by all platoons (identical
drivers), or, with ``per_platoon=True``, one per platoon and position (heterogeneous
drivers): then every array leaf carries a leading platoon axis and :func:`estimate` is
vmapped with it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxplatoon.si import learned, rls
from jaxplatoon.si.learned import LearnedSIConfig
from jaxplatoon.si.rls import RLSConfig

ESTIMATORS = ("oracle", "nominal", "rls", "learned")


def positions(n: int, cav: int) -> tuple[int, ...]:
    """Indices of the HDVs whose model the safety layer reads."""
    return tuple(j for j in (cav - 1, *range(cav + 1, n)) if j >= 1)


class SIState(NamedTuple):
    """Identification state; ``models`` is stacked over positions (and platoons)."""

    models: object  # LearnedSIState, RLSState, or None


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def init(
    key,
    kind: str,
    n: int,
    cav: int,
    *,
    num_platoons: int = 1,
    per_platoon: bool = False,
    learned_cfg: LearnedSIConfig = LearnedSIConfig(),
    rls_cfg: RLSConfig = RLSConfig(),
) -> SIState:
    """A fresh identification state for estimator ``kind``."""
    if kind not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {kind!r}")
    n_pos = len(positions(n, cav))
    if kind in ("oracle", "nominal"):
        return SIState(None)

    def one(k):
        ks = jax.random.split(k, n_pos)
        if kind == "rls":
            return _stack([rls.init(rls_cfg) for _ in range(n_pos)])
        return _stack([learned.init(ki, learned_cfg) for ki in ks])

    if per_platoon:
        return SIState(jax.vmap(one)(jax.random.split(key, num_platoons)))
    return SIState(one(key))


def _features(s, v, params):
    """Deviation features ``(s_j - s*, v_j - v*, v_{j-1} - v*)`` per position, (n_pos, 3)."""
    pos = jnp.array(positions(params.n, params.cav))
    return jnp.stack(
        [s[pos] - params.s_star, v[pos] - params.v_star, v[pos - 1] - params.v_star], axis=-1
    )


def transitions(s, v, v_next, params):
    """Per position: deviation features (n_pos, 3) and observed accelerations (n_pos,)."""
    pos = jnp.array(positions(params.n, params.cav))
    return _features(s, v, params), (v_next[pos] - v[pos]) / params.dt


def observe(
    key,
    si: SIState,
    kind,
    x,
    y,
    mask,
    *,
    learned_cfg=LearnedSIConfig(),
    rls_cfg=RLSConfig(),
    s_star=20.0,
    v_star=15.0,
):
    """Absorb one step of transitions and train (shared models).

    Args:
      x: (n_pos, k, 3) features, y: (n_pos, k) accelerations, mask: (k,) valid rows, for
        k platoons (k = 1 per platoon with per-platoon models, vmapped over platoons).
    Returns ``(si, loss)`` with loss (n_pos,) (0 for rls).
    """
    if kind in ("oracle", "nominal"):
        return si, jnp.zeros(x.shape[:1])
    if kind == "rls":
        models = jax.vmap(lambda m, xi, yi: rls.update(m, xi, yi, rls_cfg, mask))(si.models, x, y)
        return SIState(models), jnp.zeros(x.shape[:1])

    def one(k, m, xi, yi):
        m = learned.observe(m, xi, yi, mask)
        return learned.update(k, m, learned_cfg, s_star, v_star)

    keys = jax.random.split(key, x.shape[0])
    models, loss = jax.vmap(one)(keys, si.models, x, y)
    return SIState(models), loss


def observe_platoons(
    key,
    si: SIState,
    kind,
    x,
    y,
    mask,
    *,
    per_platoon: bool,
    params,
    learned_cfg=LearnedSIConfig(),
    rls_cfg=RLSConfig(),
):
    """One step of every platoon's transitions: x (B, n_pos, 3), y (B, n_pos), mask (B,).

    Shared models see all B transitions at once; per-platoon models (a leading platoon
    axis on ``si`` and on ``params``) each see their own one. Returns ``(si, loss (n_pos,))``.
    """
    opts = dict(learned_cfg=learned_cfg, rls_cfg=rls_cfg)
    if not per_platoon:
        return observe(
            key,
            si,
            kind,
            jnp.swapaxes(x, 0, 1),
            jnp.swapaxes(y, 0, 1),
            mask,
            s_star=params.s_star,
            v_star=params.v_star,
            **opts,
        )

    def one(k, models, xi, yi, mi, p):
        out, loss = observe(
            k,
            SIState(models),
            kind,
            xi[:, None],
            yi[:, None],
            mi[None],
            s_star=p.s_star,
            v_star=p.v_star,
            **opts,
        )
        return out.models, loss

    models, loss = jax.vmap(one)(jax.random.split(key, x.shape[0]), si.models, x, y, mask, params)
    return SIState(models), jnp.mean(loss, axis=0)


def model_predict(si: SIState, kind, x, s_star=20.0, v_star=15.0):
    """Predicted accelerations (n_pos, ...) for features x (n_pos, ..., 3)."""
    if kind == "nominal":
        return learned.physics(jnp.ones((3,), x.dtype), x)
    if kind == "rls":
        return jax.vmap(rls.predict)(si.models, x)
    if kind == "learned":
        return jax.vmap(lambda m, xi: learned.predict(m.params, xi, s_star, v_star))(si.models, x)
    raise ValueError(f"no model to predict with for estimator {kind!r}")


def estimate(si: SIState, kind: str, state, params) -> jax.Array:
    """``F_hat`` (n,) for one platoon's state: entries at :func:`positions` filled in."""
    if kind == "oracle":
        from jaxplatoon.env import true_accelerations

        return true_accelerations(state, params)
    pos = jnp.array(positions(params.n, params.cav))
    x = _features(state.s, state.v, params)
    pred = model_predict(si, kind, x, params.s_star, params.v_star)
    return jnp.zeros((params.n,), pred.dtype).at[pos].set(pred)


def alphas(si: SIState, kind: str) -> jax.Array:
    """The identified linear coefficients (alpha1, alpha2, alpha3) per position."""
    if kind == "rls":
        return si.models.theta
    if kind == "learned":
        return si.models.params["alpha"]
    raise ValueError(f"estimator {kind!r} has no identified coefficients")


def memory_bytes(si: SIState) -> int:
    """Bytes held by the identification state (parameters, optimiser, replay)."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(si)))


__all__ = [
    "ESTIMATORS",
    "LearnedSIConfig",
    "RLSConfig",
    "SIState",
    "alphas",
    "estimate",
    "init",
    "memory_bytes",
    "model_predict",
    "observe",
    "observe_platoons",
    "positions",
    "transitions",
]
