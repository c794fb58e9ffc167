"""The coupling ablation's criteria and its choice of a default."""

from jaxplatoon.paper import ablation
from jaxplatoon.scenarios import case_studies


def test_ablation_criteria_and_choice():
    """The choice rule on hand-made rows: safety first, then return, then correction."""

    def row(controller, collides_s2, ret, corr, s1=100.0, s2=1.0):
        n = 5
        col = {c: [False] * n for c in case_studies()}
        col["S2_hdv3_surges"] = [i < collides_s2 for i in range(n)]
        return {
            "variant": {"controller": controller},
            "collides": col,
            "return": [ret] * n,
            "ppo_return": [-100.0] * n,
            "correction": [corr] * n,
            "s1_region_gain_percent": [s1] * n,
            "s2_duration_gain_s": [s2] * n,
        }

    rows = {
        "leans": row("safe_rl_si", 5, -90.0, 3.0),
        "slow": row("safe_rl_si", 0, -130.0, 0.1),
        "good": row("safe_rl_si", 1, -110.0, 0.2),
        "other": row("safe_rl", 0, -100.0, 0.1),
    }
    for r in rows.values():
        r["verdict"] = ablation.criteria(r)
    assert all(rows["good"]["verdict"].values())
    assert not rows["slow"]["verdict"]["return"] and rows["slow"]["verdict"]["S2 safe (both cases)"]
    assert not rows["leans"]["verdict"]["S2 safe (both cases)"]
    assert ablation.choose(rows) == "good"
    # returns of another reward are compared through PPO's return with that reward
    other_reward = row("safe_rl_si", 1, -20.0, 0.2)
    other_reward["ppo_return"] = [-18.0] * 5  # 11 % below its PPO, good 10 % below its
    other_reward["verdict"] = ablation.criteria(other_reward)
    assert all(other_reward["verdict"].values())  # as good as good on every criterion
    assert ablation.choose({**rows, "other_reward": other_reward}) == "good"
