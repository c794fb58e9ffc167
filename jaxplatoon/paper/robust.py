"""The reproduction's "Robust to the car ahead": the safe controllers trained with the
robust CAV barrier (:mod:`jaxplatoon.barriers`) beside the paper's barrier, on the same
seeds and budget, and the barrier the numbers choose.

:data:`VARIANTS` lists the barriers: the paper's, and the robust one at b_lead = 5 and 8
m/s^2. Every one is trained for safe RL without and with SI (the reproduction's
training config, its default coupling; seeds 0.. of ``train --seed``), the paper's being
the reproduction's own runs. Each is scored per seed: the training scenario's return,
``|u - mu|`` and row activity, the four case studies (who ran into whom), the S1 and S2
safety regions (any collision, and the CAV at fault), the minimum-norm collisions per
disturbed vehicle (:func:`min_norm_by_seed`; for HDV 1, of the CAV's own gap too, whose
L-infinity norm is the braking at which the CAV first runs into it) and the guarantee
(:func:`jaxplatoon.falsify.guarantee` with the seed-0 policy's layer: its trained gains
and estimate, the car ahead within [-b_lead, a_max]). :func:`choose` applies
:data:`CRITERIA`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from jaxplatoon import analysis, collisions, env, falsify
from jaxplatoon.analysis import fmt_ci
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.io import markdown_table
from jaxplatoon.paper import ablation
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.ppo.policy import PolicyParts, trained_policy
from jaxplatoon.ppo.train import components
from jaxplatoon.safety import row_names
from jaxplatoon.scenarios import case_studies

CONTROLLERS = ("safe_rl", "safe_rl_si")
# The reproduction's platoon: the paper's, with its barrier (the library's default barrier is
# the robust one, which this section chose), so that its claims stay the paper method's.
PAPER_PLATOON = PlatoonConfig(barrier="paper")


class Barrier(NamedTuple):
    """One barrier of the comparison."""

    barrier: str  # a name of jaxplatoon.barriers.BARRIERS
    b_lead: float = 5.0  # m/s^2 (the robust barrier's assumption)

    @property
    def name(self) -> str:
        return "paper" if self.barrier == "paper" else f"robust, b_lead {self.b_lead:g}"


VARIANTS = (  # b_lead 6 is in the guarantee's sweep (benchmarks/guarantee.py) only
    Barrier("paper"),
    Barrier("robust", 5.0),
    Barrier("robust", 8.0),
)
SMOKE_VARIANTS = (Barrier("paper"), Barrier("robust", 5.0))

# A robust barrier can be the default when, for safe RL with SI on the same seeds: its
# return is within 10 % of the paper barrier's, it adds no collision in the S1/S2 cases,
# neither safety region is smaller, and its guarantee has no CAV-at-fault collision and no
# infeasible step (issue "Safe whatever the car ahead does").
CRITERIA = {"return_within": 0.10}


class Settings(NamedTuple):
    """What :func:`run` simulates beyond :class:`jaxplatoon.paper.ablation.Budget`."""

    radii: int = 8  # the minimum-norm search (jaxplatoon.falsify.min_norm)
    rounds: int = 2
    budget: int = 128
    guarantee_episodes: int = 32768
    guarantee_batch: int = 8192


def config_of(base: TrainConfig, controller: str, b: Barrier) -> TrainConfig:
    """``base`` for ``controller`` with the barrier ``b``."""
    platoon = base.platoon.replace(barrier=b.barrier, b_lead=b.b_lead)
    return base.replace(controller=controller, platoon=platoon)


def min_norm_by_seed(runner, cfg, steps: int, s: Settings, key=17, targets=None, vehicles=None):
    """Per seed of ``runner`` (leading axis; None with ``cfg`` None: car-following), the
    minimum-norm collisions (:func:`jaxplatoon.falsify.min_norm`, overrides over the
    safety regions' longest window): a list of ``{vehicle: {norm: Collision or None}}``
    with the problem it searched."""
    base = env.make_params(PAPER_PLATOON if cfg is None else cfg.platoon)
    space = falsify.SearchSpace(window_s=falsify.MIN_NORM_WINDOW_S)
    if cfg is None:
        prob = falsify.problem("car_following", base, space=space, steps=steps)
    else:
        prob = falsify.problem(
            lambda parts: trained_policy(parts, cfg), base, cfg.platoon, space, steps,
            args=PolicyParts(runner.agent, runner.si_state),
            members=jax.tree.leaves(runner.agent)[0].shape[0],
        )  # fmt: skip
    found = falsify.min_norm(
        prob, jax.random.key(key), radii=s.radii, rounds=s.rounds, budget=s.budget,
        targets=targets, vehicles=vehicles,
    )  # fmt: skip
    return ([found] if cfg is None else found), prob


def norms(found: list, vehicles, norms=falsify.NORMS) -> dict:
    """JSON-ready norms of :func:`min_norm_by_seed`: ``{vehicle name: {norm: [per seed,
    None where none was found]}}``."""
    return {
        falsify.vehicle_name(v): {
            nm: [None if f[v][nm] is None else round(f[v][nm].norm, 4) for f in found]
            for nm in norms
        }
        for v in vehicles
    }


def _guarantee(runner, cfg: TrainConfig, s: Settings) -> dict:
    """The seed-0 policy's layer (its gains, estimator and estimate) against the bounded-lead
    adversary."""
    seed0 = jax.tree.map(lambda x: x[0], (runner.agent["cbf"], runner.si_state))
    c = components(cfg)

    def layer(base):
        from jaxplatoon.safety import safe_policy

        est = None if cfg.estimator_kind == "oracle" else c.estimator
        return safe_policy(base, seed0[0], estimator=est, si_state=seed0[1],
                           method=cfg.qp_method, slack_weight=cfg.slack_weight)  # fmt: skip

    pc = cfg.platoon
    r = falsify.guarantee(
        env.make_params(pc), jax.random.key(23), layer=layer, platoon=pc,
        space=falsify.bounded_lead_space(pc), episodes=s.guarantee_episodes,
        batch=s.guarantee_batch,
    )  # fmt: skip
    keys = ("episodes", "infeasible", "violations", "started_outside", "collided_cav_at_fault")
    keys += ("infeasible_inside", "collided_cav_at_fault_inside")
    return {k: r[k] for k in (*keys, "collided_cav_rear_ended", "collided_other", "min_h_cav")}


def _summary(res: dict, cfg: TrainConfig, durations) -> dict:
    """JSON-ready per-seed values of one (controller, barrier)."""
    pc = cfg.platoon
    out = ablation._summaries(res, row_names(pc.n, pc.cav), durations)
    out["collided"] = {
        c: [collisions.describe(by, pc.cav) for by in res["collision_by"][:, i]]
        for i, c in enumerate(case_studies())
    }
    for i, r in enumerate(analysis.REGIONS):
        at_fault = collisions.kinds(res["regions_by"][:, i], pc.cav)["cav_at_fault"]
        out["regions"][r]["cav_not_at_fault_cells"] = (~at_fault).sum(axis=(1, 2)).tolist()
        out["regions"][r]["cells"] = int(at_fault[0].size)
    return out


def evaluate_one(
    runner, cfg: TrainConfig, budget: ablation.Budget, s: Settings, guarantee: bool = True
) -> dict:
    """Every figure of one (controller, barrier), per seed (the guarantee where asked)."""
    summ = _summary(ablation.evaluate(runner, cfg, budget), cfg, budget.durations)
    found, prob = min_norm_by_seed(runner, cfg, budget.steps, s)
    summ["min_norm"] = norms(found, prob.lay.vehicles)
    c = cfg.platoon.cav
    found, _ = min_norm_by_seed(runner, cfg, budget.steps, s, 19, targets=(c,), vehicles=(c - 1,))
    summ["min_norm_cav_at_fault"] = norms(found, (c - 1,), ("linf",))[falsify.vehicle_name(c - 1)]
    if guarantee:
        summ["guarantee"] = _guarantee(runner, cfg, s)
    return summ


def run(
    base: TrainConfig, variants, seeds: int, train, budget, s: Settings, report,
    controllers=CONTROLLERS,
) -> dict:  # fmt: skip
    """Train (``train(config, run_name) -> (runner, metrics)``: the reproduction's own,
    which reuses complete runs) and evaluate every controller and barrier; returns
    ``metrics["robust"]``."""
    rows = {}
    for controller in controllers:
        for b in variants:
            cfg = config_of(base, controller, b)
            name = controller if b.barrier == "paper" else f"robust/{controller}_b{b.b_lead:g}"
            report(f"  robust barrier: {controller}, {b.name}, {seeds} seeds")
            runner, metrics = train(cfg, name)
            row = evaluate_one(runner, cfg, budget, s)
            row.update(controller=controller, barrier=b._asdict(), train_wall_s=metrics["wall_s"])
            rows[f"{controller} / {b.name}"] = row
    doc = {"rows": rows, "seeds": seeds, "criteria": CRITERIA, "settings": s._asdict()}
    doc["grid"] = {"magnitudes": list(map(float, budget.magnitudes)),
                   "durations": list(map(float, budget.durations))}  # fmt: skip
    doc["verdicts"] = {
        n: criteria(r, rows) for n, r in rows.items() if r["barrier"]["barrier"] != "paper"
    }
    doc["chosen"] = choose(doc)
    return doc


def _paper_row(row: dict, rows: dict) -> dict:
    return rows[f"{row['controller']} / {Barrier('paper').name}"]


def criteria(row: dict, rows: dict) -> dict:
    """A robust row against the paper barrier's row of its controller (same seeds)."""
    paper = _paper_row(row, rows)
    ret, ret_p = np.mean(row["return"]), np.mean(paper["return"])
    new = [
        c for c, col in row["collides"].items()
        if sum(col) > sum(paper["collides"][c])
    ]  # fmt: skip
    bigger = all(
        np.mean(row["regions"][r]["safe_cells"]) >= np.mean(paper["regions"][r]["safe_cells"])
        for r in analysis.REGIONS
    )
    g = row["guarantee"]  # the claim is for episodes that start in the safe set
    at_fault = g.get("collided_cav_at_fault_inside", g["collided_cav_at_fault"])
    return {
        "return": bool(ret >= ret_p - CRITERIA["return_within"] * abs(ret_p)),
        "no new case collisions": not new,
        "regions no smaller": bool(bigger),
        "guarantee": at_fault == 0 and g.get("infeasible_inside", g["infeasible"]) == 0,
    }


def choose(doc: dict) -> str:
    """The default barrier: the robust row of safe RL with SI that meets every criterion
    with the highest return, else the paper's."""
    ok = [
        (np.mean(doc["rows"][n]["return"]), n)
        for n, v in doc["verdicts"].items()
        if doc["rows"][n]["controller"] == "safe_rl_si" and all(v.values())
    ]
    return max(ok)[1] if ok else f"safe_rl_si / {Barrier('paper').name}"


def _cases(row: dict, n: int) -> str:
    col = row["collides"]
    hits = [f"{sum(col[c])}/{n}" for c in case_studies()]
    at_fault = sum(
        sum(w is not None and "CAV into" in w for w in who) for who in row["collided"].values()
    )
    return f"{', '.join(hits)} ({at_fault})"


def _share(region: dict, key: str) -> str:
    return f"{100 * np.mean(region[key]) / region['cells']:.1f}"


def _guarantee_cell(g: dict) -> str:
    """The guarantee's counts; where some episodes start outside the safe set (the claim
    is for those inside it), the counts of the episodes inside it first, then of all."""
    counts = f"{g['collided_cav_at_fault']} / {g['infeasible']}"
    if not g["started_outside"] or "collided_cav_at_fault_inside" not in g:
        return f"{counts} ({g['episodes']:,}; 0 start outside the safe set)"
    inside = f"{g['collided_cav_at_fault_inside']} / {g['infeasible_inside']}"
    return (f"{inside} inside the safe set ({g['episodes']:,}; {g['started_outside']:,} start "
            f"outside it; all: {counts})")  # fmt: skip


def per_vehicle(r: dict, seeds_found: bool = False) -> str:
    """The mean minimum-norm L-inf collision per disturbed vehicle of a row (m/s^2; and
    in brackets the seeds where one was found), or ``none``."""
    out = []
    for v, by in r["min_norm"].items():
        hit = [x for x in by["linf"] if x is not None]
        found = f" ({len(hit)})" if seeds_found else ""
        out.append(f"{v} {np.mean(hit):.2f}{found}" if hit else f"{v} none")
    return ", ".join(out)


def _row(name: str, r: dict, rows: dict) -> list:
    """One row of :func:`table`."""
    n = len(r["return"])
    paper = np.mean(_paper_row(r, rows)["return"])
    rel = (np.mean(r["return"]) - paper) / abs(paper)
    regions = [
        f"{_share(r['regions'][k], 'safe_cells')} / "
        f"{_share(r['regions'][k], 'cav_not_at_fault_cells')}"
        for k in analysis.REGIONS
    ]
    at_fault = [x for x in r["min_norm_cav_at_fault"]["linf"] if x is not None]
    g, active = r["guarantee"], r["active"]
    return [
        name,
        fmt_ci(r["return"]),
        f"{100 * rel:+.1f} %",
        fmt_ci(r["correction"], 2),
        f"{np.mean(r['gains']['k_cav']):.3g}",
        f"{100 * np.mean(active['cav']):.1f} / {100 * np.mean(active['feasibility']):.1f}",
        _cases(r, n),
        *regions,
        per_vehicle(r),
        f"{np.mean(at_fault):.2f} ({len(at_fault)}/{n})" if at_fault else f"none (0/{n})",
        _guarantee_cell(g),
        "-" if r["train_wall_s"] is None else f"{r['train_wall_s']:.0f}",
    ]


COLUMNS = (
    "controller / barrier",
    "return",
    "vs paper barrier",
    "mean \\|u - mu\\|",
    "trained k_cav (1/s)",
    "active % (CAV / feas.)",
    "cases collide: S1 HDV 1, head, S2 HDV 3, HDV 4 (CAV at fault)",
    "S1 region % safe / CAV not at fault",
    "S2 region % safe / CAV not at fault",
    "min-norm L-inf collision per disturbed vehicle (m/s^2)",
    "HDV 1 braking that runs the CAV into it (seeds)",
    "guarantee: CAV at fault / infeasible steps (episodes)",
    "train s",
)


def table(doc: dict) -> str:
    """The comparison as markdown, one row per controller and barrier."""
    rows = [_row(name, r, doc["rows"]) for name, r in doc["rows"].items()]
    return markdown_table(list(COLUMNS), rows)
