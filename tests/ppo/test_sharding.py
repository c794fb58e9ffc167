"""Sharding the platoon batch over devices: on 2 CPU devices
(``--xla_force_host_platform_device_count=2``, in a subprocess since the device count is
fixed when JAX starts) two training updates give the single-device result to float
tolerance, and the per-platoon state stays split over both devices; a sweep's members
split over the devices give the single-device rows, and members that do not split evenly
are padded, mapped members bitwise equal to their seeds trained alone."""

import os
import subprocess
import sys
import textwrap

import pytest
from conftest import quick_xla_flags

SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    assert len(jax.devices()) == 2, jax.devices()
    import jaxplatoon as jp
    from jaxplatoon.ppo import TrainConfig
    from jaxplatoon.ppo.sharding import platoon_mesh, runner_shardings

    # heterogeneous drivers with one RLS model per platoon: every kind of runner field
    cfg = TrainConfig(num_envs=8, num_steps=32, total_timesteps=8 * 32 * 2, update_epochs=1,
                      num_minibatches=2, qp_method="exact", updates_per_chunk=2,
                      controller="safe_rl_si", estimator="rls",
                      platoon=jp.PlatoonConfig(heterogeneous=True))
    # train_run without and with a mesh: the same rows, runners and checkpoints written
    # from the split state; the per-platoon state stays split over both devices
    import tempfile
    from jaxplatoon.ppo.run import train_run
    quiet = dict(report=lambda s: None)
    r1, rows = train_run(cfg, tempfile.mkdtemp(), **quiet)
    d = tempfile.mkdtemp()
    r2, rows_sharded = train_run(cfg, d, mesh=platoon_mesh(), **quiet)
    for a, b in zip(rows, rows_sharded, strict=True):
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-5, err_msg=k)
    for a, b in zip(jax.tree.leaves((r1.agent, r1.si_state, r1.env_state)),
                    jax.tree.leaves((r2.agent, r2.si_state, r2.env_state)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    for x in (r2.env_state.s, r2.obs, r2.env_params.cf.alpha, jax.tree.leaves(r2.si_state)[0]):
        assert len(x.sharding.device_set) == 2 and not x.sharding.is_fully_replicated, x.sharding
    assert r2.agent["log_std"].sharding.is_fully_replicated
    try:
        odd = cfg.replace(num_envs=3, num_steps=64, num_minibatches=1)
        runner_shardings(odd, platoon_mesh(), r1)
    except ValueError as e:
        assert "do not split evenly" in str(e), e
    else:
        raise AssertionError("3 platoons on 2 devices were accepted")
    from jaxplatoon.ppo.checkpoint import load_run
    _, restored = load_run(d)
    assert int(restored.update) == 2
    # a sweep's members split over the devices: member 0 (the config's own lr) gives the
    # rows of the config trained alone on one device
    from jaxplatoon.ppo.sharding import member_mesh
    from jaxplatoon.ppo.sweep import Sweep, sweep_run
    sweep = Sweep(cfg, (("lr", (cfg.lr, 1e-3)),))
    r2, rows2, _ = sweep_run(sweep, tempfile.mkdtemp(), mesh=member_mesh(), **quiet)
    for a, b in zip(rows, rows2, strict=True):
        for k in a:
            np.testing.assert_allclose(a[k], np.asarray(b[k])[..., 0] if k != "update" else b[k],
                                       rtol=1e-4, atol=1e-5, err_msg=k)
    assert len(r2.agent["log_std"].sharding.device_set) == 2
    # the safety layer's IPM on a batch split over the devices, above one block
    # (arrow.BLOCK_LANES): each device solves its own lanes of every block, no all-gather
    from jax.sharding import NamedSharding, PartitionSpec
    from jaxplatoon import cbf, testing
    from jaxplatoon.qp import arrow
    def u_ipm(t, u):
        return u + arrow.solve(cbf.arrow_form(cbf.feasible_surrogate(t)[0], u))[0][0]
    t, u, _ = testing.random_cbf_instances(jax.random.key(0), 3 * arrow.BLOCK_LANES)
    split = lambda a: jax.device_put(
        a, NamedSharding(platoon_mesh(), PartitionSpec("platoons", *[None] * (a.ndim - 1))))
    f = jax.jit(jax.vmap(u_ipm))
    t_s, u_s = jax.tree.map(split, t), split(u)
    hlo = f.lower(t_s, u_s).compile().as_text()
    assert "while" in hlo and "all-gather" not in hlo
    got = f(t_s, u_s)
    assert len(got.sharding.device_set) == 2 and not got.sharding.is_fully_replicated
    np.testing.assert_allclose(np.asarray(got), np.asarray(f(t, u)), rtol=1e-5, atol=1e-5)
    print("SHARDED OK")
    """
)


BITWISE = textwrap.dedent(
    """
    import tempfile
    import jax, numpy as np
    assert len(jax.devices()) == 2, jax.devices()
    from jaxplatoon.ppo import TrainConfig
    from jaxplatoon.ppo.checkpoint import load_run
    from jaxplatoon.ppo.run import train_run
    from jaxplatoon.ppo.sharding import member_mesh, model_mesh
    from jaxplatoon.ppo.sweep import Sweep, sweep_run
    quiet = dict(report=lambda s: None)
    hom = TrainConfig(num_envs=8, num_steps=32, total_timesteps=8 * 32 * 2, update_epochs=1,
                      num_minibatches=2, qp_method="exact", updates_per_chunk=2,
                      controller="safe_rl_si", estimator="learned")
    # 3 mapped seeds of the paper's platoon on 2 devices: padded to 4, the copy dropped;
    # each member is its own train --seed bit for bit (seed 1 here), and the runner holds
    # the 3 members. (With heterogeneous drivers the split program rounds the PPO losses
    # differently in the last bits.)
    r1, rows = train_run(hom, tempfile.mkdtemp(), seed=1, **quiet)
    r3, rows3, _ = sweep_run(Sweep(hom, seeds=(0, 1, 2), batching="map"), tempfile.mkdtemp(),
                             mesh=member_mesh(), **quiet)
    assert all(len(r["mean_return"]) == 3 for r in rows3)
    for a, b in zip(rows, rows3, strict=True):
        assert all(a[k] == (b[k][1] if k != "update" else b[k]) for k in a), (a, b)
    bits = lambda t: [np.asarray(jax.random.key_data(x) if jax.dtypes.issubdtype(
        x.dtype, jax.dtypes.prng_key) else x) for x in jax.tree.leaves(t)]
    for a, b in zip(bits(r1), bits(jax.tree.map(lambda x: x[1], r3)), strict=True):
        np.testing.assert_array_equal(a, b)
    # one seed with its 3 SI models split over the 2 devices (XLA pads them to 2 each):
    # bitwise the one-device run, and it restores like any run
    d = tempfile.mkdtemp()
    r4, rows4 = train_run(hom, d, seed=1, mesh=model_mesh(), **quiet)
    assert rows4 == rows
    for a, b in zip(bits(r1), bits(r4), strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(jax.tree.leaves(r4.si_state)[0].sharding.device_set) == 2
    _, restored = load_run(d)
    for a, b in zip(bits(r4), bits(restored), strict=True):
        np.testing.assert_array_equal(a, b)
    print("SHARDED OK")
    """
)


@pytest.mark.parametrize("script", ["SCRIPT", "BITWISE"])
def test_two_devices_equal_one_device(script):
    """SCRIPT: the platoons, a vmapped sweep's members and the IPM's lanes split, to float
    tolerance; BITWISE: mapped members (padded) and the SI models split, bit for bit (in
    the optimised build: tests/conftest.py)."""
    flags = quick_xla_flags() if script == "SCRIPT" else os.environ.get("XLA_FLAGS", "")
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}  # the worker's
    env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=2"
    r = subprocess.run(
        [sys.executable, "-c", globals()[script]], capture_output=True, text=True, env=env,
        timeout=500,
    )  # fmt: skip
    assert r.returncode == 0 and "SHARDED OK" in r.stdout, r.stderr[-3000:]


MULTI = textwrap.dedent(
    """
    import sys
    from jaxplatoon.process import distributed as _distributed
    _distributed(sys.argv[1], 2, int(sys.argv[2]))
    import jax
    assert jax.process_count() == 2 and len(jax.devices()) == 2, jax.devices()
    from jaxplatoon.ppo import TrainConfig
    from jaxplatoon.ppo.run import train_run
    from jaxplatoon.ppo.sharding import platoon_mesh
    cfg = TrainConfig(controller="ppo", num_envs=4, num_steps=32, total_timesteps=256,
                      update_epochs=1, num_minibatches=2, updates_per_chunk=1)
    train_run(cfg, sys.argv[3], mesh=platoon_mesh(), report=lambda s: None)
    print("PROCESS OK", jax.process_index())
    """
)


def test_two_processes_train_one_run_equal_to_one_process(tmp_path):
    """Two processes joined by ``jax.distributed.initialize`` (one CPU device each, gloo):
    one mesh over both, one run directory; process 0 writes the metrics, both write their
    checkpoint shards. The rows and the restored checkpoint equal a one-process run."""
    import json
    import socket

    import jax
    import numpy as np

    from jaxplatoon.ppo import TrainConfig
    from jaxplatoon.ppo.checkpoint import load_run
    from jaxplatoon.ppo.run import train_run

    with socket.socket() as s:
        s.bind(("localhost", 0))
        address = f"localhost:{s.getsockname()[1]}"
    run = tmp_path / "two"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", MULTI, address, str(i), str(run)],
            env=dict(os.environ, XLA_FLAGS=quick_xla_flags()),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=400) for p in procs]
    for i, (p, (out, err)) in enumerate(zip(procs, outs, strict=True)):
        assert p.returncode == 0 and f"PROCESS OK {i}" in out, err[-3000:]
    cfg = TrainConfig(
        controller="ppo",
        num_envs=4,
        num_steps=32,
        total_timesteps=256,
        update_epochs=1,
        num_minibatches=2,
        updates_per_chunk=1,
    )
    one, rows = train_run(cfg, tmp_path / "one", report=lambda s: None)
    two = [json.loads(line) for line in (run / "metrics.jsonl").open()]
    assert len(two) == len(rows) == 2
    for a, b in zip(rows, two, strict=True):
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-5, err_msg=k)
    _, restored = load_run(run)
    for x, y in zip(jax.tree.leaves(restored.agent), jax.tree.leaves(one.agent), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)
