"""PPO in Flax through the differentiable safety layer (spec section 5)."""

from jaxplatoon.ppo.networks import Actor, Critic
from jaxplatoon.ppo.train import (
    CONTROLLERS,
    LEARNING_CONTROLLERS,
    PRESETS,
    RunnerState,
    TrainConfig,
    Transition,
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
    "make_train",
    "make_trainer",
    "policy_mean",
]
