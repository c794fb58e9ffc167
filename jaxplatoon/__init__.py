"""jaxplatoon: safe reinforcement learning for mixed-autonomy platoons, in JAX."""

from jaxplatoon import cbf, qp, si
from jaxplatoon.car_following import (
    IDMParams,
    OVMParams,
    car_following,
    idm,
    ovm,
    ovm_desired_speed,
    sample_ovm_params,
)
from jaxplatoon.config import (
    HeterogeneityConfig,
    IDMConfig,
    OVMConfig,
    PlatoonConfig,
    RewardConfig,
)
from jaxplatoon.controllers import as_policy
from jaxplatoon.dynamics import assemble_accelerations, euler_step, hdv_accelerations
from jaxplatoon.env import (
    EnvParams,
    EnvState,
    equilibrium,
    make_params,
    observation,
    reset,
    reward_terms,
    scenario_batch,
    scenario_params,
    step,
    step_env,
    transition,
    true_accelerations,
)
from jaxplatoon.pretrained import load_pretrained
from jaxplatoon.process import use_host_devices
from jaxplatoon.qp import solve_qp
from jaxplatoon.rollout import Trajectory, metrics, rollout, simulate
from jaxplatoon.safety import SafetyInfo, safe_policy, safety_filter
from jaxplatoon.scenarios import Disturbance, brake_ahead, grid_cell, no_disturbance, surge_behind

__version__ = "0.1.0"
