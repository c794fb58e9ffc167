"""Training configuration: :class:`TrainConfig` and the presets (spec section 5)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from jaxplatoon import controllers
from jaxplatoon.config import PlatoonConfig, require
from jaxplatoon.controllers import LEARNING_CONTROLLERS, SHIELDS
from jaxplatoon.safety import FILTER_METHODS
from jaxplatoon.si import ESTIMATORS
from jaxplatoon.si.learned import LearnedSIConfig

# How PPO is coupled to the safety layer (see jaxplatoon.ppo.train for each one's update):
# - "consistent": store the sample a ~ N(mu_s, sigma) and its log-prob; the update scores
#   the same a (ratio exactly 1 before the first step). The paper's estimator.
# - "authors": the authors' code: the sample clipped to the actuator box, its log-prob, but
#   the executed post-QP action QP(a) stored. Biased (the ratio is not 1 wherever the QP
#   moved the sample); PPO's clipping then pushes the mean out of the layer's active set.
# - "mean_penalty": consistent, plus correction_weight * E[(mu_s - mu)^2] in the actor's
#   loss, differentiated through the layer (the mean is pulled out of the active set).
# - "mean_penalty_actor": as mean_penalty, but the penalty reaches the actor only: it is
#   computed with the layer's gains held fixed (a second, closed-form pass of the same QP),
#   so it cannot buy a smaller correction by weakening the constraints.
# - "reward_penalty": consistent, with correction_weight * (u - a)^2 subtracted from the
#   learning reward (the layer's correction of the executed sample costs return).
# Each coupling as data: whether the update scores the executed action, and the Hyper
# field its correction_weight goes to (None: no penalty).
COUPLINGS = {
    "consistent": (False, None),
    "authors": (True, None),
    "mean_penalty": (False, "correction_loss"),
    "mean_penalty_actor": (False, "correction_loss_actor"),
    "reward_penalty": (False, "correction_reward"),
}


# How ppo_lagrangian's multiplier learns (jaxplatoon.ppo.lagrangian.MULTIPLIER_RULES)
MULTIPLIERS = ("gradient", "pid")

# Several CAVs (jaxplatoon.multi): the critics and rewards of TrainConfig.critic and
# .cav_reward, and the controllers and couplings its trainer has
CRITICS = ("ippo", "mappo")
CAV_REWARDS = ("own", "platoon")
MULTI_CONTROLLERS = ("ppo", "safe_rl", "safe_rl_si")
MULTI_COUPLINGS = ("consistent", "authors", "mean_penalty", "reward_penalty")


def _check_several_cavs(cfg) -> None:
    """The multi-agent fields, and with several CAVs what :mod:`jaxplatoon.multi` trains."""
    require(cfg.critic in CRITICS, cfg, "critic", f"one of {CRITICS}")
    require(cfg.cav_reward in CAV_REWARDS, cfg, "cav_reward", f"one of {CAV_REWARDS}")
    if cfg.platoon.cavs:
        require(cfg.controller in MULTI_CONTROLLERS, cfg, "controller",
                f"one of {MULTI_CONTROLLERS} with several CAVs")  # fmt: skip
        require(cfg.coupling in MULTI_COUPLINGS, cfg, "coupling",
                f"one of {MULTI_COUPLINGS} with several CAVs")  # fmt: skip


def _finite(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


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
    # theta_cbf's initial gains (spec: 1 for the CAV and follower CBFs, 10 for feasibility);
    # files written before these fields existed read as the defaults
    init_k_cbf: float = field(default=1.0, metadata={"optional": True})
    init_k_feas: float = field(default=10.0, metadata={"optional": True})
    # the CAV row's initial gain alone; 0 = the barrier's own (barriers.BARRIERS: the
    # paper's init_k_cbf, the robust barrier 1/dt, its one-step shield form)
    init_k_cav: float = field(default=0.0, metadata={"optional": True})
    # the penalty b_j on the follower slacks of the safety layer's QP (paper: 1)
    slack_weight: float = field(default=1.0, metadata={"optional": True})
    # The policy-QP coupling (one of COUPLINGS) and the weight of its penalty. The default,
    # reward_penalty with weight 1, was chosen by the coupling ablation of `make reproduce`
    # (results/REPORT.md); "consistent" is the paper's literal estimator. Files written
    # before the field existed were trained with "consistent".
    coupling: str = field(
        default="reward_penalty", metadata={"optional": True, "missing": "consistent"}
    )
    correction_weight: float = field(default=1.0, metadata={"optional": True})
    qp_method: str = "ipm"
    estimator: str = ""  # "" = the controller's default (nominal / learned)
    learned_si: LearnedSIConfig = field(default_factory=LearnedSIConfig)
    # The nominal HDV model F = a1 ds - a2 dv + a3 dv_prev of "safe RL without SI" (the
    # nominal estimator): (1, 1, 1), the learned model's untrained values; the authors' test
    # script uses (3, 3, 3), which changes whether that controller collides in S2.
    nominal_alphas: tuple[float, float, float] = (1.0, 1.0, 1.0)
    platoon: PlatoonConfig = field(default_factory=PlatoonConfig)
    updates_per_chunk: int = 5  # updates between progress reports and checkpoints
    # ppo_lagrangian (jaxplatoon.ppo.lagrangian): the limit d on the episode cost (steps
    # with a barrier of the layer violated, plus the collision penalty: jaxplatoon.cost; 10
    # in 400 steps is OmniSafe's default rate, 25 in 1000), how the multiplier learns
    # ("gradient": projected ascent at multiplier_lr; "pid": Stooke et al. 2020's PID
    # Lagrangian with pid_gains (K_p, K_i, K_d)) and where it starts
    cost_limit: float = field(default=10.0, metadata={"optional": True})
    multiplier: str = field(default="gradient", metadata={"optional": True})
    multiplier_lr: float = field(default=0.035, metadata={"optional": True})
    multiplier_init: float = field(default=0.001, metadata={"optional": True})
    pid_gains: tuple[float, float, float] = field(
        default=(0.1, 0.01, 0.01), metadata={"optional": True}
    )
    # Several CAVs (PlatoonConfig.cavs; jaxplatoon.multi): one actor shared by every CAV,
    # its critic ("ippo": each CAV's value of its own observation; "mappo": a centralised
    # critic of the whole platoon and the CAV's index) and its reward ("own": over its own
    # sub-platoon; "platoon": the mean over the CAVs, the same for each)
    critic: str = field(default="ippo", metadata={"optional": True})
    cav_reward: str = field(default="own", metadata={"optional": True})
    # one SI model shared by every identified driver (learned and RLS estimators) instead
    # of one per driver: the drivers' parameters shared, every driver's transitions in it
    pooled_si: bool = field(default=False, metadata={"optional": True})

    def __post_init__(self):
        def need(ok, name, allowed):
            require(ok, self, name, allowed)

        _check_several_cavs(self)

        # a shield is a trained controller's config, evaluated behind the layer
        known = (*LEARNING_CONTROLLERS, *SHIELDS)
        need(self.controller in known, "controller", f"one of {known}")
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
        need(
            0 < self.init_k_cbf * self.platoon.dt <= 1,
            "init_k_cbf",
            f"in (0, 1/dt] = (0, {1 / self.platoon.dt:g}]",
        )
        need(
            self.init_k_cav == 0 or 0 < self.init_k_cav * self.platoon.dt <= 1,
            "init_k_cav",
            f"0 (the barrier's own) or in (0, 1/dt] = (0, {1 / self.platoon.dt:g}]",
        )
        need(self.init_k_feas > 0, "init_k_feas", "> 0")
        need(self.slack_weight > 0, "slack_weight", "> 0")
        need(self.coupling in COUPLINGS, "coupling", f"one of {tuple(COUPLINGS)}")
        need(self.correction_weight >= 0, "correction_weight", ">= 0")
        shared_learned = self.estimator_kind == "learned" and not self.platoon.heterogeneous
        per_step = self.num_envs * (self.identified_drivers if self.pooled_si else 1)
        need(
            not shared_learned or per_step <= self.learned_si.buffer,
            "num_envs",
            f"<= learned_si.buffer = {self.learned_si.buffer} with shared learned SI (each "
            "step adds one transition per platoon to the models' replay buffers, one per "
            "identified driver with pooled_si; raise learned_si.buffer for more platoons)",
        )
        need(self.qp_method in FILTER_METHODS, "qp_method", f"one of {FILTER_METHODS}")
        need(self.estimator in ("", *ESTIMATORS), "estimator", f"'' or one of {ESTIMATORS}")
        need(
            len(self.nominal_alphas) == 3 and all(float(a) >= 0 for a in self.nominal_alphas),
            "nominal_alphas",
            "three coefficients >= 0",
        )
        need(_finite(self.cost_limit) and self.cost_limit >= 0, "cost_limit", "finite, >= 0")
        need(self.multiplier in MULTIPLIERS, "multiplier", f"one of {MULTIPLIERS}")
        need(_finite(self.multiplier_lr) and self.multiplier_lr > 0, "multiplier_lr",
             "finite, > 0")  # fmt: skip
        need(_finite(self.multiplier_init) and self.multiplier_init >= 0, "multiplier_init",
             "finite, >= 0")  # fmt: skip
        need(
            len(self.pid_gains) == 3 and all(_finite(g) and g >= 0 for g in self.pid_gains),
            "pid_gains",
            "three finite gains >= 0 (K_p, K_i, K_d)",
        )

    @property
    def num_updates(self) -> int:
        return self.total_timesteps // (self.num_envs * self.num_steps)

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps

    @property
    def identified_drivers(self) -> int:
        """How many HDVs the estimator identifies (:func:`jaxplatoon.si.positions`)."""
        from jaxplatoon.si import positions

        return len(positions(self.platoon.n, self.platoon.cavs or self.platoon.cav))

    @property
    def estimator_kind(self) -> str:
        return self.estimator or controllers.make(self.controller).estimator

    @property
    def init_cav_gain(self) -> float:
        """The CAV row's initial gain (1/s): ``init_k_cav``, or where that is 0 the
        barrier's own (:data:`jaxplatoon.barriers.BARRIERS`; the paper's is ``init_k_cbf``)."""
        from jaxplatoon.barriers import BARRIERS

        own = BARRIERS[self.platoon.barrier].init_k_cav(self.platoon.dt)
        return self.init_k_cav or (self.init_k_cbf if own is None else own)

    @property
    def is_lagrangian(self) -> bool:
        """Whether PPO learns a multiplier on the safety cost (``ppo_lagrangian``)."""
        return controllers.make(self.controller).lagrangian

    @property
    def has_layer(self) -> bool:
        """Whether the controller's actions pass the safety layer."""
        return controllers.make(self.controller).layer

    def shield(self) -> TrainConfig:
        """The config that evaluates this run's actor behind the safety layer at test time
        (its :data:`~jaxplatoon.controllers.SHIELDS` row: ``ppo_shielded`` of a ``ppo``
        run), with the run's own HDV model: its identification state where it trained one
        beside PPO (``estimator="learned"``, as safe_rl_si's), else the nominal model."""
        names = [n for n, of in SHIELDS.items() if of == self.controller]
        if not names:
            shielded = sorted(set(SHIELDS.values()))
            raise ValueError(f"a shield reads a run of {shielded}, not of {self.controller}")
        return self.replace(controller=names[0], estimator=self.estimator_kind)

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
