"""Multi-agent PPO for several CAVs: one actor shared by every CAV (parameter sharing).

Each CAV acts on its own observation (its view's deviations and a one-hot of its index,
:func:`jaxplatoon.subplatoons.observations`) through its own safety layer
(:mod:`jaxplatoon.multi.layer`), with the coupling of the single-CAV trainer
(:mod:`jaxplatoon.ppo.train`): the safe mean, a sample around it, the executed action
through the layer again, the sample and its log-prob stored. Every CAV has its own
reward (``TrainConfig.cav_reward``: over its own sub-platoon, or the platoon's mean), its
own value and its own advantage; the critic is shared too, of the CAV's own observation
(``critic="ippo"``, independent learners) or of the whole platoon and the CAV's index
(``"mappo"``, a centralised critic). The update is PPO's clipped loss over every CAV's
samples (:func:`jaxplatoon.ppo.losses.ppo_loss`), the CAV axis flattened into the batch.

The runner is :class:`jaxplatoon.ppo.train.RunnerState` with a CAV axis on the running
return, so a run is trained, checkpointed and resumed by :mod:`jaxplatoon.ppo.run` as any
other (``make_trainer`` chooses this trainer for a config with several CAVs).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import distrax
import jax
import jax.numpy as jnp

from jaxplatoon import env, si, subplatoons
from jaxplatoon.multi import layer
from jaxplatoon.ppo import train as single
from jaxplatoon.ppo.losses import gae, ppo_loss
from jaxplatoon.ppo.networks import Actor, Critic


class Step(NamedTuple):
    """One stored step of one platoon; per-CAV fields have a trailing CAV axis (k,)."""

    obs: jax.Array  # (k, D) each CAV's observation
    global_obs: jax.Array  # (2n - 1,) the platoon's
    s: jax.Array  # (n,) the state the layers were built from
    v: jax.Array
    f_hat: jax.Array  # (n,) the HDV estimate they used
    action: jax.Array  # (k,) what the update scores
    logp: jax.Array
    value: jax.Array
    next_value: jax.Array
    reward: jax.Array  # (k,) scaled learning reward
    raw_reward: jax.Array  # (k,)
    terminated: jax.Array  # (k,) the platoon's, for every CAV
    truncated: jax.Array
    infeasible: jax.Array  # (k,)
    u_safe: jax.Array  # (k,)
    h_cav: jax.Array  # (k,)
    episode_return: jax.Array  # (k,)
    collided: jax.Array  # () a collision began on this step
    collided_by: jax.Array  # (n,)
    cost: jax.Array  # ()


def critic_input(config, obs, global_obs):
    """What the critic sees, (k, .): the CAV's own observation (ippo) or the platoon's with
    the CAV's one-hot index (mappo)."""
    if config.critic == "ippo":
        return obs
    k = obs.shape[-2]
    tiled = jnp.broadcast_to(global_obs[..., None, :], (*obs.shape[:-1], global_obs.shape[-1]))
    return jnp.concatenate([tiled, obs[..., -k:]], axis=-1)


def init_runner(c: single.Components, key, h: single.Hyper | None = None) -> single.RunnerState:
    """Fresh shared networks and gains, reset platoons, a fresh estimator."""
    config, pc, B = c.config, c.config.platoon, c.config.num_envs
    h = c.hyper if h is None else h
    k_env, k_actor, k_critic, k_si, k_reset, key = jax.random.split(key, 6)
    env_params = single.make_env_params(config, k_env)
    if h.tau is not pc.tau:  # a swept headway (traced): every CAV's CBFs use it
        env_params = env_params.replace(tau=jnp.full_like(env_params.tau, h.tau))
    lay, k = subplatoons.layout(pc.n, pc.cavs), len(pc.cavs)
    d_obs = 2 * lay.size - 1 + k  # subplatoons.observations
    d_critic = d_obs if config.critic == "ippo" else 2 * pc.n - 1 + k  # critic_input
    agent = {
        "actor": Actor().init(k_actor, jnp.zeros((d_obs,)), -5.0, 5.0),
        "critic": Critic().init(k_critic, jnp.zeros((d_critic,))),
        "log_std": jnp.asarray(h.init_log_std, jnp.float32),
        "cbf": single.safety.init_theta(
            lay.size - 2, pc.dt, h.init_k_cbf, h.init_k_feas, h.init_k_cav
        ),
    }
    obs, env_state = jax.vmap(env.reset, in_axes=(0, single._platoon_axis(c)))(
        jax.random.split(k_reset, B), env_params
    )
    return single.RunnerState(
        agent=agent,
        opt_state=single._init_optimizer(c.tx, agent, h.lr),
        env_params=env_params,
        env_state=env_state,
        obs=obs,
        si_state=c.estimator.init(k_si, B),
        key=key,
        ep_return=jnp.zeros((B, k)),
        update=jnp.int32(0),
        hyper=single.member_values(h),
    )


def own_observations(s, v, ep):
    """Every CAV's observation at spacings ``s``, speeds ``v`` (n,): (k, D)."""
    lay = subplatoons.layout(ep.n, ep.cavs)
    s_v, v_v, _ = subplatoons.view(s, v, v, lay)
    return subplatoons.observations(s_v, v_v, lay, ep.s_star, ep.v_star)


def _acting(c: single.Components, h: single.Hyper, agent):
    """``act(key, global_obs, state, env_params, models)`` of one platoon: every CAV's safe
    mean, sample and executed action, with what is stored and its value."""
    sigma = jnp.exp(agent["log_std"])
    frozen = jax.lax.stop_gradient(agent)
    safe = single._layer(c, h)

    def act(key, gobs, state, ep, models):
        f_hat = c.estimator.predict(models, state, ep)
        obs = own_observations(state.s, state.v, ep)
        mu = Actor().apply(frozen["actor"], obs, ep.a_min, ep.a_max)
        noise = jax.random.normal(key, mu.shape)

        def sample(mu_s, z):  # the authors' coupling clips it to the actuator box
            a = mu_s + sigma * z
            return single._where(h.store_executed, jnp.clip(a, ep.a_min, ep.a_max), a)

        mu_s, a, u, info = layer.cav_mean_then_sample(
            safe, frozen["cbf"], mu, sample, noise, state, f_hat, ep
        )
        value = Critic().apply(agent["critic"], critic_input(c.config, obs, gobs))
        stored = single._where(h.store_executed, u, a)
        logp = distrax.Normal(mu_s, sigma).log_prob(a)
        return obs, f_hat, stored, logp, u, value, info

    return act


def _rewards(config, reward):
    """Each CAV's learning reward, (B, k): its own, or the platoon's mean for every CAV."""
    if config.cav_reward == "own":
        return reward
    return jnp.broadcast_to(jnp.mean(reward, axis=-1, keepdims=True), reward.shape)


def env_step(c: single.Components, runner, key, env_params):
    """One step of every platoon: every CAV acts through its layer, the platoon steps, the
    estimator identifies its drivers online, the step is stored."""
    config, B, p_axis = c.config, c.config.num_envs, single._platoon_axis(c)
    h = single.runner_hyper(c, runner)
    k_act, k_env, k_si = jax.random.split(key, 3)
    act = _acting(c, h, runner.agent)
    obs_k, f_hat, stored, logp, u, value, info_l = jax.vmap(
        act, in_axes=(0, 0, 0, p_axis, c.estimator.platoon_axis)
    )(jax.random.split(k_act, B), runner.obs, runner.env_state, env_params, runner.si_state)
    gobs, nxt, reward, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, p_axis))(
        jax.random.split(k_env, B), runner.env_state, u, env_params
    )
    final = info["final_obs"]
    next_own = jax.vmap(_final_observations, in_axes=(0, p_axis))(final, env_params)
    next_value = Critic().apply(runner.agent["critic"], critic_input(config, next_own, final))
    st0 = runner.env_state
    was_collided = jnp.any(st0.s[:, 1:] <= 0.0, axis=-1)
    x, y = jax.vmap(
        lambda s, v, acc, ep: si.transitions(s, v, v + ep.dt * acc, ep), in_axes=(0, 0, 0, p_axis)
    )(st0.s, st0.v, info["accel"], env_params)
    si_state, _ = c.estimator.observe(
        k_si, runner.si_state, x, y, ~(info["collided"] | was_collided)
    )
    ep_return = runner.ep_return + reward
    done = (term | trunc)[:, None]
    u_safe = info_l.u_safe  # the executed pass's correction u - a
    learn = _rewards(config, reward) - single._weighted(h.correction_reward, u_safe**2)
    per_cav = lambda x: jnp.broadcast_to(x[:, None], reward.shape)  # noqa: E731
    step = Step(
        obs=obs_k, global_obs=runner.obs, s=st0.s, v=st0.v, f_hat=f_hat, action=stored,
        logp=logp, value=value, next_value=next_value, reward=learn * config.reward_scale,
        raw_reward=reward, terminated=per_cav(term), truncated=per_cav(trunc),
        infeasible=info_l.infeasible, u_safe=u_safe, h_cav=info_l.h_cav,
        episode_return=jnp.where(done, ep_return, 0.0),
        collided=info["collided"] & ~was_collided,
        collided_by=info["collided_by"] & ~was_collided[:, None], cost=info["cost"],
    )  # fmt: skip
    runner = runner._replace(
        env_state=nxt, obs=gobs, si_state=si_state, ep_return=jnp.where(done, 0.0, ep_return)
    )
    return runner, step


def _final_observations(global_obs, ep):
    """Every CAV's observation of the state behind a global observation (the pre-reset
    next state, to bootstrap its value on truncation)."""
    n = ep.n
    s = jnp.concatenate([ep.s_star[None], ep.s_star * (1.0 + global_obs[: n - 1])])
    v = ep.v_star * (1.0 + global_obs[n - 1 :])
    return own_observations(s, v, ep)


def loss_fn(c: single.Components, h: single.Hyper, agent, mb: Step, adv, targets, ep_mb):
    """PPO's loss over a minibatch of platoon steps, every CAV's sample a row."""
    safe = single._layer(c, h)

    def one(obs, s, v, f_hat, ep):
        mu = Actor().apply(agent["actor"], obs, ep.a_min, ep.a_max)
        st = env.EnvState(s=s, v=v, t=jnp.int32(0))
        mu_s, _ = layer.cav_actions(safe, agent["cbf"], mu, st, f_hat, ep)
        return mu, mu_s

    mu, mu_s = jax.vmap(one, in_axes=(0, 0, 0, 0, single._platoon_axis(c)))(
        mb.obs, mb.s, mb.v, mb.f_hat, ep_mb
    )
    value = Critic().apply(agent["critic"], critic_input(c.config, mb.obs, mb.global_obs))
    flat = lambda x: x.reshape(-1)  # noqa: E731
    rows = mb._replace(action=flat(mb.action), logp=flat(mb.logp), value=flat(mb.value))
    total, aux = ppo_loss(
        flat(mu_s), jnp.exp(agent["log_std"]), flat(value), rows, flat(adv), flat(targets), h
    )
    penalty = jnp.mean((mu_s - mu) ** 2)
    aux["correction_penalty"] = penalty
    return total + single._weighted(h.correction_loss, penalty), aux


def update_metrics(c: single.Components, runner, traj: Step, aux, agent) -> dict:
    """The per-update scalars (:func:`jaxplatoon.ppo.diagnostics.update_metrics`'s keys
    that apply, returns per CAV averaged over the CAVs, and each CAV's own)."""
    T, B = c.config.num_steps, c.config.num_envs
    done = traj.terminated[..., 0] | traj.truncated[..., 0]
    n_done = jnp.sum(done)
    per_cav = jnp.sum(traj.episode_return, axis=(0, 1)) / jnp.maximum(n_done, 1)
    gains = single.safety.gain_summary(agent["cbf"], c.config.platoon.dt)
    return {
        "update": runner.update + 1,
        "env_steps": (runner.update + 1) * T * B,
        "episodes": n_done,
        "mean_return": jnp.mean(per_cav),
        **{f"mean_return_cav_{j}": per_cav[i] for i, j in enumerate(c.config.platoon.cavs)},
        "mean_step_reward": jnp.mean(traj.raw_reward),
        "collisions": jnp.sum(traj.collided),
        "cost": jnp.mean(traj.cost),
        "infeasible": jnp.sum(traj.infeasible),
        "min_h_cav": jnp.min(traj.h_cav),
        "mean_abs_u_safe": jnp.mean(jnp.abs(traj.u_safe)),
        "log_std": agent["log_std"],
        **gains,
        **{k: v.mean() for k, v in aux.items()},
    }


def update(c: single.Components, runner):
    """One multi-agent PPO update: a rollout, GAE per CAV, then the single-CAV trainer's
    epochs of minibatch steps (:func:`jaxplatoon.ppo.train.sgd_epochs`) on this loss."""
    h = single.runner_hyper(c, runner)
    T, B = c.config.num_steps, c.config.num_envs
    key, k_roll, k_perm = jax.random.split(runner.key, 3)
    env_params = runner.env_params
    runner, traj = jax.lax.scan(
        lambda r, k: env_step(c, r, k, env_params), runner, jax.random.split(k_roll, T)
    )  # (T, B, ...), per-CAV fields (T, B, k)
    adv, targets = gae(traj, c.config.gamma, c.config.gae_lambda)
    data = jax.tree.map(lambda x: x.reshape((T * B, *x.shape[2:])), (traj, adv, targets))
    agent, opt_state, aux = single.sgd_epochs(
        c, h, runner.agent, runner.opt_state, data, env_params, k_perm, loss=loss_fn
    )
    metrics = update_metrics(c, runner, traj, aux, agent)
    runner = runner._replace(agent=agent, opt_state=opt_state, key=key, update=runner.update + 1)
    return runner, metrics


def make_trainer(config, si_sharding=None):
    """``(init(key) -> RunnerState, update(runner) -> (runner, metrics))`` for a config
    with several CAVs (:func:`jaxplatoon.ppo.train.make_trainer` sends such configs here)."""
    c = single.components(config, si_sharding)
    return partial(init_runner, c), partial(update, c)
