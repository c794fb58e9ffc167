"""A safety layer per CAV: each CAV's QP over its own leader and followers.

Decentralised, as the paper's layer for one CAV: CAV k solves the paper's QP on its view
(:mod:`jaxplatoon.subplatoons`), its own variables ``(u_k, sigma of its followers)`` and
the arrowhead structure kept, with the barrier ``PlatoonConfig.barrier`` names (the
robust one by default). Every CAV of a platoon is one ``vmap`` over the views, so all CAVs
of all platoons are one batched solve. The layer ``action`` is
:func:`jaxplatoon.safety.make_safe_action`'s choice (the QP method, or no layer).
"""

from __future__ import annotations

import jax

from jaxplatoon import safety, subplatoons
from jaxplatoon.env import EnvState


def views(state, f_hat, params):
    """``(layout, s, v, f_hat, view params)``: every CAV's view, (k, M) each."""
    lay = subplatoons.layout(params.n, params.cavs)
    s, v, f = subplatoons.view(state.s, state.v, f_hat, lay)
    return lay, s, v, f, subplatoons.view_params(params, lay.size)


def cav_actions(action, theta_cbf, u, state, f_hat, params, **options):
    """Every CAV's command ``u`` (k,) through its own layer: ``(u_executed (k,),
    SafetyInfo)`` with a leading CAV axis on every field. Exactly the one-CAV layer on
    each CAV's view (theta_cbf shared: one gain per view slot)."""
    _, s, v, f, one = views(state, f_hat, params)

    def each(u, s, v, f):
        return action(theta_cbf, u, EnvState(s=s, v=v, t=state.t), f, one, **options)

    return jax.vmap(each)(u, s, v, f)


def cav_mean_then_sample(action, theta_cbf, mu, sample, noise, state, f_hat, params):
    """:func:`jaxplatoon.safety.mean_then_sample` for every CAV: its actor mean ``mu``
    (k,) through its layer, the sample ``sample(mu_s, noise)`` around the safe mean
    (``noise`` (k,), one draw per CAV), and that sample through the layer again. Returns
    ``(mu_s, a, u, info)``, each with a leading CAV axis."""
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
