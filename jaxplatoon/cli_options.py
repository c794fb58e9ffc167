"""The training options of ``train`` and ``sweep``, generated from :class:`~jaxplatoon.ppo.
config.TrainConfig`'s fields (:data:`CONFIG_OPTIONS`: ``--num-envs`` sets ``num_envs``,
its type from the field's default and its choices from :data:`CHOICES`), with the
platoon's (``--heterogeneous``, ``--reward``, ``--barrier``, ``--b-lead``,
``--platoon-length``, ``--cavs``), and :func:`train_config`, the config they give."""

from __future__ import annotations

import argparse

from jaxplatoon.config import BARRIERS, REWARD_PRESETS
from jaxplatoon.controllers import LEARNING_CONTROLLERS
from jaxplatoon.ppo.config import CAV_REWARDS, COUPLINGS, CRITICS, MULTIPLIERS, PRESETS, TrainConfig
from jaxplatoon.safety import FILTER_METHODS
from jaxplatoon.si import ESTIMATORS

# The TrainConfig fields train and sweep set (the flag is the field's name with dashes),
# with their help; the type comes from the field's default, the choices from CHOICES.
CONFIG_OPTIONS = {
    "controller": "what to train (default: safe_rl_si, the paper's method)",
    "total_timesteps": "environment steps in all",
    "num_envs": "platoons simulated in parallel",
    "num_steps": "rollout steps per platoon per update",
    "update_epochs": "PPO epochs per update",
    "num_minibatches": "minibatches per epoch",
    "lr": "Adam learning rate (linearly decayed)",
    "qp_method": "QP solver of the safety layer (qpax: comparison only, it calls LAPACK)",
    "estimator": "HDV model in the CBFs (default: the controller's, nominal or learned)",
    "nominal_alphas": "coefficients of the nominal HDV model a1 ds - a2 dv + a3 dv_prev "
    "used without SI (default 1 1 1; the authors' test script uses 3 3 3)",
    "slack_weight": "penalty b_j on the follower slacks in the safety layer's QP (paper: 1)",
    "coupling": "how PPO meets the safety layer (docs/method.md): consistent (the paper's "
    "estimator), authors (their code, biased), mean_penalty, mean_penalty_actor, "
    "reward_penalty (the default)",
    "correction_weight": "the weight lambda of the penalty couplings",
    "updates_per_chunk": "updates between checkpoints",
    "cost_limit": "ppo_lagrangian: the limit on the episode cost (steps with a barrier of "
    "the layer violated, plus the collision penalty; default 10)",
    "multiplier": "ppo_lagrangian: how the multiplier learns (gradient: projected ascent; "
    "pid: the PID Lagrangian)",
    "multiplier_lr": "ppo_lagrangian: the multiplier's rate of the gradient rule",
    "multiplier_init": "ppo_lagrangian: the multiplier's initial value",
    "pid_gains": "ppo_lagrangian: K_p K_i K_d of the PID rule",
    "critic": "several CAVs: ippo (each CAV's critic of its own observation, the default) "
    "or mappo (a centralised critic of the whole platoon)",
    "pooled_si": "one SI model shared by every identified driver instead of one each",
    "cav_reward": "several CAVs: own (each CAV's reward over its own sub-platoon, the "
    "default) or platoon (the CAVs' mean, shared)",
}
CHOICES = {
    "controller": LEARNING_CONTROLLERS,
    "qp_method": FILTER_METHODS,
    "estimator": ESTIMATORS,
    "coupling": tuple(COUPLINGS),
    "multiplier": MULTIPLIERS,
    "critic": CRITICS,
    "cav_reward": CAV_REWARDS,
}
ALIASES = {"qp_method": ("--qp",)}
METAVARS = {"nominal_alphas": ("A1", "A2", "A3"), "pid_gains": ("KP", "KI", "KD")}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_field(parser, name: str, help: str) -> None:
    """``--<name>`` for the TrainConfig field ``name`` (default None: the preset's)."""
    default = getattr(TrainConfig(), name)
    kw = {"help": help, "dest": name}
    if isinstance(default, bool):  # --name / --no-name; unset keeps the preset's
        kw.update(action=argparse.BooleanOptionalAction, default=None)
    elif isinstance(default, tuple):
        kw.update(type=type(default[0]), nargs=len(default))
    else:
        kw["type"] = type(default)
    if name in CHOICES:
        kw["choices"] = CHOICES[name]
    if name in METAVARS:
        kw["metavar"] = METAVARS[name]
    parser.add_argument(*ALIASES.get(name, ()), _flag(name), **kw)


def add_config_options(parser) -> None:
    """The training options ``train`` and ``sweep`` share."""
    paper = PRESETS["paper"]
    parser.add_argument(
        "--preset",
        choices=tuple(PRESETS),
        default="fast",
        help="fast: many platoons, large batches (default); paper: the paper's "
        f"hyperparameters and budget ({paper.total_timesteps:,} steps, {paper.batch_size} "
        f"per update, minibatch {paper.batch_size // paper.num_minibatches}, "
        f"{paper.update_epochs} epochs)",
    )
    for name, help in CONFIG_OPTIONS.items():
        add_field(parser, name, help)
    parser.add_argument(
        "--heterogeneous", action="store_true", help="heterogeneous OVM drivers (one SI "
        "model per platoon)",
    )  # fmt: skip
    parser.add_argument(
        "--reward",
        choices=tuple(REWARD_PRESETS),
        help="reward shaping: paper (spec section 3) or authors (their platoon_env.py)",
    )
    add_barrier_options(parser)
    _add_platoon_options(parser)
    parser.add_argument(
        "--tensorboard", action=argparse.BooleanOptionalAction, default=True, help="write "
        "TensorBoard event files beside metrics.jsonl (default where tensorboardX is "
        "installed; view with tensorboard --logdir runs)",
    )  # fmt: skip


def add_barrier_options(parser) -> None:
    """``--barrier`` and ``--b-lead``: the safety layer's CAV barrier (PlatoonConfig)."""
    parser.add_argument(
        "--barrier", choices=BARRIERS, help="the safety layer's CAV barrier: paper (h_c = "
        "s_c - tau v_c, the default) or robust (to the car ahead braking at up to --b-lead; "
        "docs/method.md)",
    )  # fmt: skip
    parser.add_argument(
        "--b-lead", type=float, dest="b_lead", help="the braking bound of the car ahead the "
        "robust barrier assumes, m/s^2 (default 5)",
    )  # fmt: skip


def _positions(text: str) -> tuple[int, ...]:
    """``2,5,8`` -> (2, 5, 8) (argparse's type of ``--cavs``)."""
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated vehicle indices such as 2,5,8, got {text!r}"
        ) from None


def _add_platoon_options(parser) -> None:
    """``--platoon-length`` and ``--cavs``: the platoon's size and its CAVs (PlatoonConfig)."""
    parser.add_argument(
        "--platoon-length", type=int, dest="platoon_length", help="vehicles in the platoon, "
        "the head included (default 5)",
    )  # fmt: skip
    parser.add_argument(
        "--cavs", type=_positions, help="the CAVs' positions, e.g. 2,5,8 (0 is the head; "
        "default 2): several CAVs train one shared actor (docs/multi.md)",
    )  # fmt: skip


def _with_platoon(platoon, args):
    """``platoon`` with the ``--platoon-length`` and ``--cavs`` given (validated)."""
    changes = {}
    if args.platoon_length is not None:
        changes["n"] = args.platoon_length
    if args.cavs is not None:
        changes["cavs"] = args.cavs
    return platoon.replace(**changes) if changes else platoon


def with_barrier(platoon, args):
    """``platoon`` with the ``--barrier`` and ``--b-lead`` given (validated)."""
    changes = {k: getattr(args, k) for k in ("barrier", "b_lead") if getattr(args, k) is not None}
    return platoon.replace(**changes) if changes else platoon


def train_config(args) -> TrainConfig:
    """The preset with the options given; ``ValueError`` on an invalid combination."""
    changes = {}
    for name in CONFIG_OPTIONS:
        value = getattr(args, name)
        if value is not None:
            changes[name] = tuple(value) if isinstance(value, list) else value
    cfg = PRESETS[args.preset]
    platoon = cfg.platoon
    if args.heterogeneous:
        platoon = platoon.replace(heterogeneous=True)
    if args.reward is not None:
        platoon = platoon.replace(reward=REWARD_PRESETS[args.reward])
    platoon = _with_platoon(with_barrier(platoon, args), args)
    if platoon != cfg.platoon:
        changes["platoon"] = platoon
    return cfg.replace(**changes)
