"""The paper's claims as data: each a :class:`Claim` row of :data:`CLAIMS`.

A claim holds the paper's text and value, the function that measures ours from
``metrics.json`` (a reproduction's output), how the table shows it, the rule that decides
whether it holds, and a note. Every number in ``ours`` and in a note is computed from the
metrics (the run and its config); the paper's own values are the only numbers written here.
:func:`table` turns the metrics into the report's rows.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from jaxplatoon.analysis import fmt_ci
from jaxplatoon.controllers import CONTROLLERS, PAPER_CONTROLLERS

TRAINED = tuple(n for n in PAPER_CONTROLLERS if CONTROLLERS[n].trained)
# what metrics.json must hold for the table
REQUIRED = ("machine", "stages", "config", "curves", "si", "cases", "regions", "statistics")
# a training curve has converged once within this share of its first-to-final gap
CONVERGED_WITHIN = 0.1


class Claim(NamedTuple):
    """One row of the report: ``measure(metrics)`` is our value, ``show(value)`` its cell,
    ``rule(value)`` one of "yes", "direction only", "no", and ``note(metrics, value)``."""

    text: str
    paper: str
    measure: Callable[[dict], Any]
    show: Callable[[Any], str]
    rule: Callable[[Any], str]
    note: Callable[[dict, Any], str] = lambda metrics, value: ""


def at_least(threshold: float) -> Callable[[np.ndarray], str]:
    """ "yes" when the mean over seeds reaches ``threshold``, "direction only" when it is
    positive, else "no"."""

    def rule(values) -> str:
        m = float(np.mean(values))
        return "yes" if m >= threshold else ("direction only" if m > 0 else "no")

    return rule


def episodes_to_converge(episodes, ret, within: float = CONVERGED_WITHIN) -> float:
    """Episodes until a seed's return first comes within ``within`` of the way from its
    final level (mean of the last fifth of updates) to its first one."""
    ret = np.asarray(ret, np.float64)
    ok = ~np.isnan(ret)
    if not ok.any():
        return float("nan")  # no episode finished within the budget
    e, r = np.asarray(episodes)[ok], ret[ok]
    final = r[-max(1, len(r) // 5) :].mean()
    hit = np.nonzero(r >= final - within * abs(final - r[0]))[0]
    return float(e[hit[0]]) if hit.size else float("nan")


# ---- measures -------------------------------------------------------------------------


def _convergence(metrics) -> dict:
    curves = metrics["curves"]
    for name in TRAINED:
        if name not in curves:
            raise ValueError(f"metrics.json: curves lack {name!r}")
    return {
        n: [episodes_to_converge(curves[n]["episodes"], r) for r in curves[n]["mean_return"]]
        for n in TRAINED
    }


def _si_mse(vehicle: int):
    def measure(metrics):
        si = metrics["si"]
        j = si["positions"].index(vehicle)
        return [r[j] for r in si["learned"]["mse"]], [r[j] for r in si["rls"]["mse"]]

    return measure


def _regions(metrics, name, region, key):
    return np.asarray(metrics["regions"][name][region][key], np.float64)


def _s1_growth(metrics):
    ppo = _regions(metrics, "ppo", "S1", "safe_cells")
    lay = _regions(metrics, "safe_rl_si", "S1", "safe_cells")
    return 100.0 * (lay - ppo) / np.maximum(ppo, 1.0)


def _s2_gain(metrics):
    d = _regions(metrics, "safe_rl_si", "S2", "safe_duration_s")
    return (d - _regions(metrics, "ppo", "S2", "safe_duration_s")).mean(axis=1)  # per seed


def _collisions(metrics, name, case) -> tuple[int, int]:
    steps = metrics["cases"][name][case]["collision_step"]
    return sum(s >= 0 for s in steps), len(steps)


def _cases(case: str, expect: dict):
    """Per controller of ``expect`` (name: should it collide): (collided seeds, seeds)."""

    def measure(metrics):
        return {name: _collisions(metrics, name, case) for name in expect}

    return measure


def _case_rule(expect: dict):
    def rule(counts) -> str:
        ok = all((k == n) if expect[name] else (k == 0) for name, (k, n) in counts.items())
        return "yes" if ok else "no"

    return rule


def _case_note(case: str, expect: dict):
    """Why a controller expected safe collided: its colliding seeds' mean u_rl and CAV top
    speed over the first 8 s, the feasibility bound's speed cap and the share of a
    follower CBF violation the QP corrects through u, all from the run's config."""

    def note(metrics, counts) -> str:
        wrong = [n for n, (k, _) in counts.items() if not expect[n] and k > 0]
        if not wrong:
            return ""
        c = metrics["cases"][wrong[-1]][case]
        hit = [i for i, step in enumerate(c["collision_step"]) if step >= 0]
        train = metrics["config"]["train"]
        pc, b = train["platoon"], train.get("slack_weight", 1.0)
        tau = pc["tau"]
        cap = pc["v_star"] + tau * abs(pc["a_min"])
        u_rl = ", ".join(f"{x:.2f}" for x in np.asarray(c["u_rl_mean_8s"])[hit])
        v_top = ", ".join(f"{x:.2f}" for x in np.asarray(c["v_cav_max_8s"])[hit])
        return (
            f"{wrong[-1]}, colliding seeds {hit}: mean u_rl over the first 8 s {u_rl} m/s^2, "
            f"CAV top speed {v_top} m/s (the feasibility bound caps it near v_(c-1) + tau "
            f"|a_min| = {cap:.1f} m/s); with b_j = {b:g} and tau = {tau:g} s the QP corrects "
            f"only b tau^2 / (1 + b tau^2) = {100 * b * tau**2 / (1 + b * tau**2):.1f} % of a "
            "follower CBF's violation through u and leaves the rest in the slack"
        )

    return note


def _nominal_333_note(metrics, counts) -> str:
    """S2 HDV 4: how the authors' "without SI" definitions fare, then the case note."""
    cases = metrics["cases"]
    parts = []
    for name, what in (
        ("safe_rl_nominal_333", "safe RL without SI uses the nominal model (1, 1, 1); with "
         "the authors' (3, 3, 3) at test time {k}/{n} seeds collide"),
        ("safe_rl_si_nominal_333", "the authors' own \"without SI\" (the SI-trained actor "
         "evaluated with the nominal (3, 3, 3)) collides in {k}/{n} seeds"),
    ):  # fmt: skip
        if "S2_hdv4_surges" in cases.get(name, {}):
            k, n = _collisions(metrics, name, "S2_hdv4_surges")
            parts.append(what.format(k=k, n=n))
    rest = _case_note("S2_hdv4_surges", S2_HDV4)(metrics, counts)
    head = "; ".join(parts) + ". " if parts else ""
    return (head + rest).strip()


def _case_paper(expect: dict) -> str:
    return ", ".join(f"{n} {'collides' if c else 'safe'}" for n, c in expect.items())


def _case_show(counts) -> str:
    return "seeds colliding: " + ", ".join(f"{n} {k}/{m}" for n, (k, m) in counts.items())


def _case_claim(text: str, case: str, expect: dict, note=None) -> Claim:
    return Claim(
        text,
        _case_paper(expect),
        _cases(case, expect),
        _case_show,
        _case_rule(expect),
        note or _case_note(case, expect),
    )


def _input_range(metrics):
    u = metrics["cases"]["safe_rl_si"]["S1_hdv1_brakes"]
    pc = metrics["config"]["train"]["platoon"]
    return min(u["u_min"]), max(u["u_max"]), pc["a_min"], pc["a_max"]


S1_CASE = {"car_following": False, "safe_rl_si": False, "ppo": True}
S2_HDV3 = {"car_following": True, "ppo": True, "safe_rl": False, "safe_rl_si": False}
S2_HDV4 = {"car_following": True, "ppo": True, "safe_rl": True, "safe_rl_si": False}


def _faster(conv) -> str:
    return "yes" if np.nanmean(conv["safe_rl_si"]) < np.nanmean(conv["ppo"]) else "no"


def _si_claim(vehicle: int) -> Claim:
    return Claim(
        f"Learned SI predicts better than RLS (MSE, vehicle {vehicle})",
        "0.0019 vs 0.0024",
        _si_mse(vehicle),
        lambda v: f"{fmt_ci(v[0])} vs {fmt_ci(v[1])}",
        lambda v: "yes" if np.mean(v[0]) < np.mean(v[1]) else "no",
        lambda m, v: (
            "the paper's text names vehicle 4; the authors' Compare_SI.py scores "
            f"their first follower model, vehicle {m['config']['train']['platoon']['cav'] + 1} "
            "here, so both are reported"
        ),
    )


CLAIMS: list[Claim] = [
    Claim(
        "Training with the safety layer converges faster than PPO (Fig. training)",
        "faster",
        _convergence,
        lambda conv: (
            "episodes to converge: "
            + ", ".join(f"{n} {fmt_ci(conv[n])}" for n in reversed(TRAINED))
        ),
        _faster,
        lambda m, v: (
            f"converged = within {100 * CONVERGED_WITHIN:g} % of the first-to-final return gap"
        ),
    ),
    _si_claim(4),
    _si_claim(3),
    Claim(
        "S1 (HDV 1 brakes): the safety layer grows the safe region",
        "almost +60 %",
        _s1_growth,
        lambda g: f"{fmt_ci(g)} % (safe_rl_si vs ppo cells)",
        at_least(50.0),
        lambda m, v: "safe = no collision in the platoon over the episode",
    ),
    Claim(
        "S2 (HDV 3 surges): the safe duration grows on average",
        "+0.8 s",
        _s2_gain,
        lambda g: f"{fmt_ci(g)} s (mean over magnitudes)",
        at_least(0.6),
        lambda m, v: "safe duration = longest window with every shorter one safe",
    ),
    _case_claim(
        "S1 case: car-following and safe RL with SI stay safe, PPO collides",
        "S1_hdv1_brakes",
        S1_CASE,
    ),
    Claim(
        "S1 case: safe RL with SI's input stays within the actuator limits",
        "within [-5, 5] m/s^2",
        _input_range,
        lambda r: f"u in [{r[0]:.3f}, {r[1]:.3f}]",
        lambda r: "yes" if r[0] >= r[2] - 1e-4 and r[1] <= r[3] + 1e-4 else "no",
    ),
    _case_claim(
        "S2 case, HDV 3 surges: car-following and PPO collide, safe RL with and without SI "
        "avoid it",
        "S2_hdv3_surges",
        S2_HDV3,
    ),
    _case_claim(
        "S2 case, HDV 4 surges: car-following, PPO and safe RL without SI collide, safe RL "
        "with SI avoids it",
        "S2_hdv4_surges",
        S2_HDV4,
        _nominal_333_note,
    ),
]


def table(metrics: dict, claims=CLAIMS) -> list[dict]:
    """One row per claim: ``claim``, ``paper``, ``ours``, ``holds``, ``note``. Raises
    ``ValueError`` naming what ``metrics`` lacks."""
    missing = [k for k in REQUIRED if k not in metrics]
    if missing:
        raise ValueError(f"metrics.json lacks {missing}: rerun `make reproduce`")
    rows = []
    for c in claims:
        value = c.measure(metrics)
        rows.append(
            {
                "claim": c.text,
                "paper": c.paper,
                "ours": c.show(value),
                "holds": c.rule(value),
                "note": c.note(metrics, value),
            }
        )
    return rows
