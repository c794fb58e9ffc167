"""Host devices: the CLI and :func:`jaxplatoon.use_host_devices` give JAX one CPU device
per core before it starts, keep a count the user set, and refuse a late or bad count.
Each case runs in a fresh interpreter, since the count is fixed when JAX starts."""

import os
import subprocess
import sys
import textwrap

import pytest

from jaxplatoon import cli
from jaxplatoon.process import cores

SCRIPT = textwrap.dedent(
    """
    import sys
    import jaxplatoon, jaxplatoon.cli, jaxplatoon.paper, jaxplatoon.gym_env  # no computing
    n = None if sys.argv[1] == "default" else int(sys.argv[1])
    print("SET", jaxplatoon.use_host_devices(n))
    import jax
    print("DEVICES", len(jax.devices("cpu")))
    try:
        jaxplatoon.use_host_devices(len(jax.devices()) + 1)
    except RuntimeError as err:
        print("LATE", err)
    """
)


def _run(arg, **extra):
    """The script's ``NAME value`` lines, in a fresh interpreter with no device count in
    its environment but ``extra``."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    r = subprocess.run(
        [sys.executable, "-c", SCRIPT, arg], capture_output=True, text=True, timeout=120,
        env={**env, **extra},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    return dict(line.split(" ", 1) for line in r.stdout.splitlines())


def test_one_device_per_core_by_default_after_importing_every_module():
    out = _run("default")
    assert out["SET"] == str(cores()) and out["DEVICES"] == str(cores())
    assert "already runs with" in out["LATE"] and "before any JAX computation" in out["LATE"]


def test_an_explicit_count_is_used():
    assert _run("3")["DEVICES"] == "3"


def test_a_count_the_user_set_is_kept():
    out = _run("default", JAX_NUM_CPU_DEVICES="3")
    assert out["SET"] == "None" and out["DEVICES"] == "3"
    out = _run("default", XLA_FLAGS="--xla_force_host_platform_device_count=3")
    assert out["SET"] == "None" and out["DEVICES"] == "3"


def test_bad_counts_are_refused():
    with pytest.raises(ValueError, match="host devices must be >= 1, got 0"):
        import jaxplatoon

        jaxplatoon.use_host_devices(0)


def test_cli_refuses_a_bad_or_late_count(capsys):
    assert cli.main(["--host-devices", "0", "evaluate"]) == 2
    assert "--host-devices must be >= 1, got 0" in capsys.readouterr().err
    import jax

    late = len(jax.devices()) + 1  # this process's JAX already runs
    assert cli.main(["--host-devices", str(late), "evaluate", "--controller", "nope"]) == 2
    assert "already runs with" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flags, mesh",
    [
        ([], "model_mesh"),  # safe_rl_si, learned models: split them
        (["--estimator", "rls"], "model_mesh"),
        (["--no-split-si"], None),
        (["--shard"], "platoon_mesh"),
        (["--controller", "ppo"], None),  # no SI models
        (["--controller", "safe_rl"], None),  # the nominal model: nothing learned
        (["--heterogeneous"], None),  # per-platoon models: split, they round differently
    ],
)
def test_train_splits_the_si_models_by_default_where_it_keeps_the_result(flags, mesh):
    args = cli.build_parser().parse_args(["train", "--preset", "paper", *flags])
    got = cli._train_mesh(args, cli._config(args))
    assert (got and got.__name__) == mesh
