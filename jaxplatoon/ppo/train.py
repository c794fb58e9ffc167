"""PPO through the differentiable safety layer, with online driver identification.

``make_train(config)`` returns a pure ``train(key)``: one ``lax.scan`` over updates, each
a rollout scan over vmapped platoons, a reverse GAE scan and epoch/minibatch scans, so
``jax.jit(jax.vmap(train))(keys)`` trains several seeds at once (PureJaxRL layout).

The policy-QP coupling (spec section 5, paper eqs. partial_RL / partial_CBF):
the actor's mean ``mu`` (squashed into [a_min, a_max]) passes through the safety filter,
``mu_s = mu + u_safe(mu)``; the action ``a ~ N(mu_s, sigma)`` and ``log N(a; mu_s, sigma)``
are stored; the executed action is ``a + u_safe(a)`` (a second QP pass, so the hard
constraints always hold). The update recomputes ``log N(a; mu_s', sigma')`` from the stored
state and HDV estimate, the same quantity as stored (ratio 1 before the first step), and
its gradient reaches the actor and theta_cbf through the QP.

Controllers: ``ppo`` (no safety layer, ``u = clip(a)``), ``safe_rl`` (safety layer with the
nominal HDV model), ``safe_rl_si`` (safety layer with learned SI trained online inside
the same scan). ``car_following`` has nothing to train.
"""

from __future__ import annotations

from typing import NamedTuple

import distrax
import jax
import jax.numpy as jnp
import optax

from jaxplatoon import cbf, env, safety, si
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.losses import gae, ppo_loss
from jaxplatoon.ppo.networks import Actor, Critic


class Transition(NamedTuple):
    """One stored step of one platoon."""

    obs: jax.Array
    s: jax.Array  # (n,) state the QP was built from
    v: jax.Array
    f_hat: jax.Array  # (n,) HDV estimate the QP used
    action: jax.Array  # sampled a (before the execution filter)
    logp: jax.Array
    value: jax.Array
    next_value: jax.Array  # V of the pre-reset next observation
    reward: jax.Array  # scaled
    raw_reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    infeasible: jax.Array
    u_safe: jax.Array
    h_cav: jax.Array
    episode_return: jax.Array  # the finished episode's return on done steps, else 0


class RunnerState(NamedTuple):
    """Everything that evolves during training (a pytree: checkpointable, vmappable)."""

    agent: dict  # network and theta_cbf parameters: actor, critic, log_std, cbf
    opt_state: optax.OptState
    env_params: env.EnvParams  # leading platoon axis with heterogeneous drivers
    env_state: env.EnvState
    obs: jax.Array
    si_state: object  # the estimator's state (None for oracle and nominal)
    key: jax.Array
    ep_return: jax.Array  # (num_envs,) running unscaled return
    update: jax.Array  # int32 updates done


def _env_params(config: TrainConfig, key):
    """EnvParams; with heterogeneous drivers one draw per platoon (leading axis)."""
    pc = config.platoon
    if pc.heterogeneous:
        return jax.vmap(lambda k: env.make_params(pc, key=k))(
            jax.random.split(key, config.num_envs)
        )
    return env.make_params(pc)


def policy_mean(agent, obs, s, v, f_hat, env_params, safe_action):
    """(mu, mu_s): the actor's mean and its safe projection (differentiable).

    ``safe_action`` is :func:`jaxplatoon.safety.make_safe_action`'s choice: the safety
    layer with its QP method, or the identity filter for PPO without one.
    """
    mu = Actor().apply(agent["actor"], obs, env_params.a_min, env_params.a_max)
    st = env.EnvState(s=s, v=v, t=jnp.int32(0))
    mu_s, _ = safe_action(agent["cbf"], mu, st, f_hat, env_params)
    return mu, mu_s


def components(config: TrainConfig):
    """The choices a config makes, made once: ``(safe_action, estimator)``."""
    method = None if config.controller == "ppo" else config.qp_method
    pc = config.platoon
    estimator = si.make(
        config.estimator_kind, pc, per_platoon=pc.heterogeneous, learned_cfg=config.learned_si
    )
    return safety.make_safe_action(method), estimator


def trained_policy(runner, config: TrainConfig):
    """The trained controller for :func:`jaxplatoon.simulate`: the mean action through the
    safety layer (for the safe controllers) with the final identification state."""
    agent = jax.lax.stop_gradient(runner.agent)
    safe_action, estimator = components(config)
    si_state = runner.si_state
    if estimator.platoon_axis is not None and si_state is not None:
        si_state = jax.tree.map(lambda x: x[0], si_state)  # platoon 0's drivers' models

    def policy(key, obs, state, env_params):
        del key
        f_hat = estimator.predict(si_state, state, env_params)
        mu, mu_s = policy_mean(agent, obs, state.s, state.v, f_hat, env_params, safe_action)
        u, info = safe_action(agent["cbf"], mu_s, state, f_hat, env_params)
        return u, {"infeasible": info.infeasible, "u_safe": u - mu, "h_cav": info.h_cav}

    return policy


def make_train(config: TrainConfig):
    """A pure ``train(key) -> (RunnerState, metrics)``: :func:`make_trainer`'s update scanned
    ``num_updates`` times. ``jax.jit(jax.vmap(train))(keys)`` trains several seeds."""
    init, update = make_trainer(config)

    def train(key):
        runner = init(key)
        runner, metrics = jax.lax.scan(lambda r, _: update(r), runner, None, config.num_updates)
        return runner, metrics

    return train


def make_trainer(config: TrainConfig):
    """Returns ``(init(key) -> RunnerState, update(runner) -> (runner, metrics))``.

    ``update`` is one PPO update (rollout, GAE, epochs of minibatch steps); ``train`` of
    :func:`make_train` scans it ``num_updates`` times. Both are pure.
    """
    pc = config.platoon
    B, T = config.num_envs, config.num_steps
    safe_action, estimator = components(config)
    per_platoon = pc.heterogeneous
    p_axis = 0 if per_platoon else None
    m_axis = estimator.platoon_axis
    n_followers = pc.n - 1 - pc.cav
    obs_dim = 2 * pc.n - 1
    num_updates = config.num_updates
    n_sgd = config.update_epochs * config.num_minibatches

    def schedule(count):
        frac = 1.0 - (count // n_sgd) / num_updates
        return config.lr * frac

    tx = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.adam(learning_rate=schedule if config.anneal_lr else config.lr, eps=1e-5),
    )

    def init(key):
        k_env, k_actor, k_critic, k_si, k_reset, key = jax.random.split(key, 6)
        env_params = _env_params(config, k_env)
        dummy = jnp.zeros((obs_dim,))
        agent = {
            "actor": Actor().init(k_actor, dummy, -5.0, 5.0),
            "critic": Critic().init(k_critic, dummy),
            "log_std": jnp.float32(config.init_log_std),
            "cbf": cbf.init_cbf_params(n_followers, pc.dt),
        }
        obs, env_state = jax.vmap(env.reset, in_axes=(0, p_axis))(
            jax.random.split(k_reset, B), env_params
        )
        si_state = estimator.init(k_si, B)
        return RunnerState(
            agent=agent,
            opt_state=tx.init(agent),
            env_params=env_params,
            env_state=env_state,
            obs=obs,
            si_state=si_state,
            key=key,
            ep_return=jnp.zeros((B,)),
            update=jnp.int32(0),
        )

    def env_step(runner: RunnerState, key, env_params):
        agent = runner.agent
        k_act, k_env, k_si = jax.random.split(key, 3)
        sigma = jnp.exp(agent["log_std"])

        frozen = jax.lax.stop_gradient(agent)

        def act(k, obs, state, ep, models):
            f_hat = estimator.predict(models, state, ep)
            _, mu_s = policy_mean(frozen, obs, state.s, state.v, f_hat, ep, safe_action)
            a = mu_s + sigma * jax.random.normal(k, ())
            logp = distrax.Normal(mu_s, sigma).log_prob(a)
            u, info = safe_action(frozen["cbf"], a, state, f_hat, ep)  # executed: a second pass
            value = Critic().apply(agent["critic"], obs)
            return f_hat, a, logp, u, info.infeasible, u - a, info.h_cav, value

        f_hat, a, logp, u, infeasible, u_safe, h_c, value = jax.vmap(
            act, in_axes=(0, 0, 0, p_axis, m_axis)
        )(
            jax.random.split(k_act, B),
            runner.obs,
            runner.env_state,
            env_params,
            runner.si_state,
        )
        obs, nxt, reward, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, p_axis))(
            jax.random.split(k_env, B), runner.env_state, u, env_params
        )
        next_value = Critic().apply(agent["critic"], info["final_obs"])
        # online identification from the observed transition (collisions excluded)
        st0 = runner.env_state
        x, y = jax.vmap(
            lambda s, v, acc, ep: si.transitions(s, v, v + ep.dt * acc, ep),
            in_axes=(0, 0, 0, p_axis),
        )(st0.s, st0.v, info["accel"], env_params)
        si_state, _ = estimator.observe(k_si, runner.si_state, x, y, ~term)
        ep_return = runner.ep_return + reward
        done = term | trunc
        tr = Transition(
            obs=runner.obs,
            s=st0.s,
            v=st0.v,
            f_hat=f_hat,
            action=a,
            logp=logp,
            value=value,
            next_value=next_value,
            reward=reward * config.reward_scale,
            raw_reward=reward,
            terminated=term,
            truncated=trunc,
            infeasible=infeasible,
            u_safe=u_safe,
            h_cav=h_c,
            episode_return=jnp.where(done, ep_return, 0.0),
        )
        runner = runner._replace(
            env_state=nxt, obs=obs, si_state=si_state, ep_return=jnp.where(done, 0.0, ep_return)
        )
        return runner, tr

    def loss_fn(agent, mb: Transition, adv, targets, env_params_mb):
        def one(obs, s, v, f_hat, ep):
            return policy_mean(agent, obs, s, v, f_hat, ep, safe_action)[1]

        mu_s = jax.vmap(one, in_axes=(0, 0, 0, 0, p_axis))(
            mb.obs, mb.s, mb.v, mb.f_hat, env_params_mb
        )
        value = Critic().apply(agent["critic"], mb.obs)
        return ppo_loss(mu_s, jnp.exp(agent["log_std"]), value, mb, adv, targets, config)

    def update(runner: RunnerState):
        key, k_roll, k_perm = jax.random.split(runner.key, 3)
        env_params = runner.env_params

        runner, traj = jax.lax.scan(
            lambda r, k: env_step(r, k, env_params), runner, jax.random.split(k_roll, T)
        )  # traj fields: (T, B, ...)
        adv, targets = gae(traj, config.gamma, config.gae_lambda)

        # flatten (T, B) -> (T*B); per-platoon params follow their platoon index
        def flat(x):
            return x.reshape((T * B, *x.shape[2:]))

        data = jax.tree.map(flat, (traj, adv, targets))
        env_idx = jnp.tile(jnp.arange(B), T)

        def epoch(carry, k):
            agent, opt_state = carry
            perm = jax.random.permutation(k, T * B)
            shuffled = jax.tree.map(lambda x: x[perm], data)
            idx_sh = env_idx[perm]
            mbs = jax.tree.map(
                lambda x: x.reshape((config.num_minibatches, -1, *x.shape[1:])), shuffled
            )
            idx_mb = idx_sh.reshape((config.num_minibatches, -1))

            def minibatch(carry, inp):
                agent, opt_state = carry
                (tr, a, tg), ix = inp
                ep_mb = jax.tree.map(lambda x: x[ix], env_params) if per_platoon else env_params
                (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(agent, tr, a, tg, ep_mb)
                updates, opt_state = tx.update(grads, opt_state, agent)
                agent = optax.apply_updates(agent, updates)
                aux["grad_norm"] = optax.tree.norm(grads)
                return (agent, opt_state), aux

            return jax.lax.scan(minibatch, (agent, opt_state), (mbs, idx_mb))

        (agent, opt_state), aux = jax.lax.scan(
            epoch, (runner.agent, runner.opt_state), jax.random.split(k_perm, config.update_epochs)
        )
        done = traj.terminated | traj.truncated
        n_done = jnp.sum(done)
        k_gain = cbf.gains(agent["cbf"], pc.dt)
        metrics = {
            "update": runner.update + 1,
            "env_steps": (runner.update + 1) * T * B,
            "episodes": n_done,
            "mean_return": jnp.sum(traj.episode_return) / jnp.maximum(n_done, 1),
            "mean_step_reward": jnp.mean(traj.raw_reward),
            "collisions": jnp.sum(traj.terminated),
            "infeasible": jnp.sum(traj.infeasible),
            "min_h_cav": jnp.min(traj.h_cav),
            "mean_abs_u_safe": jnp.mean(jnp.abs(traj.u_safe)),
            "log_std": agent["log_std"],
            "k_cav": k_gain.k_cav,
            "k_feas": k_gain.k_feas,
            **{k: v.mean() for k, v in aux.items()},
            "ratio_first_max_dev": aux["ratio_max_dev"][0, 0],
        }
        runner = runner._replace(
            agent=agent, opt_state=opt_state, key=key, update=runner.update + 1
        )
        return runner, metrics

    return init, update
