"""Programs compiled ahead, on a background thread (:mod:`jaxplatoon.background`): a run's
evaluation is one program per configuration whose arrays are its arguments
(:class:`jaxplatoon.evaluation.WithParts`), compiled while the run trains; the call then
compiles nothing, and reads the arrays it is given."""

import json

import jax
import numpy as np
import pytest

from jaxplatoon import background
from jaxplatoon.evaluation import WithParts, compile_ahead, evaluate_controllers
from jaxplatoon.ppo import TrainConfig, make_trainer
from jaxplatoon.ppo.policy import PolicyParts, policy_of_parts, trained_policy
from jaxplatoon.testing import compiled_names

CFG = TrainConfig(controller="safe_rl", num_envs=4, num_steps=16, total_timesteps=64,
                  update_epochs=1, num_minibatches=2, qp_method="exact")  # fmt: skip


def test_the_background_hands_back_the_result_or_the_exception():
    assert background.start(lambda a, b=0: a + b, 2, b=3).result(timeout=60) == 5
    with pytest.raises(ZeroDivisionError):
        background.start(lambda: 1 / 0).result(timeout=60)
    # held work starts at the release, not before
    ran = []
    held = background.after_release(lambda: ran.append(1) or "ran")
    assert not held.done() and ran == []
    background.release()
    assert held.result(timeout=60) == "ran" and ran == [1]
    background.release()  # nothing waits: nothing happens
    assert ran == [1]


def test_a_runs_evaluation_is_one_program_per_configuration_compiled_ahead():
    runner = jax.jit(make_trainer(CFG)[0])(jax.random.key(0))
    parts = PolicyParts(runner.agent, runner.si_state)
    other = parts._replace(agent=jax.tree.map(lambda x: x * 1.5, parts.agent))
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), parts)
    platoon, key = CFG.platoon, jax.random.key(1234)

    def evaluated(p):
        return evaluate_controllers({"x": WithParts(policy_of_parts(CFG), p)}, platoon, key, 4)

    ahead = background.start(
        compile_ahead, {"x": WithParts(policy_of_parts(CFG), abstract)}, platoon, key, 4
    )
    ahead.result(timeout=600)
    got = {}
    names = compiled_names(lambda: got.update(a=evaluated(parts), b=evaluated(other)))
    assert "jit(run)" not in names, names  # both runs: the program compiled ahead
    assert policy_of_parts(CFG) is policy_of_parts(CFG.replace())  # one per configuration
    # it reads the arrays it is given: other weights, another evaluation
    assert json.dumps(got["a"]) != json.dumps(got["b"])
    # the same numbers as the policy with its weights as constants, to float round-off
    closed = {}
    names = compiled_names(
        lambda: closed.update(
            evaluate_controllers({"x": trained_policy(runner, CFG)}, platoon, key, 4)
        )
    )
    assert "jit(one)" in names, names  # (the listener sees what a call compiles)
    for case, row in closed["x"].items():
        for k, v in row.items():
            if isinstance(v, float):
                np.testing.assert_allclose(got["a"]["x"][case][k], v, rtol=1e-5, err_msg=k)
            elif k != "active":
                assert got["a"]["x"][case][k] == v, (case, k)
