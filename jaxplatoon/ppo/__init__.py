"""PPO in Flax through the differentiable safety layer (spec section 5).

Laid out like brax's agents: :mod:`.config` (``TrainConfig``, presets), :mod:`.networks`,
:mod:`.losses` (GAE, the PPO loss), :mod:`.train` (``make_trainer``, ``make_train``),
:mod:`.policy` (``trained_policy``, a trained controller from a runner),
:mod:`.checkpoint` (orbax checkpoints, ``load_run``) and :mod:`.run` (the training loop
on disk).
"""

from jaxplatoon.controllers import CONTROLLERS, LEARNING_CONTROLLERS
from jaxplatoon.ppo.config import PRESETS, TrainConfig
from jaxplatoon.ppo.losses import gae, ppo_loss
from jaxplatoon.ppo.networks import Actor, Critic
from jaxplatoon.ppo.policy import PolicyParts, identifying_policy, trained_policy
from jaxplatoon.ppo.train import (
    Components,
    RunnerState,
    Transition,
    components,
    make_chunk,
    make_train,
    make_trainer,
    policy_mean,
)

__all__ = [
    "Actor",
    "CONTROLLERS",
    "Critic",
    "LEARNING_CONTROLLERS",
    "PRESETS",
    "RunnerState",
    "TrainConfig",
    "Transition",
    "Components",
    "PolicyParts",
    "identifying_policy",
    "components",
    "gae",
    "make_chunk",
    "make_train",
    "make_trainer",
    "policy_mean",
    "ppo_loss",
    "trained_policy",
]
