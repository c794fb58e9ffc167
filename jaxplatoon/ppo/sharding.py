"""Spreading the platoon batch of a training run over devices with ``jax.sharding``.

A one-axis :class:`jax.sharding.Mesh` (``"platoons"``) over the devices; the runner's
per-platoon arrays (platoon states, observations, returns, and the per-platoon drivers
and SI models where the config has them) are split along their platoon axis with a
:class:`jax.sharding.NamedSharding`, everything else (networks, optimiser, shared SI
models, keys) is replicated. The trainer itself is unchanged: the same jitted
``update`` / :func:`jaxplatoon.ppo.make_chunk` runs on sharded inputs, and XLA's
partitioner places the work and the cross-device reductions (the minibatches mix
platoons). On one device the mesh is trivial and nothing moves.

Example, 2 CPU devices (``XLA_FLAGS=--xla_force_host_platform_device_count=2``)::

    init, update = make_trainer(config)
    runner = shard_runner(jax.jit(init)(key), config, platoon_mesh())
    runner, metrics = jax.jit(make_chunk(update, 8))(runner, 8)

One run can split its online-identification models instead (:func:`model_mesh`): the
identified vehicles' models are independent within a step, so each device trains its own
(:func:`model_sharding`); the rest of the program runs on every device alike, and only the
models' predictions travel. The result is the one-device run's, bit for bit.

A sweep (:mod:`jaxplatoon.ppo.sweep`) splits its members instead, over a
:func:`member_mesh`: the leading member axis of every runner leaf goes on the devices
(:func:`jaxplatoon.ppo.loop.member_job`, which pads an uneven split).

Several processes: after ``jax.distributed.initialize`` (``python -m jaxplatoon
--coordinator ...``) the mesh spans every process's devices. Each process computes the same
runner from the seed and :func:`place` gives its own devices their shards; :func:`fetch`
gathers a result on every process.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.train import RunnerState

AXIS = "platoons"
MEMBERS = "members"
MODELS = "models"


def platoon_mesh(devices=None) -> Mesh:
    """A one-axis mesh named ``"platoons"`` over ``devices`` (default: all devices)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (AXIS,))


def runner_shardings(config: TrainConfig, mesh: Mesh, runner: RunnerState) -> RunnerState:
    """A :class:`RunnerState` of shardings: per-platoon fields split on their platoon
    axis over the mesh, the rest replicated."""
    n_dev = mesh.devices.size
    if config.num_envs % n_dev:
        raise ValueError(
            f"num_envs = {config.num_envs} platoons do not split evenly over {n_dev} devices"
        )
    split = NamedSharding(mesh, PartitionSpec(AXIS))
    whole = NamedSharding(mesh, PartitionSpec())

    def on(tree, sharded: bool):
        return jax.tree.map(lambda _: split if sharded else whole, tree)

    per_platoon_si = config.platoon.heterogeneous  # one SI model per platoon (components)
    return RunnerState(
        agent=on(runner.agent, False),
        opt_state=on(runner.opt_state, False),
        env_params=on(runner.env_params, config.platoon.heterogeneous),
        env_state=on(runner.env_state, True),
        obs=on(runner.obs, True),
        si_state=on(runner.si_state, per_platoon_si),
        key=whole,
        ep_return=split,
        update=whole,
        hyper=on(runner.hyper, False),
    )


def _per_leaf(tree, shardings):
    """``shardings`` as a tree matching ``tree``: given so, or one sharding for every leaf."""
    if isinstance(shardings, type(tree)):
        return shardings
    return jax.tree.map(lambda _: shardings, tree)


def abstract_on(tree, shardings):
    """``tree``'s leaves as ``jax.ShapeDtypeStruct`` with the given shardings (a tree of
    them, or one for every leaf): what a program is lowered with before the data exist."""
    return jax.tree.map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
        tree,
        _per_leaf(tree, shardings),
    )


def place(tree, shardings):
    """Global arrays of ``tree``'s values with ``shardings`` (a tree of them, or one for
    every leaf). Every process holds the whole value (the same seed gives the same runner on
    every host), and each gives the shards its own devices hold
    (``jax.make_array_from_callback``): one path for one device, several, and several
    hosts. PRNG keys travel as their key data."""

    def one(x, sharding):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(one(jax.random.key_data(x), sharding), impl=impl)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

    return jax.tree.map(one, tree, _per_leaf(tree, shardings))


def uncommitted(tree):
    """``tree``'s values as arrays on the default device that are not committed to it, like
    the outputs of a program given no committed arguments. A committed argument is a
    program's own sharding: a restored checkpoint (committed, as orbax gives it) made the
    first chunk of a resumed one-device run compile the chunk again, the preflight having
    compiled it for uncommitted arguments. PRNG keys travel as their key data."""

    def one(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(one(jax.random.key_data(x)), impl=impl)
        return jax.numpy.asarray(np.asarray(x))

    return jax.tree.map(one, tree)


def fetch(tree):
    """``tree`` as host NumPy values on every process: ``jax.device_get`` where this process
    holds every shard, else gathered from all processes."""
    leaves = jax.tree.leaves(tree)
    if all(getattr(x, "is_fully_addressable", True) for x in leaves):
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            impl = jax.random.key_impl(x)
            return jax.random.wrap_key_data(one(jax.random.key_data(x)), impl=impl)
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree.map(one, tree)


def shard_runner(runner: RunnerState, config: TrainConfig, mesh: Mesh) -> RunnerState:
    """``runner`` placed on the mesh by :func:`runner_shardings`."""
    return place(runner, runner_shardings(config, mesh, runner))


def member_mesh(devices=None) -> Mesh:
    """A one-axis mesh named ``"members"`` over ``devices`` (default: all devices)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (MEMBERS,))


def model_mesh(devices=None) -> Mesh:
    """A one-axis mesh named ``"models"`` over ``devices`` (default: all devices): one
    run's SI models split over them (:func:`model_sharding`)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (MODELS,))


def splits_models(config: TrainConfig) -> bool:
    """Whether ``train`` splits ``config``'s SI models by default: a learned or RLS
    estimator with one model per position for all platoons. (Per-platoon models, with
    heterogeneous drivers, split too, but the split program then rounds the PPO losses
    differently in the last bits.)"""
    return config.estimator_kind in ("learned", "rls") and not config.platoon.heterogeneous


def model_sharding(config: TrainConfig, mesh: Mesh) -> NamedSharding:
    """The sharding of the estimator's state on a :func:`model_mesh`: the positions' axis
    (the leading one, after the platoons' with heterogeneous drivers) over the devices,
    padded by XLA where the positions do not split evenly (3 over 2 devices)."""
    lead = (None,) if config.platoon.heterogeneous else ()
    return NamedSharding(mesh, PartitionSpec(*lead, mesh.axis_names[0]))
