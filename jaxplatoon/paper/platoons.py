"""Several CAVs in longer platoons: the paper's future work, as a study of the CAV share.

A 10-vehicle platoon with 1, 2, 3 and 5 CAVs (10 % to 50 %, :data:`CAV_SETS`), each CAV
with its own leader, followers, safety layer and identified drivers (:mod:`jaxplatoon.
multi`); per CAV set the paper's safe RL with SI and PPO without a layer, trained on the
reproduction's seeds and budget (one CAV: the paper's trainer on the longer platoon;
several: one shared actor, IPPO), and the all-human platoon (every CAV driving by the
car-following model). Each seed is scored on 64 episodes of the training scenario and on
the case studies where any vehicle brakes ahead of a CAV or surges behind one
(:func:`jaxplatoon.multi.evaluate.case_studies`): the return per CAV, collisions by
responsibility, string stability head to tail and every CAV's barrier minimum.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np

from jaxplatoon.analysis import fmt_ci
from jaxplatoon.controllers import car_following
from jaxplatoon.io import markdown_table
from jaxplatoon.multi import evaluate as multi_eval
from jaxplatoon.ppo.config import TrainConfig
from jaxplatoon.trained import policy_of

CAV_SETS = ((2,), (2, 6), (2, 5, 8), (1, 3, 5, 7, 9))
LEARNERS = ("ppo", "safe_rl_si")


@dataclass(frozen=True)
class Settings:
    """What the study runs: the platoon length, the CAV sets, the learners and how many
    training-scenario episodes score each seed."""

    n: int = 10
    cav_sets: tuple = CAV_SETS
    learners: tuple = LEARNERS
    episodes: int = 64
    min_norm_steps: int = 200  # a minimum-norm search's episodes: the 8-s window, 12 s after


SMOKE = Settings(cav_sets=((2, 5),), learners=("safe_rl_si",), episodes=4, min_norm_steps=120)


def label(cavs: tuple) -> str:
    """``"2,5,8"``: a CAV set as the run folders and the tables name it."""
    return ",".join(str(c) for c in cavs)


def score_seeds(config: TrainConfig | None, runner, platoon, seeds: int, episodes: int):
    """Every seed of ``runner`` (a leading seed axis; None and ``config`` None: the
    all-human platoon) on :func:`jaxplatoon.multi.evaluate.episodes`, one compiled
    program: per-seed arrays of the return per CAV, the collision rates by kind and
    string stability on the training scenario, and the case studies' collisions."""
    keys, params, cases = multi_eval.episodes(platoon, jax.random.key(1234), episodes)

    def one(member):
        policy = car_following if config is None else policy_of(config, member)
        return multi_eval.run_episodes(policy, keys, params)

    if runner is None:  # one program, the same for every seed
        m = jax.tree.map(lambda x: np.broadcast_to(x, (seeds, *x.shape)), jax.jit(one)(None))
    else:
        m = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(runner))
    train = jax.tree.map(lambda x: x[:, :episodes], m)
    rates = {k: train[f"collision_{k}"].mean(axis=1).tolist() for k in multi_eval.KINDS}
    return {
        "return": train["return"].mean(axis=(1, 2)).tolist(),
        "collision": train["collision"].mean(axis=1).tolist(),
        **{f"{k}_rate": v for k, v in rates.items()},
        "string_stability": train["string_stability"].mean(axis=1).tolist(),
        "min_h_cav": train["min_h_cav"].min(axis=(1, 2)).tolist(),
        "cases": {c: m["collision"][:, episodes + i].tolist() for i, c in enumerate(cases)},
        "cases_cav_at_fault": sum(m["collision_cav_at_fault"][:, episodes:].sum(axis=1).tolist()),
    }


def leaders(platoon) -> tuple[int, ...]:
    """The drivers directly ahead of a CAV (the head too), the minimum-norm search's."""
    cavs = platoon.cav_positions
    return tuple(sorted({c - 1 for c in cavs} - set(cavs)))


def min_norms(config: TrainConfig | None, runner, platoon, seeds: int, search, steps: int):
    """Per seed, the smallest L-infinity braking or acceleration profile of any driver
    ahead of a CAV that ends in a collision (:func:`jaxplatoon.falsify.min_norm`, nominal
    drivers, ``search`` its radii, rounds and budget): ``{driver: [norm or None per
    seed]}``, None where none collides within the bounds."""
    from jaxplatoon import env, falsify
    from jaxplatoon.collisions import vehicle_name
    from jaxplatoon.ppo.policy import PolicyParts

    base = env.make_params(platoon)
    space = falsify.SearchSpace(window_s=falsify.MIN_NORM_WINDOW_S)
    if config is None:
        prob = falsify.problem(car_following, base, platoon, space, steps)
    else:
        prob = falsify.problem(
            lambda parts: policy_of(config, parts), base, platoon, space, steps,
            args=PolicyParts(runner.agent, runner.si_state), members=seeds,
        )  # fmt: skip
    vehicles = leaders(platoon)
    found = falsify.min_norm(
        prob, jax.random.key(17), vehicles=vehicles, norms=("linf",), radii=search.radii,
        rounds=search.rounds, budget=search.budget,
    )  # fmt: skip
    found = [found] * seeds if config is None else found
    name = platoon.cavs or platoon.cav
    return {
        vehicle_name(v, name): [None if f[v]["linf"] is None else round(f[v]["linf"].norm, 4)
                                for f in found]
        for v in vehicles
    }  # fmt: skip


def run(base: TrainConfig, seeds: int, train, s: Settings, report, search=None) -> dict:
    """Train (``train(config, run_name) -> (runner, metrics)``, reusing complete runs) and
    score every learner of every CAV set, and the all-human platoon, with the
    minimum-norm collisions where ``search`` (radii, rounds, budget) is given; returns
    ``metrics["platoons"]``."""
    rows = {}
    for cavs in s.cav_sets:
        platoon = base.platoon.replace(n=s.n, cavs=cavs)
        share = f"{len(cavs)} of {s.n}"
        report(f"[platoons] CAVs {label(cavs)} ({share}): all-human, {', '.join(s.learners)}")
        row = {"all_human": score_seeds(None, None, platoon, seeds, s.episodes)}
        runs = {"all_human": (None, None)}
        for learner in s.learners:
            cfg = base.replace(controller=learner, platoon=platoon)
            runner, metrics = train(cfg, f"platoons/{learner}_cavs{label(cavs)}")
            row[learner] = score_seeds(cfg, runner, platoon, seeds, s.episodes)
            row[learner]["wall_s"] = metrics.get("wall_s")
            runs[learner] = (cfg, runner)
        if search is not None:
            report(f"[platoons] CAVs {label(cavs)}: minimum-norm collisions")
            for name, (cfg, runner) in runs.items():
                row[name]["min_norm"] = min_norms(cfg, runner, platoon, seeds, search,
                                                  s.min_norm_steps)  # fmt: skip
        rows[label(cavs)] = {"cavs": list(cavs), "n": s.n, "learners": row}
    return {"rows": rows, "seeds": seeds, "episodes": s.episodes, "reading": reading(rows)}


def reading(rows: dict) -> dict:
    """Per CAV set and controller: collisions over the seeds' training episodes and case
    episodes (and how many case episodes there were), the mean return and string
    stability."""
    out = {}
    for name, r in rows.items():
        out[name] = {
            learner: {
                "collision_rate": float(np.mean(x["collision"])),
                "case_collisions": int(sum(sum(v) for v in x["cases"].values())),
                "case_episodes": int(sum(len(v) for v in x["cases"].values())),
                "return": float(np.mean(x["return"])),
                "string_stability": float(np.mean(x["string_stability"])),
            }
            for learner, x in r["learners"].items()
        }
    return out


def words(doc: dict) -> list[str]:
    """:func:`reading` in sentences, one per CAV set: each trained controller's collisions
    in the training episodes and the cases, and its string stability, beside the
    all-human platoon's."""
    out = []
    for name, r in doc["reading"].items():
        human = r["all_human"]
        parts = [
            f"{learner} collides in {x['collision_rate']:.1%} of the training episodes and "
            f"{x['case_collisions']} of {x['case_episodes']} case episodes, string stability "
            f"{x['string_stability']:.3f}"
            for learner, x in r.items() if learner != "all_human"
        ]  # fmt: skip
        out.append(
            f"- CAVs {name}: " + "; ".join(parts) + f" (all-human: {human['collision_rate']:.1%}"
            f", {human['case_collisions']} of {human['case_episodes']}, "
            f"{human['string_stability']:.3f})."
        )
    return out


def table(doc: dict) -> str:
    """Per CAV set and controller: return per CAV, collision rate (CAV at fault, a CAV
    rear-ended), string stability, the cases' collisions, min h_c; means ± 95 % over seeds."""
    head = ["CAVs (share)", "controller", "return per CAV", "collision rate", "CAV at fault",
            "CAV rear-ended", "string stability", "cases collide", "min h_c",
            "min-norm collision (L-inf)"]  # fmt: skip
    body = []
    for name, r in doc["rows"].items():
        share = f"{name} ({len(r['cavs'])}/{r['n']})"
        for learner, x in r["learners"].items():
            cases = sum(sum(v) for v in x["cases"].values())
            body.append([share, learner, fmt_ci(x["return"]), fmt_ci(x["collision"]),
                         fmt_ci(x["cav_at_fault_rate"]), fmt_ci(x["cav_rear_ended_rate"]),
                         fmt_ci(x["string_stability"]), f"{cases}",
                         f"{min(x['min_h_cav']):.3f}", _min_norm_cell(x)])  # fmt: skip
    return markdown_table(head, body)


def _min_norm_cell(x: dict) -> str:
    """Per seed the smallest colliding braking of any driver ahead of a CAV: mean ± 95 %
    over the seeds where one was found, and how many found none (``-``: not searched)."""
    if "min_norm" not in x:
        return "-"
    per_seed = [min((v for v in vals if v is not None), default=None)
                for vals in zip(*x["min_norm"].values(), strict=True)]  # fmt: skip
    found = [v for v in per_seed if v is not None]
    none = len(per_seed) - len(found)
    text = fmt_ci(found) if found else "none found"
    return text + (f" ({none} seeds none)" if found and none else "")


def section(doc: dict | None) -> list[str]:
    """The report's "Several CAVs in longer platoons" section (empty without it)."""
    if doc is None:
        return []
    ran = f" Run on {doc['machine']}." if "machine" in doc else ""
    return [
        "## Several CAVs in longer platoons",
        "",
        f"A {next(iter(doc['rows'].values()))['n']}-vehicle platoon with the CAVs at the "
        "positions named (0 is the head), each CAV with its own leader, its followers up to "
        "the next CAV, its own safety layer and its identified drivers (`jaxplatoon.multi`); "
        "several CAVs share one actor (IPPO, each CAV's reward over its own sub-platoon). "
        f"{doc['seeds']} seeds, the reproduction's budget; each seed scored on "
        f"{doc['episodes']} episodes of the training scenario and one episode per case "
        "(the head brakes, the HDV ahead of each CAV brakes, each CAV's first follower "
        f"surges). All-human: every CAV drives by the car-following model.{ran}",
        "",
        table(doc),
        "",
        "String stability is the tail's speed-deviation energy over the largest of the "
        "vehicles ahead of the first CAV (below 1: a disturbance shrinks down the platoon); "
        "the return per CAV is over each CAV's own sub-platoon, so it compares controllers "
        "within a CAV set, not across sets. The minimum-norm collision is per seed the "
        "smallest L-infinity override profile (8 s) of any driver directly ahead of a CAV "
        "that closes any gap from the first CAV back (`falsify.min_norm`, the "
        "reproduction's search budget; mean over the seeds where one was found): with "
        "several CAVs such a driver is also the last follower of the CAV ahead, so a gap "
        "ahead of the CAV it leads may be the one that closes; the column does not say "
        "whose.",
        "",
        *words(doc),
        "",
    ]


def _case_share(x: dict) -> np.ndarray:
    """Per seed: the share of the case episodes with a collision."""
    return np.mean(np.asarray(list(x["cases"].values()), np.float64), axis=0)


def figure(doc: dict, path) -> None:
    """Per controller, against the number of CAVs: the share of case episodes with a
    collision and string stability on the training scenario (mean and 95 % interval over
    seeds). The return per CAV is left out: it is over each CAV's own sub-platoon."""
    from jaxplatoon.analysis import mean_ci
    from jaxplatoon.figures import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    rows = list(doc["rows"].values())
    x = [len(r["cavs"]) for r in rows]
    for name in rows[0]["learners"]:
        series = ([_case_share(r["learners"][name]) for r in rows],
                  [r["learners"][name]["string_stability"] for r in rows])  # fmt: skip
        for ax, values in zip(axes, series, strict=True):
            m, h = zip(*(mean_ci(v) for v in values), strict=True)
            ax.errorbar(x, m, yerr=np.nan_to_num(h), marker="o", capsize=3, label=name)
    axes[0].set_ylabel("case episodes with a collision")
    axes[1].set_ylabel("string stability (training scenario)")
    for ax in axes:
        ax.set_xlabel(f"CAVs in a {rows[0]['n']}-vehicle platoon")
        ax.set_xticks(x)
    axes[0].legend(fontsize=8)
    fig.suptitle("Several CAVs in longer platoons")
    save_figure(fig, path)
    plt.close(fig)
