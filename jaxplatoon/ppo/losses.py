"""PPO's advantage estimate and loss as pure functions (brax's ``losses.py`` split)."""

from __future__ import annotations

import distrax
import jax
import jax.numpy as jnp


def gae(traj, gamma: float, gae_lambda: float):
    """Generalised advantage estimates and value targets over a (T, B) trajectory.

    Bootstraps from ``traj.next_value`` (the value of the pre-reset next observation) on
    truncation, not on termination; the advantage recursion stops at every episode end.
    ``traj`` has fields ``reward``, ``value``, ``next_value``, ``terminated`` and
    ``truncated``, each (T, B). Returns ``(advantages, targets)``, each (T, B).
    """

    def body(adv_next, tr):
        delta = tr.reward + gamma * tr.next_value * (1.0 - tr.terminated) - tr.value
        done = (tr.terminated | tr.truncated).astype(jnp.float32)
        adv = delta + gamma * gae_lambda * (1.0 - done) * adv_next
        return adv, adv

    _, adv = jax.lax.scan(body, jnp.zeros_like(traj.value[0]), traj, reverse=True)
    return adv, adv + traj.value


def value_loss(value, old_value, targets, eps):
    """The clipped value loss: ``0.5 E[max((V - y)^2, (V_clip - y)^2)]``, ``V_clip`` the
    stored value moved by at most ``eps``."""
    v_clip = old_value + jnp.clip(value - old_value, -eps, eps)
    return 0.5 * jnp.maximum((value - targets) ** 2, (v_clip - targets) ** 2).mean()


def ppo_loss(mu_s, sigma, value, mb, adv, targets, config):
    """The clipped PPO objective for a minibatch: ``(total, diagnostics)``.

    Args:
      mu_s: (N,) the safe mean recomputed with the current parameters (through the QP);
        the stored ``mb.action`` is scored under ``N(mu_s, sigma)``, the same quantity
        that was stored as ``mb.logp`` at collection, so the ratio is 1 before the first
        step.
      sigma: the policy's standard deviation; value: (N,) the critic's values.
      mb: the minibatch of transitions (``action``, ``logp``, ``value``).
      adv, targets: (N,) from :func:`gae`.
      config: anything with ``clip_eps``, ``vf_coef`` and ``ent_coef`` (a
        :class:`~jaxplatoon.ppo.TrainConfig`, or the trainer's ``Hyper``, whose values may
        be traced).
    """
    dist = distrax.Normal(mu_s, sigma)
    ratio = jnp.exp(dist.log_prob(mb.action) - mb.logp)
    adv_n = (adv - adv.mean()) / (adv.std() + 1e-8)
    eps = config.clip_eps
    pg = -jnp.minimum(ratio * adv_n, jnp.clip(ratio, 1 - eps, 1 + eps) * adv_n).mean()
    v_loss = value_loss(value, mb.value, targets, eps)
    entropy = dist.entropy().mean()
    total = pg + config.vf_coef * v_loss - config.ent_coef * entropy
    return total, {
        "policy_loss": pg,
        "value_loss": v_loss,
        "entropy": entropy,
        "ratio_mean": ratio.mean(),
        "ratio_max_dev": jnp.max(jnp.abs(ratio - 1.0)),
        "approx_kl": ((ratio - 1) - jnp.log(ratio)).mean(),
    }
