"""A safety layer per CAV: each CAV's QP over its own leader and followers.

Decentralised, as the paper's layer for one CAV: CAV k solves the paper's QP on its view
(:mod:`jaxplatoon.subplatoons`), its own variables ``(u_k, sigma of its followers)`` and
the arrowhead structure kept, with the barrier ``PlatoonConfig.barrier`` names (the
robust one by default). Every CAV of a platoon is one ``vmap`` over the views, so all CAVs
of all platoons are one batched solve. The layer ``action`` is
:func:`jaxplatoon.safety.make_safe_action`'s choice (the QP method, or no layer).

A CAV whose leader is a CAV estimates its acceleration as 0, as it would an unidentified
driver (``PlatoonConfig.cooperation="independent"``, the default), or, cooperating, reads
the command that CAV has just decided (``"cooperative"``: the CAVs decide front to back,
the follow-up paper's CAVs accounting for the CAV ahead). The robust barrier needs
neither: a CAV ahead brakes at most at a_min, within ``b_lead``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import safety, subplatoons
from jaxplatoon.env import EnvState


def views(state, f_hat, params):
    """``(layout, s, v, f_hat, view params)``: every CAV's view, (k, M) each."""
    lay = subplatoons.layout(params.n, params.cavs)
    s, v, f = subplatoons.view(state.s, state.v, f_hat, lay)
    return lay, s, v, f, subplatoons.view_params(params, lay.size)


def leaders_are_cavs(params) -> np.ndarray:
    """(k,) bool: which CAV's leader is the CAV ahead of it."""
    c = np.asarray(params.cavs)
    return np.concatenate([[False], c[1:] - 1 == c[:-1]])


def _front_to_back(solve, u, s, v, f, lead):
    """The CAVs' layers one after another, front to back (``cooperation="cooperative"``):
    a CAV behind a CAV reads the command just decided for it as its leader's acceleration
    (view slot 0, the feasibility row's ``F_hat_{c-1}``)."""

    def body(ahead, x):
        u_k, s_k, v_k, f_k, lead_k = x
        out, info = solve(u_k, s_k, v_k, f_k.at[0].set(jnp.where(lead_k, ahead, f_k[0])))
        return out, (out, info)

    _, (u_out, info) = jax.lax.scan(body, jnp.zeros((), s.dtype), (u, s, v, f, lead))
    return u_out, info


def cav_actions(action, theta_cbf, u, state, f_hat, params, **options):
    """Every CAV's command ``u`` (k,) through its own layer: ``(u_executed (k,),
    SafetyInfo)`` with a leading CAV axis on every field. Exactly the one-CAV layer on
    each CAV's view (theta_cbf shared: one gain per view slot); all at once, or front to
    back where ``params.cooperation`` is "cooperative" and a CAV follows a CAV."""
    _, s, v, f, one = views(state, f_hat, params)

    def solve(u, s, v, f):
        return action(theta_cbf, u, EnvState(s=s, v=v, t=state.t), f, one, **options)

    lead = leaders_are_cavs(params)
    if params.cooperation == "cooperative" and lead.any():
        return _front_to_back(solve, u, s, v, f, jnp.asarray(lead))
    return jax.vmap(solve)(u, s, v, f)


def cav_mean_then_sample(action, theta_cbf, mu, sample, noise, state, f_hat, params):
    """:func:`jaxplatoon.safety.mean_then_sample` for every CAV: its actor mean ``mu``
    (k,) through its layer, the sample ``sample(mu_s, noise)`` around the safe mean
    (``noise`` (k,), one draw per CAV), and that sample through the layer again. Returns
    ``(mu_s, a, u, info)``, each with a leading CAV axis. Cooperative CAVs pass their
    safe means, then their executed commands, front to back (two :func:`cav_actions`)."""
    if params.cooperation == "cooperative" and leaders_are_cavs(params).any():
        mu_s, _ = cav_actions(action, theta_cbf, mu, state, f_hat, params)
        a = jax.vmap(sample)(mu_s, noise)
        u, info = cav_actions(action, theta_cbf, a, state, f_hat, params)
        return mu_s, a, u, info
    _, s, v, f, one = views(state, f_hat, params)

    def each(mu, z, s, v, f):
        st = EnvState(s=s, v=v, t=state.t)
        mu_s, _, a, u, info = safety.mean_then_sample(
            action, theta_cbf, mu, lambda m: sample(m, z), st, f, one
        )
        return mu_s, a, u, info

    return jax.vmap(each)(mu, noise, s, v, f)


def initial_theta(params):
    """theta_cbf before training for every CAV's layer (shared): the one-CAV layer's on a
    view (:func:`jaxplatoon.safety.initial_theta`), one follower gain per view slot."""
    lay = subplatoons.layout(params.n, params.cavs)
    return safety.initial_theta(subplatoons.view_params(params, lay.size))
