"""The claims are data: every number in a row is computed from the metrics and their
config, and the rule decides "holds" from the measured value."""

import copy
import json
from pathlib import Path

import numpy as np

from jaxplatoon.paper import claims

METRICS = Path(__file__).resolve().parents[2] / "results" / "metrics.json"


def _metrics():
    return json.loads(METRICS.read_text())


def test_every_claim_yields_a_row_with_a_verdict():
    rows = claims.table(_metrics())
    assert len(rows) == len(claims.CLAIMS)
    assert all(r["holds"] in ("yes", "direction only", "no") for r in rows)


def test_notes_follow_the_config_not_typed_in_constants():
    m = _metrics()
    case = "S2_hdv4_surges"
    assert case in m["cases"]["safe_rl_si"], "the committed metrics hold the S2 cases"
    # make safe_rl_si collide in seed 0 so its note is written, then change tau and v*
    m["cases"]["safe_rl_si"][case]["collision_step"][0] = 100
    before = {r["claim"]: r for r in claims.table(m)}
    m2 = copy.deepcopy(m)
    m2["config"]["train"]["platoon"]["tau"] = 0.5
    m2["config"]["train"]["platoon"]["v_star"] = 20.0
    after = {r["claim"]: r for r in claims.table(m2)}
    text = claims.CLAIMS[-1].text  # the S2 case with HDV 4 surging
    assert "tau = 0.3 s" in before[text]["note"] and "tau = 0.5 s" in after[text]["note"]
    b, tau = 1.0, 0.5
    assert f"{100 * b * tau**2 / (1 + b * tau**2):.1f} %" in after[text]["note"]
    cap = 20.0 + 0.5 * abs(m2["config"]["train"]["platoon"]["a_min"])
    assert f"= {cap:.1f} m/s" in after[text]["note"]


def test_the_rules_decide_from_the_measured_value():
    rule = claims.at_least(0.6)
    assert rule(np.array([0.7, 0.8])) == "yes"
    assert rule(np.array([0.1, 0.2])) == "direction only"
    assert rule(np.array([-0.1, 0.0])) == "no"
    m = _metrics()
    s1 = next(c for c in claims.CLAIMS if c.text.startswith("S1 (HDV 1 brakes)"))
    grown = copy.deepcopy(m)
    grown["regions"]["safe_rl_si"]["S1"]["safe_cells"] = [
        2 * x for x in grown["regions"]["ppo"]["S1"]["safe_cells"]
    ]
    assert s1.rule(s1.measure(grown)) == "yes"  # +100 % against PPO
