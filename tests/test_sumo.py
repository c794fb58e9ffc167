"""SUMO beside our simulator: our IDM against SUMO's, a trained controller among SUMO's
drivers from the command line, and the bad inputs. Skipped where the ``sumo`` extra is
not installed (``make test`` installs it)."""

import json

import numpy as np
import pytest

from jaxplatoon import cli
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.sumo import SumoError, SumoMissing, world
from jaxplatoon.sumo.check import SCENARIOS, idm_agreement

needs_sumo = pytest.mark.skipif(
    not world.available(), reason="SUMO is not installed: pip install 'jaxplatoon[sumo]'"
)
GAP_TOL, SPEED_TOL = 1e-3, 1e-3  # m, m/s: float32 round-off over 400 steps is ~1e-5


@needs_sumo
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_our_idm_is_sumos_idm(scenario):
    """Every vehicle's gap and speed agree over the whole episode, and both collide at the
    same step where a surge runs HDV 3 or 4 into the vehicle ahead."""
    r = idm_agreement(scenario, "semi_implicit")
    assert r["max_gap_error"] < GAP_TOL, r
    assert r["max_speed_error"] < SPEED_TOL, r
    assert r["steps"]["ours"] == r["steps"]["sumo"]
    assert r["collided"]["ours"] == r["collided"]["sumo"]


@needs_sumo
def test_the_position_update_is_what_differs():
    """With our explicit position update the gaps differ by dt times the change of the
    relative speed: 1 m where HDV 1 brakes by 10 m/s (S1), far above round-off."""
    r = idm_agreement("S1_hdv1_brakes", "explicit")
    assert 0.9 < r["gap_error"][0] < 1.0 + GAP_TOL  # HDV 1's gap to the head: dt * 10 m/s


@needs_sumo
def test_shipped_controller_in_sumo_from_the_cli(tmp_path, capsys):
    out = tmp_path / "s2"
    argv = ["sumo", "--pretrained", "safe_rl_si", "--scenario", "S2", "--drivers", "idm"]
    assert cli.main([*argv, "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"sumo.json", "sumo.md", "sumo.png",
                                               "trajectories.npz"}  # fmt: skip
    data = json.loads((out / "sumo.json").read_text())
    assert (data["controller"], data["drivers"]) == ("safe_rl_si", "idm")
    for w in ("ours", "sumo"):
        m = data[w]
        assert m["steps"] == 400 and not m["collision"]
        assert m["min_h_cav"] > -1e-4  # the layer keeps the CAV's barrier in both worlds
        assert 0.0 < m["layer_acts"] <= 1.0 and np.isfinite(m["si_mse"])
    with np.load(out / "trajectories.npz") as z:
        assert z["sumo_s"].shape == z["ours_s"].shape == (401, 5)
        assert np.all(z["sumo_s"][:, 1:] > 0)
    assert "SUMO (idm drivers)" in capsys.readouterr().out


@needs_sumo
def test_a_platoon_sumo_cannot_place():
    overlapping = np.array([20.0, 20.0, -1.0, 20.0, 20.0])  # the CAV inside HDV 1
    with pytest.raises(SumoError, match="cannot place.*gaps"):
        world.SumoWorld(PlatoonConfig(), "idm", overlapping, np.full(5, 15.0), np.zeros(5, bool))
    with pytest.raises(SumoError, match="longer than"):
        world.SumoWorld(PlatoonConfig(n=100, cav=2), "idm", np.full(100, 20.0), np.full(100, 15.0),
                        np.zeros(100, bool))  # fmt: skip


@needs_sumo
def test_a_sumo_error_mid_run_writes_nothing(tmp_path, monkeypatch, capsys):
    real = world.SumoWorld.step

    def failing(self, v_set):
        if self.t == 10:
            raise SumoError(f"step {self.t}: SUMO failed")
        return real(self, v_set)

    monkeypatch.setattr(world.SumoWorld, "step", failing)
    out = tmp_path / "never"
    assert cli.main(["sumo", "--scenario", "S1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["jaxplatoon: error: step 10: SUMO failed"]
    assert not out.exists()


def test_bad_input_is_one_line_and_exit_2(monkeypatch, capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        cli.main(["sumo", "--drivers", "wiedemann", "--out", str(tmp_path)])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "invalid choice: 'wiedemann'" in err[0]
    monkeypatch.setattr(world.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(SumoMissing, match=r"pip install 'jaxplatoon\[sumo\]'"):
        world.api()
    assert cli.main(["sumo", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "SUMO is not installed" in err[0]
    with pytest.raises(ValueError, match="unknown SUMO drivers"):
        world.SumoWorld(PlatoonConfig(), "wiedemann", np.full(5, 20.0), np.full(5, 15.0),
                        np.zeros(5, bool))  # fmt: skip


@needs_sumo
def test_several_cavs_in_sumo_drive_as_in_our_simulator():
    """Ten vehicles on IDM with CAVs 2, 5 and 8 commanded to cruise (u = 0, SUMO's speed
    checks off), the head's random walk replayed into SUMO: with SUMO's position update
    the two worlds' gaps and speeds agree over the episode, every CAV's barrier too."""
    import jax

    from jaxplatoon.sumo import drive
    from jaxplatoon.sumo.report import compare_worlds

    pc = PlatoonConfig(n=10, cavs=(2, 5, 8), model="idm", position_update="semi_implicit",
                       episode_steps=150)  # fmt: skip
    out = compare_worlds(drive.builtin_agent("zero"), pc, "training", "idm", jax.random.key(0))
    ours, sumo = out["ours"], out["sumo"]
    assert ours["s"].shape == sumo["s"].shape == (151, 10)
    assert np.max(np.abs(ours["s"] - sumo["s"])) < GAP_TOL
    assert np.max(np.abs(ours["v"] - sumo["v"])) < SPEED_TOL
    np.testing.assert_allclose(ours["metrics"]["min_h_cav"], sumo["metrics"]["min_h_cav"],
                               atol=GAP_TOL)  # fmt: skip
    assert len(ours["metrics"]["min_h_cav"]) == 3
