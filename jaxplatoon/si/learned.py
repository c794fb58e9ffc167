"""Learning-based driver identification: a linear physics part plus an MLP bias (paper
eq. "learning-based system identification", spec section 6).

``F_hat(s, v, v_prev) = alpha1 (s - s*) - alpha2 (v - v*) + alpha3 (v_prev - v*)
+ zeta_psi(s, v, v_prev)``, the alphas explicit (the CBFs read them), zeta a tanh MLP
(100 and 50 hidden units). Trained online with Adam on the MSE of the observed
acceleration from a ring replay buffer. A small L2 penalty on zeta (``bias_l2``) keeps the
linear part responsible for what it can explain, so the alphas stay the linearisation.

Everything here is for one model; ``jax.vmap`` makes it one model per HDV position
(drivers shared across platoons) or one per platoon and position (heterogeneous drivers).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.flatten_util
import jax.numpy as jnp
import optax

from jaxplatoon import initializers
from jaxplatoon.config import require
from jaxplatoon.si.base import Estimator, model_estimator
from jaxplatoon.si.nominal import physics
from jaxplatoon.si.replay import Replay, replay_add, replay_init, replay_sample


@dataclass(frozen=True)
class LearnedSIConfig:
    """Hyperparameters of the physics-plus-MLP identification (authors' values)."""

    hidden: tuple[int, ...] = (100, 50)
    lr: float = 1e-4
    batch: int = 256
    buffer: int = 10_000
    update_every: int = 1  # environment steps between Adam steps
    bias_l2: float = 0.1
    alpha_init: float = 1.0  # physics coefficients start at 1, as in the authors' code

    def __post_init__(self):
        for name in ("batch", "buffer", "update_every"):
            v = getattr(self, name)
            require(isinstance(v, int) and v >= 1, self, name, "an integer >= 1")
        require(self.lr > 0, self, "lr", "> 0")
        require(self.bias_l2 >= 0, self, "bias_l2", ">= 0")
        require(
            all(isinstance(h, int) and h >= 1 for h in self.hidden),
            self,
            "hidden",
            "positive integers",
        )


class BiasMLP(nn.Module):
    """zeta_psi: tanh MLP from normalised (s, v, v_prev) deviations to an acceleration."""

    hidden: tuple[int, ...] = (100, 50)

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.tanh(nn.Dense(h, kernel_init=initializers.lecun_normal())(x))
        return nn.Dense(1, kernel_init=initializers.variance_scaling(0.01, "normal"))(x)[..., 0]


class LearnedSIState(NamedTuple):
    """Weights, optimiser state and replay memory of one model."""

    weights: dict  # {"alpha": (3,), "mlp": flax variables of zeta}
    opt_state: optax.OptState  # Adam's state on the raveled weights
    replay: Replay
    steps: jax.Array  # int32 observation steps so far


def deviations(s, v, v_prev, s_star, v_star):
    """Deviations ``(s - s*, v - v*, v_prev - v*)`` stacked on the last axis."""
    return jnp.stack([s - s_star, v - v_star, v_prev - v_star], axis=-1)


def bias(weights, x, cfg: LearnedSIConfig, s_star, v_star):
    """zeta_psi on inputs scaled to order one (m/s^2)."""
    scale = jnp.array([s_star, v_star, v_star], x.dtype)
    return BiasMLP(tuple(cfg.hidden)).apply(weights["mlp"], x / scale)


def predict(weights, x, cfg: LearnedSIConfig, s_star, v_star):
    """F_hat for deviation features x (..., 3): the physics part plus the MLP bias."""
    return physics(weights["alpha"], x) + bias(weights, x, cfg, s_star, v_star)


def _optimizer(cfg: LearnedSIConfig):
    return optax.adam(cfg.lr)


def init(key, cfg: LearnedSIConfig = LearnedSIConfig()) -> LearnedSIState:
    """A fresh model: alphas at ``alpha_init``, a small random MLP, an empty buffer."""
    mlp = BiasMLP(tuple(cfg.hidden)).init(key, jnp.zeros((1, 3)))
    weights = {"alpha": jnp.full((3,), cfg.alpha_init, jnp.float32), "mlp": mlp}
    return LearnedSIState(
        weights=weights,
        opt_state=_optimizer(cfg).init(jax.flatten_util.ravel_pytree(weights)[0]),
        replay=replay_init(cfg.buffer, 4),
        steps=jnp.int32(0),
    )


def loss(weights, x, y, cfg: LearnedSIConfig, s_star, v_star):
    """MSE of the predicted acceleration plus ``bias_l2`` times the mean squared bias."""
    b = bias(weights, x, cfg, s_star, v_star)
    pred = physics(weights["alpha"], x) + b
    return jnp.mean((pred - y) ** 2) + cfg.bias_l2 * jnp.mean(b**2)


def observe(state: LearnedSIState, x, y, mask=None) -> LearnedSIState:
    """Add transitions (features x (k, 3), observed accelerations y (k,)) to the buffer."""
    rows = jnp.concatenate([x, y[:, None]], axis=-1)
    return state._replace(replay=replay_add(state.replay, rows, mask), steps=state.steps + 1)


def update(key, state: LearnedSIState, cfg: LearnedSIConfig, s_star, v_star):
    """One Adam step on a minibatch from the buffer, every ``update_every`` steps, once the
    buffer holds at least one batch. Returns ``(state, loss)``.

    Adam runs on the weights raveled into one flat vector (its state ``mu``, ``nu`` flat
    too): the same elementwise arithmetic as on the tree, in one kernel instead of one
    per weight array.
    """
    batch = replay_sample(key, state.replay, cfg.batch)
    x, y = batch[:, :3], batch[:, 3]
    flat, unravel = jax.flatten_util.ravel_pytree(state.weights)

    def flat_loss(flat):
        return loss(unravel(flat), x, y, cfg, s_star, v_star)

    value, grads = jax.value_and_grad(flat_loss)(flat)
    updates, opt_state = _optimizer(cfg).update(grads, state.opt_state, flat)
    ready = (state.replay.count >= cfg.batch) & (state.steps % cfg.update_every == 0)
    ready = ready & jnp.isfinite(value)

    def pick(new, old):
        return jax.tree.map(lambda a, b: jnp.where(ready, a, b), new, old)

    new_state = state._replace(
        weights=unravel(jnp.where(ready, optax.apply_updates(flat, updates), flat)),
        opt_state=pick(opt_state, state.opt_state),
    )
    return new_state, value


def make(
    n: int,
    cav: int,
    s_star: float,
    v_star: float,
    cfg: LearnedSIConfig = LearnedSIConfig(),
    per_platoon: bool = False,
    pooled: bool = False,
) -> Estimator:
    """The learned :class:`~jaxplatoon.si.base.Estimator`: one physics-plus-MLP model per HDV
    position the safety layer reads (and per platoon with ``per_platoon``), each trained by
    one Adam step per observed environment step."""

    def update_one(key, model, x, y, mask):
        return update(key, observe(model, x, y, mask), cfg, s_star, v_star)

    def predict_one(model, x):
        return predict(model.weights, x, cfg, s_star, v_star)

    return model_estimator(
        lambda key: init(key, cfg),
        update_one,
        predict_one,
        n,
        cav,
        s_star,
        v_star,
        per_platoon,
        pooled,
    )
