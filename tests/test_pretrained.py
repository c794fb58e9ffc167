"""The shipped controllers: they restore against the current code, are what their
metadata says (the paper preset with the default coupling, seed 0), reproduce the
evaluation recorded when they were exported, and a copy that no longer matches the code
fails with the command that regenerates them."""

import json
import shutil

import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import cli, pretrained
from jaxplatoon.ppo import PRESETS


def _assert_same_evaluation(got, want, path=""):
    """Booleans, counts and names (who collided) exactly, numbers to float32 round-off
    across machines."""
    if isinstance(want, dict):
        assert set(got) == set(want), path
        for k in want:
            _assert_same_evaluation(got[k], want[k], f"{path}/{k}")
    elif isinstance(want, bool | int | str) or want is None:
        assert got == want, path
    else:
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4, err_msg=path)


@pytest.mark.parametrize("name", pretrained.NAMES)
def test_a_shipped_controller_restores_and_reproduces_its_recorded_evaluation(name):
    regenerate = f"the shipped {name!r} no longer matches the code: run `{pretrained.REGENERATE}`"
    try:
        ctrl = jp.load_pretrained(name)
    except ValueError as err:
        pytest.fail(f"{regenerate} ({err})")
    want = PRESETS[pretrained.PRESET].replace(controller=name)
    assert ctrl.config == want, f"{regenerate} (the preset or a default changed)"
    assert ctrl.seed == pretrained.SEED
    assert ctrl.meta["trained_by"] == pretrained.train_command(name)
    size = sum(p.stat().st_size for p in (pretrained.HERE / name).iterdir())
    assert size < 300_000, size
    _assert_same_evaluation(pretrained.evaluate(ctrl), ctrl.evaluation)
    # it drives well where the paper says it should: no collision in training
    assert ctrl.evaluation[name]["training scenario"]["collision_rate"] == 0.0


def test_a_copy_that_no_longer_matches_the_code_names_the_regeneration_command(tmp_path):
    src = pretrained.HERE / "ppo"
    cases = {
        "format": lambda d: (d / "meta.json").write_text(json.dumps({"format": 0})),
        "missing leaf": lambda d: _rewrite(d, lambda a: a.pop(next(iter(a)))),
        "shape": lambda d: _rewrite(d, lambda a: a.update({k: a[k][:1] for k in list(a)[:1]})),
        "unknown leaf": lambda d: _rewrite(d, lambda a: a.update(extra=np.zeros(1))),
        "config": lambda d: (d / "config.json").write_text('{"seed": 0, "config": {"n": 1}}'),
        "no file": lambda d: (d / "policy.npz").unlink(),
    }
    for what, damage in cases.items():
        root = tmp_path / what.replace(" ", "_")
        shutil.copytree(src, root / "ppo")
        damage(root / "ppo")
        with pytest.raises(ValueError, match="python -m jaxplatoon.pretrained") as err:
            pretrained.load_pretrained("ppo", root)
        assert "does not restore" in str(err.value), what
    with pytest.raises(ValueError, match="shipped: ppo, safe_rl_si"):
        pretrained.load_pretrained("nope")


def _rewrite(folder, change):
    with np.load(folder / "policy.npz") as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    np.savez(folder / "policy.npz", **arrays)


def test_evaluate_pretrained_prints_its_table(capsys):
    assert cli.main(["evaluate", "--pretrained", "ppo"]) == 0
    out = capsys.readouterr().out
    assert "| ppo |" in out and "| car_following |" in out and "S2 surge behind" in out
    assert cli.main(["evaluate", "--pretrained", "ppo", "--run-dir", "x"]) == 2
    assert "not both" in capsys.readouterr().err


def test_export_ships_only_what_the_recorded_command_trains(tmp_path):
    from jaxplatoon.ppo.checkpoint import write_config

    run = tmp_path / "run"
    write_config(run, PRESETS["fast"].replace(controller="ppo"), 0)
    with pytest.raises(ValueError, match="is not what `python -m jaxplatoon train --preset"):
        pretrained.export(run, "ppo", root=tmp_path)
    write_config(run, PRESETS["paper"].replace(controller="ppo"), 3)  # another seed
    with pytest.raises(ValueError, match="is not what"):
        pretrained.export(run, "ppo", root=tmp_path)
    assert not (tmp_path / "ppo").exists()
