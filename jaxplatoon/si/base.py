"""What every estimator shares: the :class:`Estimator` interface, the HDV positions the
safety layer reads, their features, and the step that feeds shared or per-platoon models.

An estimator is chosen once, like an optax transform: :func:`jaxplatoon.si.make` returns
an :class:`Estimator` of pure functions with its configuration and s*, v* bound in, and
callers never name the kind again.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Estimator(NamedTuple):
    """An HDV acceleration model ``F_hat`` for the safety layer, as pure functions.

    - ``init(key, num_platoons) -> state``: a fresh identification state (a pytree; None
      for the models that learn nothing);
    - ``observe(key, state, x, y, mask) -> (state, loss (n_pos,))``: absorb one step of B
      platoons' transitions, x (B, n_pos, 3) deviation features, y (B, n_pos) observed
      accelerations, mask (B,) rows to use;
    - ``predict(state, env_state, params) -> f_hat (n,)``: one platoon's estimate, entries
      at :func:`positions` filled in, the others 0. With per-platoon models pass that
      platoon's slice of the state (``jax.vmap`` with ``in_axes=platoon_axis``);
    - ``platoon_axis``: 0 when the state carries a leading platoon axis, else None.
    """

    init: Callable[..., Any]
    observe: Callable[..., tuple[Any, jax.Array]]
    predict: Callable[..., jax.Array]
    platoon_axis: int | None


def positions(n: int, cav) -> tuple[int, ...]:
    """Indices of the HDVs whose model the safety layer reads: the preceding HDV (feasibility
    constraint, when it is not the head) and every follower (their CBFs). With several
    CAVs (``cav`` a tuple) every CAV's: its leader where that is an HDV, and its own
    followers up to the next CAV, one model per identified driver."""
    if isinstance(cav, int):
        return tuple(j for j in (cav - 1, *range(cav + 1, n)) if j >= 1)
    from jaxplatoon.config import sub_platoon_spans

    # each sub-platoon's leader and followers (first .. end - 1 but its CAV, first + 1)
    spans = sub_platoon_spans(n, cav)
    need = {j for first, e in spans for j in range(first, e) if j != first + 1}
    return tuple(sorted(j for j in need if j >= 1 and j not in cav))


def features(s, v, n: int, cav: int, s_star, v_star) -> jax.Array:
    """Deviation features ``(s_j - s*, v_j - v*, v_{j-1} - v*)`` per position, (n_pos, 3)."""
    pos = jnp.array(positions(n, cav))
    return jnp.stack([s[pos] - s_star, v[pos] - v_star, v[pos - 1] - v_star], axis=-1)


def transitions(s, v, v_next, params):
    """Per position: deviation features (n_pos, 3) and observed accelerations (n_pos,)."""
    cav = params.cavs or params.cav
    pos = jnp.array(positions(params.n, cav))
    x = features(s, v, params.n, cav, params.s_star, params.v_star)
    return x, (v_next[pos] - v[pos]) / params.dt


def scatter(pred: jax.Array, n: int, cav: int) -> jax.Array:
    """``F_hat`` (n,) from per-position predictions (n_pos,)."""
    return jnp.zeros((n,), pred.dtype).at[jnp.array(positions(n, cav))].set(pred)


def stacked_init(init_one: Callable, n_pos: int, per_platoon: bool) -> Callable:
    """``init(key, num_platoons)``: one model per position from ``init_one(key)``, stacked,
    and with ``per_platoon`` one such stack per platoon (leading platoon axis).

    The positions are one ``vmap`` over their keys, not a Python loop: the same draws
    (a vmapped random function gives each key its own unbatched values), traced and
    compiled once instead of once per position."""

    def positions_init(key):
        return jax.vmap(init_one)(jax.random.split(key, n_pos))

    def init(key, num_platoons: int = 1):
        if per_platoon:
            return jax.vmap(positions_init)(jax.random.split(key, num_platoons))
        return positions_init(key)

    return init


def platoon_observe(update_one: Callable, per_platoon: bool, pooled: bool = False) -> Callable:
    """``observe(key, state, x, y, mask)`` from ``update_one(key, model, x (k, 3), y (k,),
    mask (k,)) -> (model, loss)`` for one position's model and k transitions.

    Shared models see all B platoons' transitions of a step at once; per-platoon models
    each see their own one. The loss is averaged over platoons, (n_pos,). ``pooled``: one
    model for every position, which sees every position's transitions (loss (1,)).
    """

    def over_positions(key, models, x, y, mask):  # x (n_pos, k, 3), y (n_pos, k), mask (k,)
        keys = jax.random.split(key, x.shape[0])
        return jax.vmap(update_one, in_axes=(0, 0, 0, 0, None))(keys, models, x, y, mask)

    def pool(x, y, mask):  # (B, n_pos, ...) -> one position of B * n_pos transitions
        n_pos = x.shape[1]
        return x.reshape(1, -1, 3), y.reshape(1, -1), jnp.repeat(mask, n_pos)

    def observe(key, state, x, y, mask):
        if not per_platoon:
            if pooled:
                return over_positions(key, state, *pool(x, y, mask))
            return over_positions(key, state, jnp.swapaxes(x, 0, 1), jnp.swapaxes(y, 0, 1), mask)

        def one(k, models, xi, yi, mi):
            if pooled:
                return over_positions(k, models, *pool(xi[None], yi[None], mi[None]))
            return over_positions(k, models, xi[:, None], yi[:, None], mi[None])

        models, loss = jax.vmap(one)(jax.random.split(key, x.shape[0]), state, x, y, mask)
        return models, jnp.mean(loss, axis=0)

    return observe


def stateless(f_hat: Callable, n_pos: int, per_platoon: bool) -> Estimator:
    """An estimator that learns nothing: its state is None and ``f_hat(env_state, params)``
    is the estimate."""

    def init(key, num_platoons: int = 1):
        del key, num_platoons

    def observe(key, state, x, y, mask):
        del key, x, y, mask
        return state, jnp.zeros((n_pos,))

    def predict(state, env_state, params):
        del state
        return f_hat(env_state, params)

    return Estimator(init, observe, predict, 0 if per_platoon else None)


def model_estimator(
    init_one: Callable,
    update_one: Callable,
    predict_one: Callable,
    n: int,
    cav: int,
    s_star,
    v_star,
    per_platoon: bool,
    pooled: bool = False,
) -> Estimator:
    """An estimator with one identified model per position (and per platoon), or with
    ``pooled`` one model shared by every position (a stack of one: the drivers' parameters
    shared, every driver's transitions training it).

    Args:
      init_one: ``key -> model``; update_one: ``(key, model, x (k, 3), y (k,), mask (k,))
        -> (model, loss)``; predict_one: ``(model, x (..., 3)) -> acceleration``.
    """
    n_pos = len(positions(n, cav))

    def predict(state, env_state, params):
        del params
        x = features(env_state.s, env_state.v, n, cav, s_star, v_star)
        if pooled:
            return scatter(predict_one(jax.tree.map(lambda a: a[0], state), x), n, cav)
        return scatter(jax.vmap(predict_one)(state, x), n, cav)

    return Estimator(
        init=stacked_init(init_one, 1 if pooled else n_pos, per_platoon),
        observe=platoon_observe(update_one, per_platoon, pooled),
        predict=predict,
        platoon_axis=0 if per_platoon else None,
    )
