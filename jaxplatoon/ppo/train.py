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

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import distrax
import jax
import jax.numpy as jnp
import optax

from jaxplatoon import env, safety, si
from jaxplatoon.controllers import LEARNING_CONTROLLERS, SHIELDS
from jaxplatoon.ppo import lagrangian
from jaxplatoon.ppo.config import COUPLINGS, TrainConfig
from jaxplatoon.ppo.diagnostics import update_metrics
from jaxplatoon.ppo.losses import gae, ppo_loss
from jaxplatoon.ppo.networks import Actor, Critic


class Transition(NamedTuple):
    """One stored step of one platoon."""

    obs: jax.Array
    s: jax.Array  # (n,) state the QP was built from
    v: jax.Array
    f_hat: jax.Array  # (n,) HDV estimate the QP used
    action: jax.Array  # what the update scores: the sample a (the authors': the executed u)
    logp: jax.Array  # log N(a; mu_s, sigma) of the sample
    value: jax.Array
    next_value: jax.Array  # V of the pre-reset next observation
    reward: jax.Array  # scaled
    raw_reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    infeasible: jax.Array
    u_safe: jax.Array  # the executed pass's correction u - a
    h_cav: jax.Array
    episode_return: jax.Array  # the finished episode's return on done steps, else 0
    mean_correction: jax.Array  # mu_s - mu, the layer's correction of the actor's mean
    active: jax.Array  # (n_f + 4,) bool: rows binding in the executed pass (row_names order)
    collided: jax.Array  # a collision began on this step (terminated or not)
    collided_by: jax.Array  # (n,) bool: whose own gaps closed in it (jaxplatoon.collisions)
    cost: jax.Array  # the step's safety cost (jaxplatoon.cost)
    # ppo_lagrangian's (jaxplatoon.ppo.lagrangian), else None: the cost critic's values and
    # the finished episode's cost on done steps (else 0)
    cost_value: jax.Array | None = None
    cost_next_value: jax.Array | None = None
    episode_cost: jax.Array | None = None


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
    # a sweep member's own Hyper values (arrays), the rest are the config's; {} in a
    # single run (the learning rate is the optimiser's, in opt_state.hyperparams)
    hyper: dict = {}
    # ppo_lagrangian's multiplier state (jaxplatoon.ppo.lagrangian.init_state), else {}
    lagrange: dict = {}


class Hyper(NamedTuple):
    """The hyperparameters a sweep varies, held as data instead of static config fields.

    :func:`hyper` gives a config's own values (Python floats, folded into the program);
    :mod:`jaxplatoon.ppo.sweep` passes arrays with a leading member axis to ``init``,
    which keeps them in the runner state, as optax's ``inject_hyperparams`` keeps a
    learning rate in the optimiser state (the learning rate is kept exactly there): one
    compiled program trains every member, and :class:`Components` are built once.

    ``lr``, ``ent_coef``, ``clip_eps`` and ``vf_coef`` act in each update, and so does
    ``slack_weight``, the safety layer's follower slack penalty b_j; ``init_log_std`` and
    the initial CBF gains ``init_k_cbf`` (followers), ``init_k_cav`` (the CAV row's:
    ``TrainConfig.init_cav_gain``) and ``init_k_feas`` at
    initialisation; ``tau``, the CBFs' time headway, is written into the runner's
    ``EnvParams`` at initialisation. ``store_executed`` (1 for the ``authors`` coupling,
    else 0), ``correction_loss``, ``correction_loss_actor`` and ``correction_reward``
    (the penalty weights) are :func:`coupling_values` of the config's coupling, so one
    program can train members
    with different couplings. ``cost_limit`` and ``multiplier_lr`` are ppo_lagrangian's
    (:mod:`jaxplatoon.ppo.lagrangian`), read before each update's epochs.
    """

    lr: object
    ent_coef: object
    clip_eps: object
    vf_coef: object
    init_log_std: object
    init_k_cbf: object
    init_k_cav: object
    init_k_feas: object
    tau: object
    slack_weight: object
    store_executed: object
    correction_loss: object
    correction_loss_actor: object
    correction_reward: object
    cost_limit: object
    multiplier_lr: object


def coupling_values(coupling: str, weight: float) -> dict:
    """The coupling as numbers: ``store_executed`` (1.0: the update scores the executed
    action, the authors' estimator; 0.0: the sample), ``correction_loss`` (the weight of
    E[(mu_s - mu)^2] in the loss), ``correction_loss_actor`` (the same with the layer's
    gains held fixed in it) and ``correction_reward`` (the weight of (u - a)^2 subtracted
    from the learning reward)."""
    store_executed, penalty = COUPLINGS[coupling]
    values = dict.fromkeys(("correction_loss", "correction_loss_actor", "correction_reward"), 0.0)
    if penalty is not None:
        values[penalty] = float(weight)
    return {"store_executed": 1.0 if store_executed else 0.0, **values}


def _where(flag, x, y):
    """``x`` where ``flag`` is set, else ``y``: decided at trace time for a Python number
    (a config's own value), elementwise for a traced one (a sweep's member values)."""
    if isinstance(flag, int | float):
        return x if flag else y
    return jnp.where(flag > 0, x, y)


def _is_zero(weight) -> bool:
    """A Python zero: a config's unused penalty (a traced sweep value is never one)."""
    return isinstance(weight, int | float) and weight == 0


def _weighted(weight, x):
    """``weight * x``, or nothing at all (0.0) for a Python zero, so the unused penalty
    of a coupling costs no computation."""
    return 0.0 if _is_zero(weight) else weight * x


def hyper(config: TrainConfig) -> Hyper:
    """The config's own :class:`Hyper` values."""
    # PPO has no safety layer to couple to: its update is always the consistent one
    coupling = config.coupling if config.has_layer else "consistent"
    return Hyper(
        **coupling_values(coupling, config.correction_weight),
        lr=config.lr,
        ent_coef=config.ent_coef,
        clip_eps=config.clip_eps,
        vf_coef=config.vf_coef,
        init_log_std=config.init_log_std,
        init_k_cbf=config.init_k_cbf,
        init_k_cav=config.init_cav_gain,
        init_k_feas=config.init_k_feas,
        tau=config.platoon.tau,
        slack_weight=config.slack_weight,
        cost_limit=config.cost_limit,
        multiplier_lr=config.multiplier_lr,
    )


class Components(NamedTuple):
    """The choices a :class:`TrainConfig` makes, made once (static: closed over, never traced).

    ``safe_action`` is :func:`jaxplatoon.safety.make_safe_action`'s choice (the safety layer
    with its QP method, or the identity filter for PPO without one), ``estimator`` the
    :class:`jaxplatoon.si.Estimator` of the config's SI kind, ``tx`` the optimiser (its
    learning rate in its state) and ``hyper`` the config's own :class:`Hyper`.
    ``si_sharding``, where set, places the estimator's state on every SI step
    (:func:`jaxplatoon.ppo.sharding.model_sharding`: each device trains its own models).
    """

    config: TrainConfig
    safe_action: Callable
    estimator: si.Estimator
    tx: optax.GradientTransformation
    hyper: Hyper
    si_sharding: object = None


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam with global-norm clipping; the learning rate anneals linearly per update from
    its value in the optimiser's state (``inject_hyperparams``: ``config.lr``, or a sweep
    member's own, set at ``init``)."""
    n_sgd = config.update_epochs * config.num_minibatches

    @optax.inject_hyperparams
    def adam(learning_rate):
        def schedule(count):
            frac = 1.0 - (count // n_sgd) / config.num_updates
            return learning_rate * frac

        return optax.chain(
            optax.clip_by_global_norm(config.max_grad_norm),
            optax.adam(learning_rate=schedule if config.anneal_lr else learning_rate, eps=1e-5),
        )

    return adam(learning_rate=config.lr)


def _init_optimizer(tx, agent, lr):
    """``tx``'s state for ``agent``, with the learning rate ``lr`` in it."""
    state = tx.init(agent)
    rate = jnp.asarray(lr, state.hyperparams["learning_rate"].dtype)
    return state._replace(hyperparams={**state.hyperparams, "learning_rate": rate})


def member_values(h: Hyper) -> dict:
    """The fields of ``h`` a runner keeps: the traced (a sweep member's own) ones, but the
    learning rate, which the optimiser's state holds."""
    return {f: v for f, v in h._asdict().items() if f != "lr" and not isinstance(v, int | float)}


def runner_hyper(c: Components, runner: RunnerState) -> Hyper:
    """The :class:`Hyper` a runner trains with: the config's, with its own values."""
    return c.hyper._replace(**runner.hyper)


def components(config: TrainConfig, si_sharding=None) -> Components:
    """The safety layer, the estimator and the optimiser a config asks for."""
    method = config.qp_method if config.has_layer else None
    pc = config.platoon
    estimator = si.make(
        config.estimator_kind,
        pc,
        per_platoon=pc.heterogeneous,
        learned_cfg=config.learned_si,
        nominal_alphas=config.nominal_alphas,
        pooled=config.pooled_si,
    )
    return Components(
        config,
        safety.make_safe_action(method, config.slack_weight),
        estimator,
        make_optimizer(config),
        hyper(config),
        si_sharding,
    )


def _layer(c: Components, h: Hyper):
    """The safety layer with the follower slack weight of ``h``."""
    return partial(c.safe_action, slack_weight=h.slack_weight)


def _platoon_axis(c: Components):
    """vmap axis of EnvParams: 0 with heterogeneous drivers (one draw per platoon)."""
    return 0 if c.config.platoon.heterogeneous else None


def make_env_params(config: TrainConfig, key) -> env.EnvParams:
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


def init_runner(c: Components, key, h: Hyper | None = None) -> RunnerState:
    """Fresh networks at the initial CBF gains (the paper's {1, ..., 1, 10} by default, the
    CAV row's the barrier's own: ``TrainConfig.init_cav_gain``),
    reset platoons, a fresh estimator. ``h`` defaults to the config's :func:`hyper`; its
    traced values (a sweep member's) are kept in the runner (:func:`member_values`)."""
    config, pc, B = c.config, c.config.platoon, c.config.num_envs
    h = c.hyper if h is None else h
    k_env, k_actor, k_critic, k_si, k_reset, key = jax.random.split(key, 6)
    env_params = make_env_params(config, k_env)
    if h.tau is not pc.tau:  # a swept headway (traced): the CBFs of every platoon use it
        env_params = env_params.replace(tau=jnp.full_like(env_params.tau, h.tau))
    dummy = jnp.zeros((2 * pc.n - 1,))
    agent = {
        "actor": Actor().init(k_actor, dummy, -5.0, 5.0),
        "critic": Critic().init(k_critic, dummy),
        "log_std": jnp.asarray(h.init_log_std, jnp.float32),
        "cbf": safety.init_theta(
            pc.n - 1 - pc.cav, pc.dt, h.init_k_cbf, h.init_k_feas, h.init_k_cav
        ),
    }
    if config.is_lagrangian:  # its own key: the other parameters are every controller's
        agent["cost_critic"] = Critic().init(jax.random.fold_in(k_critic, 1), dummy)
    obs, env_state = jax.vmap(env.reset, in_axes=(0, _platoon_axis(c)))(
        jax.random.split(k_reset, B), env_params
    )
    return RunnerState(
        agent=agent,
        opt_state=_init_optimizer(c.tx, agent, h.lr),
        env_params=env_params,
        env_state=env_state,
        obs=obs,
        si_state=c.estimator.init(k_si, B),
        key=key,
        ep_return=jnp.zeros((B,)),
        update=jnp.int32(0),
        hyper=member_values(h),
        lagrange=lagrangian.init_state(config, B) if config.is_lagrangian else {},
    )


def _acting(c: Components, h: Hyper, agent):
    """``act(key, obs, state, env_params, models)`` of one platoon in the rollout: the safe
    mean, a sample around it, the executed action through the layer, and what is stored
    (``h``'s coupling), with the value of ``obs``."""
    sigma = jnp.exp(agent["log_std"])
    frozen = jax.lax.stop_gradient(agent)
    layer = _layer(c, h)

    def act(k, obs, state, ep, models):
        f_hat = c.estimator.predict(models, state, ep)
        mu = Actor().apply(frozen["actor"], obs, ep.a_min, ep.a_max)
        z = jax.random.normal(k, ())

        def sample(mu_s):  # the authors' code clips it to the actuator box before scoring it
            a = mu_s + sigma * z
            return _where(h.store_executed, jnp.clip(a, ep.a_min, ep.a_max), a)

        # the safe mean, then the executed action: the sample through the layer again
        mu_s, _, a, u, info = safety.mean_then_sample(
            layer, frozen["cbf"], mu, sample, state, f_hat, ep
        )
        logp = distrax.Normal(mu_s, sigma).log_prob(a)
        value = Critic().apply(agent["critic"], obs)
        stored = _where(h.store_executed, u, a)  # authors: the executed action, a's log-prob
        active = safety.active_rows(info)
        return f_hat, stored, logp, u, info.infeasible, u - a, info.h_cav, value, mu_s - mu, active

    return act


def env_step(
    c: Components, runner: RunnerState, key, env_params=None
) -> tuple[RunnerState, Transition]:
    """One step of every platoon: act through the layer, step, identify online, store.

    ``env_params`` defaults to ``runner.env_params``. :func:`update` passes them in
    explicitly, so the rollout scan holds them as a loop constant rather than as carried
    state (XLA can then hoist work on them out of the loop). The runner's
    :func:`runner_hyper` gives the coupling: what is stored and the reward penalty."""
    config, B, p_axis = c.config, c.config.num_envs, _platoon_axis(c)
    agent = runner.agent
    env_params = runner.env_params if env_params is None else env_params
    k_act, k_env, k_si = jax.random.split(key, 3)
    h = runner_hyper(c, runner)
    act = _acting(c, h, agent)
    f_hat, stored, logp, u, infeasible, u_safe, h_c, value, mean_corr, active = jax.vmap(
        act, in_axes=(0, 0, 0, p_axis, c.estimator.platoon_axis)
    )(jax.random.split(k_act, B), runner.obs, runner.env_state, env_params, runner.si_state)
    obs, nxt, reward, term, trunc, info = jax.vmap(env.step, in_axes=(0, 0, 0, p_axis))(
        jax.random.split(k_env, B), runner.env_state, u, env_params
    )
    next_value = Critic().apply(agent["critic"], info["final_obs"])
    st0 = runner.env_state
    was_collided = jnp.any(st0.s[:, 1:] <= 0.0, axis=-1)  # only without termination
    # online identification from the observed transition (collisions excluded)
    x, y = jax.vmap(
        lambda s, v, acc, ep: si.transitions(s, v, v + ep.dt * acc, ep),
        in_axes=(0, 0, 0, p_axis),
    )(st0.s, st0.v, info["accel"], env_params)
    si_state, _ = c.estimator.observe(
        k_si, _placed_models(c, runner.si_state), x, y, ~(info["collided"] | was_collided)
    )
    si_state = _placed_models(c, si_state)
    ep_return = runner.ep_return + reward
    done = term | trunc
    cost, lagrange, costs = info["cost"], runner.lagrange, {}
    if config.is_lagrangian:
        lagrange, ep_cost = lagrangian.running_cost(lagrange, cost, done)
        value_c, next_value_c = lagrangian.cost_values(agent, runner.obs, info["final_obs"])
        costs = dict(cost_value=value_c, cost_next_value=next_value_c, episode_cost=ep_cost)
    # reward_penalty: the layer's correction of the executed sample costs learning reward
    learn_reward = reward - _weighted(h.correction_reward, u_safe**2)
    tr = Transition(
        obs=runner.obs,
        s=st0.s,
        v=st0.v,
        f_hat=f_hat,
        action=stored,
        logp=logp,
        value=value,
        next_value=next_value,
        reward=learn_reward * config.reward_scale,
        raw_reward=reward,
        terminated=term,
        truncated=trunc,
        infeasible=infeasible,
        u_safe=u_safe,
        h_cav=h_c,
        episode_return=jnp.where(done, ep_return, 0.0),
        mean_correction=mean_corr,
        active=active,
        collided=info["collided"] & ~was_collided,
        collided_by=info["collided_by"] & ~was_collided[:, None],
        cost=cost,
        **costs,
    )
    runner = runner._replace(
        env_state=nxt, obs=obs, si_state=si_state, ep_return=jnp.where(done, 0.0, ep_return),
        lagrange=lagrange,
    )  # fmt: skip
    return runner, tr


def _placed_models(c: Components, si_state):
    """``si_state`` on ``c.si_sharding`` (each device its own models), where set."""
    if c.si_sharding is None or si_state is None:
        return si_state
    return jax.lax.with_sharding_constraint(si_state, c.si_sharding)


def loss_fn(c: Components, h: Hyper, agent, mb: Transition, adv, targets, env_params_mb):
    """The PPO loss of one minibatch, its mean actions recomputed through the layer."""

    def one(obs, s, v, f_hat, ep):
        return policy_mean(agent, obs, s, v, f_hat, ep, _layer(c, h))

    mu, mu_s = jax.vmap(one, in_axes=(0, 0, 0, 0, _platoon_axis(c)))(
        mb.obs, mb.s, mb.v, mb.f_hat, env_params_mb
    )
    value = Critic().apply(agent["critic"], mb.obs)
    if c.config.is_lagrangian:  # the cost critic's targets beside the reward critic's
        targets, cost_targets = targets
    total, aux = ppo_loss(mu_s, jnp.exp(agent["log_std"]), value, mb, adv, targets, h)
    if c.config.is_lagrangian:
        aux["cost_value_loss"] = lagrangian.cost_value_loss(agent, mb, cost_targets, h.clip_eps)
        total = total + h.vf_coef * aux["cost_value_loss"]
    # mean_penalty: the layer's correction of the mean, differentiated through the QP
    penalty = jnp.mean((mu_s - mu) ** 2)
    aux["correction_penalty"] = penalty
    total = total + _weighted(h.correction_loss, penalty)
    if not _is_zero(h.correction_loss_actor):  # its second QP pass only where it is used
        fixed = _actor_penalty(c, h, agent, mu, mb, env_params_mb)
        total = total + h.correction_loss_actor * fixed
    return total, aux


def _actor_penalty(c: Components, h: Hyper, agent, mu, mb: Transition, env_params_mb):
    """E[(mu_s - mu)^2] with the layer's gains held fixed (``mean_penalty_actor``): the same
    QP solved again in closed form (:func:`jaxplatoon.cbf.solve_exact`, the exact active-set
    sensitivity in u_rl) on stop-gradient gains, so its gradient reaches the actor only."""
    cbf_fixed = jax.lax.stop_gradient(agent["cbf"])

    def one(m, s, v, f_hat, ep):
        st = env.EnvState(s=s, v=v, t=jnp.int32(0))
        u, _ = safety.safe_action(cbf_fixed, m, st, f_hat, ep, "exact", slack_weight=h.slack_weight)
        return u

    mu_fixed = jax.vmap(one, in_axes=(0, 0, 0, 0, _platoon_axis(c)))(
        mu, mb.s, mb.v, mb.f_hat, env_params_mb
    )
    return jnp.mean((mu_fixed - mu) ** 2)


def sgd_epochs(c: Components, h: Hyper, agent, opt_state, data, env_params, key, loss=None):
    """``update_epochs`` shuffled passes of minibatch steps over the flattened rollout.

    ``data`` is ``(traj, adv, targets)`` flattened to (T*B, ...); per-platoon EnvParams
    follow each sample's platoon index. ``loss`` defaults to :func:`loss_fn` (the
    multi-agent trainer passes its own, :mod:`jaxplatoon.multi.train`). Returns
    ``(agent, opt_state, aux)`` with aux of shape (epochs, minibatches).
    """
    loss = loss_fn if loss is None else loss
    config = c.config
    n = config.num_envs * config.num_steps
    env_idx = jnp.tile(jnp.arange(config.num_envs), config.num_steps)

    def split(x):
        return x.reshape((config.num_minibatches, -1, *x.shape[1:]))

    def minibatch(carry, inp):
        agent, opt_state = carry
        (tr, a, tg), ix = inp
        ep_mb = (
            env_params if _platoon_axis(c) is None else jax.tree.map(lambda x: x[ix], env_params)
        )
        (_, aux), grads = jax.value_and_grad(partial(loss, c, h), has_aux=True)(
            agent, tr, a, tg, ep_mb
        )
        updates, opt_state = c.tx.update(grads, opt_state, agent)
        agent = optax.apply_updates(agent, updates)
        aux["grad_norm"] = optax.tree.norm(grads)
        return (agent, opt_state), aux

    def epoch(carry, k):
        perm = jax.random.permutation(k, n)
        mbs = jax.tree.map(lambda x: split(x[perm]), data)
        return jax.lax.scan(minibatch, carry, (mbs, split(env_idx[perm])))

    (agent, opt_state), aux = jax.lax.scan(
        epoch, (agent, opt_state), jax.random.split(key, config.update_epochs)
    )
    return agent, opt_state, aux


def update(c: Components, runner: RunnerState):
    """One PPO update: a rollout of ``num_steps``, GAE, then :func:`sgd_epochs`; returns
    ``(runner, metrics)``. The runner's :func:`runner_hyper` gives the hyperparameters."""
    h = runner_hyper(c, runner)
    T, B = c.config.num_steps, c.config.num_envs
    key, k_roll, k_perm = jax.random.split(runner.key, 3)
    env_params = runner.env_params
    runner, traj = jax.lax.scan(
        lambda r, k: env_step(c, r, k, env_params), runner, jax.random.split(k_roll, T)
    )  # traj fields: (T, B, ...)
    adv, targets = gae(traj, c.config.gamma, c.config.gae_lambda)
    extra = {}
    if c.config.is_lagrangian:  # the multiplier learns first, then weighs the cost's advantage
        lagrange, adv, targets, extra = _lagrangian_advantage(
            c, h, runner.lagrange, traj, adv, targets
        )
        runner = runner._replace(lagrange=lagrange)
    data = jax.tree.map(lambda x: x.reshape((T * B, *x.shape[2:])), (traj, adv, targets))
    agent, opt_state, aux = sgd_epochs(
        c, h, runner.agent, runner.opt_state, data, runner.env_params, k_perm
    )
    metrics = {**update_metrics(c, runner, traj, aux, agent), **extra}
    runner = runner._replace(agent=agent, opt_state=opt_state, key=key, update=runner.update + 1)
    return runner, metrics


def _lagrangian_advantage(c: Components, h: Hyper, lagrange: dict, traj: Transition, adv, targets):
    """ppo_lagrangian's step between GAE and the epochs: the multiplier learns from the
    rollout's finished episodes, then the actor's advantage is the Lagrangian's and the
    targets are the reward critic's and the cost critic's (GAE on the scaled cost)."""
    config = c.config
    done = traj.terminated | traj.truncated
    rule = lagrangian.Settings(config.multiplier, h.cost_limit, h.multiplier_lr, config.pid_gains)
    lagrange, j_c = lagrangian.learn_multiplier(lagrange, traj.episode_cost, done, rule)
    cost_traj = traj._replace(
        reward=traj.cost * config.reward_scale, value=traj.cost_value,
        next_value=traj.cost_next_value,
    )  # fmt: skip
    adv_c, cost_targets = gae(cost_traj, config.gamma, config.gae_lambda)
    lam = lagrange["multiplier"]
    adv = lagrangian.combined_advantage(adv, adv_c, lam)
    return lagrange, adv, (targets, cost_targets), {"multiplier": lam, "episode_cost": j_c}


def make_trainer(config: TrainConfig, si_sharding=None):
    """Returns ``(init(key) -> RunnerState, update(runner) -> (runner, metrics))``.

    ``update`` is one PPO update (rollout, GAE, epochs of minibatch steps); ``train`` of
    :func:`make_train` scans it ``num_updates`` times. Both are pure; ``init`` takes an
    optional :class:`Hyper` (default: the config's own values), which the runner keeps.
    ``si_sharding`` splits the SI models over devices (:class:`Components`; the runner
    must then be placed on the same devices).
    """
    if config.controller not in LEARNING_CONTROLLERS:
        raise ValueError(
            f"{config.controller} is not trained: it shields the actor of a "
            f"{SHIELDS[config.controller]} run (evaluate --controller {config.controller} "
            "--run-dir RUN)"
        )
    if config.platoon.cavs:  # several CAVs: multi-agent PPO with a shared actor
        from jaxplatoon.multi.train import make_trainer as multi_trainer

        return multi_trainer(config, si_sharding)
    c = components(config, si_sharding)
    return partial(init_runner, c), partial(update, c)


def make_chunk(update, size: int):
    """``chunk(runner, n) -> (runner, metrics)``: ``n <= size`` updates in one compiled
    program whatever ``n`` is (it is traced, the loop bound of a ``fori_loop``); the
    metrics have ``size`` rows, rows ``n`` onwards zero. The last, shorter chunk of a run
    (97 paper-preset updates in chunks of 8 leave one) then reuses the program of the
    others instead of compiling its own."""

    update = jax.jit(update)  # traced once: eval_shape's trace is reused by the loop body

    def chunk(runner, n):
        like = jax.eval_shape(update, runner)[1]
        rows = jax.tree.map(lambda x: jnp.zeros((size, *x.shape), x.dtype), like)

        def body(i, carry):
            runner, rows = carry
            runner, m = update(runner)
            return runner, jax.tree.map(lambda buf, x: buf.at[i].set(x), rows, m)

        return jax.lax.fori_loop(0, n, body, (runner, rows))

    return chunk


def make_train(config: TrainConfig):
    """A pure ``train(key) -> (RunnerState, metrics)``: :func:`make_trainer`'s update scanned
    ``num_updates`` times. ``jax.jit(jax.vmap(train))(keys)`` trains several seeds."""
    init, step = make_trainer(config)

    def train(key):
        runner = init(key)
        return jax.lax.scan(lambda r, _: step(r), runner, None, config.num_updates)

    return train
