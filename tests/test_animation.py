"""Animations and the rendered frame: the numbers of a frame (positions from the
spacings, the CBF values, where the layer acts), the files written, and the Gymnasium
adapter drawing the same frame."""

import jax
import numpy as np
import pytest
from PIL import Image

from jaxplatoon import animation, cli, env
from jaxplatoon.analysis import case_study
from jaxplatoon.barriers import barrier_values
from jaxplatoon.cbf import cbf_values
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.controllers import as_policy
from jaxplatoon.scenarios import case_studies

PAPER = PlatoonConfig(barrier="paper")  # the paper's barrier: the frame reads its h_c


def _study(policy="car_following", steps=30, scenario="S2_hdv3_surges"):
    params = env.scenario_params(env.make_params(PAPER), case_studies()[scenario])
    return params, jax.device_get(case_study(as_policy(policy), params, jax.random.key(0), steps))


def test_a_scene_places_the_vehicles_by_their_spacings_and_reads_the_cbfs():
    params, st = _study()
    tau, v_star = float(params.tau), float(params.v_star)
    rows = animation.scenes(st, tau, v_star)
    assert len(rows) == 31
    for i in (0, 15, 30):
        sc = rows[i]
        gaps = sc.front[:-1] - animation.VEHICLE_LENGTH - sc.front[1:]
        np.testing.assert_allclose(gaps, st["s"][i][1:], rtol=1e-6, atol=1e-9)
        h_c, h_f = cbf_values(st["s"][i], st["v"][i], 2, tau)
        np.testing.assert_allclose(list(sc.h.values()), [h_c, *h_f], rtol=1e-6)
        np.testing.assert_allclose(sc.h["h_c"], st["h_cav"][i], rtol=1e-5, atol=1e-5)
        assert sc.roles == ("head", "HDV", "CAV", "HDV", "HDV")
        assert sc.names[3] == "HDV 3" and list(sc.h) == ["h_c", "h_3", "h_4"]
        assert sc.t == pytest.approx(0.1 * i)
    # S2 leaves the head at v*: it stands still in the frame moving at v*, the road passes
    assert all(sc.front[0] == pytest.approx(0.0, abs=1e-4) for sc in rows)
    assert rows[30].road == pytest.approx(30 * 0.1 * v_star, rel=1e-5)
    # car-following has no layer: u_rl is u, and the layer never acts
    assert not any(sc.layer_acts for sc in rows)
    moved = rows[5]._replace(u_rl=rows[5].u + 2 * animation.ACTS)
    assert moved.layer_acts and not moved.collided
    assert moved._replace(s=np.array([0.0, 1.0, -0.1, 2.0, 3.0])).collided


def test_animate_writes_one_frame_per_stride_and_marks_where_the_layer_acts(tmp_path):
    params, st = _study(steps=20)
    acted = dict(st, u_rl=st["u"] - np.where(np.arange(20) >= 10, 1.0, 0.0))
    kw = {"tau": float(params.tau), "v_star": float(params.v_star)}
    path = animation.animate({"plain": st, "corrected": acted}, tmp_path / "a.gif", stride=3, **kw)
    with Image.open(path) as im:
        assert im.n_frames == 7  # states 0, 3, ..., 18 of 21
        size = im.size
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB"), np.int16))
    assert len({f.tobytes() for f in frames}) == 7  # every frame differs
    one = animation.animate({"plain": st}, tmp_path / "b.gif", **kw)
    with Image.open(one) as im:
        assert im.size[0] == size[0] and im.size[1] < size[1] and im.n_frames == 21

    # the orange of the layer: the CAV's outline in the second row once it acts (frame 4:
    # state 12), not before (frame 2: state 6); measured on the frames drawn unquantised
    rows = [animation.scenes(s, **kw) for s in (st, acted)]
    f_before, f_after = animation.render_frames(rows, ["plain", "corrected"], [6, 12])
    orange = np.array([255, 127, 14])

    def orange_pixels(f):
        return int(np.sum(np.all(np.abs(f.astype(int) - orange) < 30, axis=-1)))

    assert orange_pixels(f_after) > orange_pixels(f_before) + 50
    with pytest.raises(ValueError, match="gif or a .mp4"):
        animation.animate({"plain": st}, tmp_path / "c.avi", **kw)
    with pytest.raises(ValueError, match="stride"):
        animation.animate({"plain": st}, tmp_path / "c.gif", stride=0, **kw)


def test_the_gymnasium_adapter_renders_the_animation_frame():
    gym_env = pytest.importorskip("jaxplatoon.gym_env")
    e = gym_env.PlatoonEnv(render_mode="rgb_array")
    e.reset(seed=3)
    for _ in range(5):
        e.step(np.array([0.5], np.float32))
    frame = e.render()
    p = e.params
    h_c, h_f = barrier_values(e.state.s, e.state.v, p)  # the default (robust) barrier's
    h = np.concatenate([np.reshape(h_c, 1), np.asarray(h_f)])
    want = animation.frame_image(e.state.s, e.state.v, p.cav, float(p.tau),
                                 t=0.5, u=0.5, h=h)  # fmt: skip
    np.testing.assert_array_equal(frame, want)


def test_the_cli_animates_the_shipped_controllers_in_s2_by_default(tmp_path, capsys):
    out = tmp_path / "s2.gif"
    assert cli.main(["animate", "--steps", "12", "--stride", "4", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "PPO (no safety layer) (shipped), safe RL with SI (shipped)" in said
    assert "S2 surge behind (HDV 3" in said
    with Image.open(out) as im:
        assert im.n_frames == 4
    assert cli.main(["animate", "nope", "--out", str(out)]) == 2
    assert "no run directory, shipped controller" in capsys.readouterr().err
    assert cli.main(["animate", "zero", "--stride", "0"]) == 2


def test_a_platoon_of_several_cavs_is_drawn_with_each_cavs_barrier_and_arrows(tmp_path):
    """Ten vehicles, CAVs 2, 5 and 8 (car-following, HDV 4 braking ahead of CAV 5): every
    CAV named and coloured, each CAV's h_c and its followers' h_j (the multi-CAV
    barrier values), the layer marked on the CAV it moves alone, and the file written."""
    pc = PlatoonConfig(n=10, cavs=(2, 5, 8), barrier="paper")
    params = env.scenario_params(env.make_params(pc), case_studies()["S1_hdv1_brakes"])
    st = jax.device_get(case_study(as_policy("car_following"), params, jax.random.key(0), 20))
    rows = animation.scenes(st, float(params.tau), float(params.v_star))
    sc = rows[10]
    assert sc.roles.count("CAV") == 3 and sc.names[5] == "CAV 5" and sc.names[4] == "HDV 4"
    assert list(sc.h) == ["h_c2", "h_c5", "h_c8", "h_3", "h_4", "h_6", "h_7", "h_9"]
    h_c, h_f = barrier_values(st["s"][10], st["v"][10], params)
    np.testing.assert_allclose(list(sc.h.values()), [*h_c, *h_f], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(sc.h["h_c5"], st["s"][10][5] - params.tau * st["v"][10][5],
                               rtol=1e-5)  # fmt: skip
    moved = sc._replace(u_rl=np.asarray(sc.u) + np.array([0.0, 1.0, 0.0]))
    assert moved.acting.tolist() == [False, True, False] and "CAV 5 -1.00" in animation._said(moved)
    path = animation.animate({"three CAVs": st}, tmp_path / "m.gif", stride=5,
                             tau=float(params.tau), v_star=float(params.v_star))  # fmt: skip
    with Image.open(path) as im:
        assert im.n_frames == 5 and im.size[0] > 720  # a longer road for a longer platoon
