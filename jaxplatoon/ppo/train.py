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

import dataclasses
from dataclasses import dataclass, field
from typing import NamedTuple

import distrax
import jax
import jax.numpy as jnp
import optax

from jaxplatoon import cbf, env, safety, si
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.ppo.networks import Actor, Critic

LEARNING_CONTROLLERS = ("ppo", "safe_rl", "safe_rl_si")
CONTROLLERS = ("car_following", *LEARNING_CONTROLLERS)
DEFAULT_ESTIMATOR = {"ppo": "nominal", "safe_rl": "nominal", "safe_rl_si": "learned"}


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs. Validated when built."""

    controller: str = "safe_rl_si"
    num_envs: int = 64  # platoons collected in parallel
    num_steps: int = 128  # rollout steps per platoon per update
    total_timesteps: int = 409_600
    update_epochs: int = 4
    num_minibatches: int = 8
    lr: float = 3e-4
    anneal_lr: bool = True
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    reward_scale: float = 0.01  # rewards are multiplied by this for learning only
    init_log_std: float = 0.0
    qp_method: str = "ipm"
    estimator: str = ""  # "" = the controller's default (nominal / learned)
    learned_si: si.LearnedSIConfig = field(default_factory=si.LearnedSIConfig)
    platoon: PlatoonConfig = field(default_factory=PlatoonConfig)
    updates_per_chunk: int = 5  # updates between progress reports and checkpoints

    def __post_init__(self):
        def need(ok, name, allowed):
            if not ok:
                raise ValueError(
                    f"TrainConfig.{name} must be {allowed}, got {getattr(self, name)!r}"
                )

        need(
            self.controller in LEARNING_CONTROLLERS, "controller", f"one of {LEARNING_CONTROLLERS}"
        )
        for name in (
            "num_envs",
            "num_steps",
            "update_epochs",
            "num_minibatches",
            "updates_per_chunk",
        ):
            v = getattr(self, name)
            need(isinstance(v, int) and v >= 1, name, "an integer >= 1")
        need(
            self.total_timesteps >= self.num_envs * self.num_steps,
            "total_timesteps",
            f">= num_envs * num_steps = {self.num_envs * self.num_steps}",
        )
        need(
            (self.num_envs * self.num_steps) % self.num_minibatches == 0,
            "num_minibatches",
            "a divisor of num_envs * num_steps",
        )
        need(self.lr > 0, "lr", "> 0")
        need(0 < self.gamma <= 1, "gamma", "in (0, 1]")
        need(0 <= self.gae_lambda <= 1, "gae_lambda", "in [0, 1]")
        need(self.clip_eps > 0, "clip_eps", "> 0")
        need(self.ent_coef >= 0 and self.vf_coef >= 0, "ent_coef", ">= 0 (vf_coef too)")
        need(self.max_grad_norm > 0, "max_grad_norm", "> 0")
        need(self.reward_scale > 0, "reward_scale", "> 0")
        need(self.qp_method in ("ipm", "exact", "qpax"), "qp_method", "ipm, exact or qpax")
        need(self.estimator in ("", *si.ESTIMATORS), "estimator", f"'' or one of {si.ESTIMATORS}")

    @property
    def num_updates(self) -> int:
        return self.total_timesteps // (self.num_envs * self.num_steps)

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def estimator_kind(self) -> str:
        return self.estimator or DEFAULT_ESTIMATOR[self.controller]

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)


PRESETS = {
    # The paper's hyperparameters and budget: 500 episodes x 400 steps, 2048 transitions per
    # update (4 platoons x 512 steps), minibatch 64, 10 epochs.
    "paper": TrainConfig(
        num_envs=4,
        num_steps=512,
        total_timesteps=200_000,
        update_epochs=10,
        num_minibatches=32,
        updates_per_chunk=8,
    ),
    # Wall-clock default: many platoons, large batches (what `make train` runs).
    "fast": TrainConfig(),
}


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

    params: dict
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


def policy_mean(params, obs, s, v, f_hat, env_params, safe_action):
    """(mu, mu_s): the actor's mean and its safe projection (differentiable).

    ``safe_action`` is :func:`jaxplatoon.safety.make_safe_action`'s choice: the safety
    layer with its QP method, or the identity filter for PPO without one.
    """
    mu = Actor().apply(params["actor"], obs, env_params.a_min, env_params.a_max)
    st = env.EnvState(s=s, v=v, t=jnp.int32(0))
    mu_s, _ = safe_action(params["cbf"], mu, st, f_hat, env_params)
    return mu, mu_s


def components(config: TrainConfig):
    """The choices a config makes, made once: ``(safe_action, estimator)``."""
    method = None if config.controller == "ppo" else config.qp_method
    pc = config.platoon
    estimator = si.make(
        config.estimator_kind, pc, per_platoon=pc.heterogeneous, learned_cfg=config.learned_si
    )
    return safety.make_safe_action(method), estimator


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
        params = {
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
            params=params,
            opt_state=tx.init(params),
            env_params=env_params,
            env_state=env_state,
            obs=obs,
            si_state=si_state,
            key=key,
            ep_return=jnp.zeros((B,)),
            update=jnp.int32(0),
        )

    def env_step(runner: RunnerState, key, env_params):
        params = runner.params
        k_act, k_env, k_si = jax.random.split(key, 3)
        sigma = jnp.exp(params["log_std"])

        frozen = jax.lax.stop_gradient(params)

        def act(k, obs, state, ep, models):
            f_hat = estimator.predict(models, state, ep)
            _, mu_s = policy_mean(frozen, obs, state.s, state.v, f_hat, ep, safe_action)
            a = mu_s + sigma * jax.random.normal(k, ())
            logp = distrax.Normal(mu_s, sigma).log_prob(a)
            u, info = safe_action(frozen["cbf"], a, state, f_hat, ep)  # executed: a second pass
            value = Critic().apply(params["critic"], obs)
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
        next_value = Critic().apply(params["critic"], info["final_obs"])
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

    def gae(traj: Transition):
        """Advantages with bootstrapping on truncation, none on termination."""

        def body(carry, tr):
            adv_next = carry
            delta = tr.reward + config.gamma * tr.next_value * (1.0 - tr.terminated) - tr.value
            done = (tr.terminated | tr.truncated).astype(jnp.float32)
            adv = delta + config.gamma * config.gae_lambda * (1.0 - done) * adv_next
            return adv, adv

        _, adv = jax.lax.scan(body, jnp.zeros_like(traj.value[0]), traj, reverse=True)
        return adv, adv + traj.value

    def loss_fn(params, mb: Transition, adv, targets, env_params_mb):
        def one(obs, s, v, f_hat, ep):
            return policy_mean(params, obs, s, v, f_hat, ep, safe_action)[1]

        mu_s = jax.vmap(one, in_axes=(0, 0, 0, 0, p_axis))(
            mb.obs, mb.s, mb.v, mb.f_hat, env_params_mb
        )
        sigma = jnp.exp(params["log_std"])
        dist = distrax.Normal(mu_s, sigma)
        logp = dist.log_prob(mb.action)
        ratio = jnp.exp(logp - mb.logp)
        adv_n = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg = -jnp.minimum(
            ratio * adv_n, jnp.clip(ratio, 1 - config.clip_eps, 1 + config.clip_eps) * adv_n
        ).mean()
        value = Critic().apply(params["critic"], mb.obs)
        v_clip = mb.value + jnp.clip(value - mb.value, -config.clip_eps, config.clip_eps)
        v_loss = 0.5 * jnp.maximum((value - targets) ** 2, (v_clip - targets) ** 2).mean()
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

    def update(runner: RunnerState):
        key, k_roll, k_perm = jax.random.split(runner.key, 3)
        env_params = runner.env_params

        runner, traj = jax.lax.scan(
            lambda r, k: env_step(r, k, env_params), runner, jax.random.split(k_roll, T)
        )  # traj fields: (T, B, ...)
        adv, targets = gae(traj)

        # flatten (T, B) -> (T*B); per-platoon params follow their platoon index
        def flat(x):
            return x.reshape((T * B, *x.shape[2:]))

        data = jax.tree.map(flat, (traj, adv, targets))
        env_idx = jnp.tile(jnp.arange(B), T)

        def epoch(carry, k):
            params, opt_state = carry
            perm = jax.random.permutation(k, T * B)
            shuffled = jax.tree.map(lambda x: x[perm], data)
            idx_sh = env_idx[perm]
            mbs = jax.tree.map(
                lambda x: x.reshape((config.num_minibatches, -1, *x.shape[1:])), shuffled
            )
            idx_mb = idx_sh.reshape((config.num_minibatches, -1))

            def minibatch(carry, inp):
                params, opt_state = carry
                (tr, a, tg), ix = inp
                ep_mb = jax.tree.map(lambda x: x[ix], env_params) if per_platoon else env_params
                (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                    params, tr, a, tg, ep_mb
                )
                updates, opt_state = tx.update(grads, opt_state, params)
                params = optax.apply_updates(params, updates)
                aux["grad_norm"] = optax.tree.norm(grads)
                return (params, opt_state), aux

            return jax.lax.scan(minibatch, (params, opt_state), (mbs, idx_mb))

        (params, opt_state), aux = jax.lax.scan(
            epoch, (runner.params, runner.opt_state), jax.random.split(k_perm, config.update_epochs)
        )
        done = traj.terminated | traj.truncated
        n_done = jnp.sum(done)
        k_gain = cbf.gains(params["cbf"], pc.dt)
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
            "log_std": params["log_std"],
            "k_cav": k_gain.k_cav,
            "k_feas": k_gain.k_feas,
            **{k: v.mean() for k, v in aux.items()},
            "ratio_first_max_dev": aux["ratio_max_dev"][0, 0],
        }
        runner = runner._replace(
            params=params, opt_state=opt_state, key=key, update=runner.update + 1
        )
        return runner, metrics

    return init, update
