"""``make reproduce``: train the paper's controllers over seeds, run every analysis, and
write ``results/`` (figures, ``metrics.json``, ``REPORT.md``).

Stages, each timed:
1. **train**: PPO, safe RL and safe RL with SI, ``seeds`` seeds each as one sweep of
   the seeds (seed i is ``train --seed i`` bit for bit), checkpointed chunk by chunk: a
   killed reproduction resumes, and a complete run under ``results/runs/`` is reused.
2. **analyses** (:mod:`jaxplatoon.analysis`): case studies (S1: HDV 1 / the head brakes;
   S2: HDV 3 / HDV 4 surges), the S1 and S2 safety regions over every seed, training curves,
   SI against RLS over seeds, episode statistics on the training scenario with the
   paper's, heterogeneous and IDM drivers, and the worst case: the minimum-norm override
   of each vehicle that causes a collision (:mod:`jaxplatoon.falsify`), per seed.
3. **report**: :func:`write_report` turns ``metrics.json`` into one row per claim of the
   paper; it refuses to write a partial table.

Between them, the coupling ablation (:mod:`jaxplatoon.paper.ablation`) and the stages
beside the paper's (:data:`EXTRA_STAGES`): "Robust to the car ahead"
(:mod:`jaxplatoon.paper.robust`) and "Against shielding and constrained RL"
(:mod:`jaxplatoon.paper.baselines`) and "In SUMO" (:mod:`jaxplatoon.paper.in_sumo`);
:func:`reproduce_only` runs one of them into an earlier reproduction.

The case studies and safety regions use each controller's seed-0 policy for the figures
and every seed for the numbers (mean and 95 % interval over seeds).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import analysis, env
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.controllers import as_policy
from jaxplatoon.falsify import MIN_NORM_WINDOW_S
from jaxplatoon.io import atomic_write_text, machine
from jaxplatoon.paper import ablation, baselines, figures, in_sumo, platoons, robust
from jaxplatoon.paper.claims import TRAINED
from jaxplatoon.paper.report import STAT_KEYS, write_report
from jaxplatoon.ppo.config import PRESETS, TrainConfig
from jaxplatoon.ppo.policy import PolicyParts, trained_policy
from jaxplatoon.rollout import metrics as episode_metrics
from jaxplatoon.rollout import rollout
from jaxplatoon.scenarios import case_studies

REGIONS = analysis.REGIONS
PLATOON = robust.PAPER_PLATOON
POPULATIONS = {
    "identical OVM": PLATOON,
    "heterogeneous OVM": PLATOON.replace(heterogeneous=True),
    "IDM": PLATOON.replace(model="idm"),
}


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """Budgets of one reproduction; :data:`FULL` is the paper's, :data:`SMOKE` a tiny one
    that exercises every stage (the test suite runs it)."""

    train: TrainConfig = PRESETS["paper"].replace(platoon=PLATOON)
    seeds: int = 5
    magnitudes: tuple = tuple(analysis.REGION_MAGNITUDES)
    durations: tuple = tuple(analysis.REGION_DURATIONS)
    case_steps: int = 400
    region_steps: int = 400
    stats_episodes_per_seed: int = 200  # x seeds >= 1,000 episodes per controller
    si_steps: int = 4000
    si_platoons: int = 32
    ablation: tuple = ablation.VARIANTS  # the coupling ablation's variants (() skips it)
    barriers: tuple = robust.VARIANTS  # "Robust to the car ahead"'s barriers (() skips it)
    robust_settings: robust.Settings = robust.Settings()
    robust_controllers: tuple = robust.CONTROLLERS
    # "Against shielding and constrained RL"'s learners (() skips it)
    baselines: tuple = baselines.LEARNERS
    # "In SUMO" (jaxplatoon.paper.in_sumo; None skips it)
    sumo: in_sumo.Settings | None = in_sumo.Settings()
    # "Several CAVs in longer platoons" (jaxplatoon.paper.platoons; None skips it)
    platoons: platoons.Settings | None = platoons.Settings()
    # the worst case (jaxplatoon.falsify.min_norm): radii per round, rounds, episodes per ball
    falsify_radii: int = 8
    falsify_rounds: int = 2
    falsify_budget: int = 128
    smoke: bool = False


FULL = ReproduceConfig()
SMOKE = ReproduceConfig(
    train=TrainConfig(
        num_envs=4,
        num_steps=100,
        total_timesteps=4 * 100 * 6,  # 600 steps per platoon: every platoon ends an episode
        update_epochs=1,
        num_minibatches=2,
        qp_method="exact",
        updates_per_chunk=3,
        platoon=PLATOON,
    ),
    seeds=2,
    magnitudes=(0.0, 3.0, 6.0),
    durations=(0.0, 2.0, 4.0, 8.0),
    case_steps=120,
    region_steps=120,
    stats_episodes_per_seed=4,
    si_steps=30,
    si_platoons=2,
    ablation=ablation.SMOKE_VARIANTS,
    barriers=robust.SMOKE_VARIANTS,
    robust_controllers=("safe_rl_si",),
    baselines=baselines.SMOKE_LEARNERS,
    sumo=in_sumo.Settings(
        drivers=("idm",),
        controllers=("car_following",),
        cases=("S1_hdv1_brakes",),
        training_episodes=1,
        agreement=("S1_hdv1_brakes",),
        steps=120,
    ),  # fmt: skip
    platoons=platoons.SMOKE,
    robust_settings=robust.Settings(
        radii=2, rounds=1, budget=2, guarantee_episodes=256, guarantee_batch=256
    ),
    falsify_radii=2,
    falsify_rounds=1,
    falsify_budget=2,
    smoke=True,
)


# ---- stage 1: training ----------------------------------------------------------------


def _per_seed_column(rows, key: str, seeds: int) -> np.ndarray:
    """Metric ``key`` of a sweep's rows as a (seeds, updates, ...) array."""
    column = np.asarray([r[key] for r in rows])  # (updates, seeds, ...), or (updates,)
    if column.ndim == 1:  # the update number, one for all members
        return np.broadcast_to(column, (seeds, len(rows)))
    return np.moveaxis(column, 0, 1)


def _train_one(
    config: TrainConfig, seeds: int, run_dir: Path, report, stop_after_updates=None
) -> tuple:
    """Train seeds ``0 .. seeds - 1`` of ``config`` into ``run_dir`` as one sweep whose
    members run one after another (``batching="map"``): seed i is ``train --seed i`` bit
    for bit. Like any run it resumes from its last checkpoint and reuses a complete run;
    a directory holding another configuration is set aside first. Returns ``(runner with
    a leading seed axis, metrics dict of (seeds, updates) arrays and "wall_s")``, or None
    when ``stop_after_updates`` ended it early (as a kill would)."""
    from jaxplatoon.ppo.sweep import Sweep, set_aside_stale, sweep_run

    sweep = Sweep(config, seeds=tuple(range(seeds)), batching="map")
    set_aside_stale(run_dir, sweep, report)
    if (run_dir / "status.json").exists():
        report(f"  {config.controller}: reusing the complete run in {run_dir}")

    def progress(done, row):
        ret = float("nan") if row["mean_return"] is None else row["mean_return"]
        report(
            f"  {config.controller}: update {done}/{row['num_updates']}, "
            f"{row['steps_per_s_run']:,.0f} steps/s over {seeds} seeds, return {ret:.1f}"
        )

    runner, rows, _ = sweep_run(
        sweep, run_dir, progress=progress, report=lambda m: report(f"  {m}"),
        mesh=_member_mesh(seeds),
        stop_after_updates=stop_after_updates,
    )  # fmt: skip
    if len(rows) < config.num_updates:
        return None
    metrics = {k: _per_seed_column(rows, k, seeds) for k in rows[0]}
    metrics["wall_s"] = json.loads((run_dir / "status.json").read_text()).get("wall_s")
    return runner, metrics


# ---- stage 2: analyses ----------------------------------------------------------------


def _per_seed(fn, runner, config: TrainConfig | None):
    """``fn(policy)`` vmapped over the seeds of ``runner`` (or once for car-following,
    with a seed axis of 1), jitted as one call."""
    if config is None:
        policy = as_policy("car_following")
        return jax.tree.map(lambda x: x[None], jax.jit(lambda: fn(policy))())

    def one(agent, si_state):
        return fn(trained_policy(PolicyParts(agent, si_state), config))

    return jax.jit(jax.vmap(one))(runner.agent, runner.si_state)


def _case_studies(policies, rc: ReproduceConfig) -> dict:
    """Every controller in every case of :func:`jaxplatoon.scenarios.case_studies`: one
    vmapped call per controller."""
    base = env.make_params(PLATOON)
    studies = case_studies()
    ps = env.scenario_batch(base, studies.values())
    out = {}
    for name, (runner, cfg) in policies.items():

        def cases(pol):
            return jax.vmap(
                lambda p: analysis.case_study(pol, p, jax.random.key(7), rc.case_steps)
            )(ps)

        res = jax.tree.map(np.asarray, _per_seed(cases, runner, cfg))  # (seeds, case, ...)
        out[name] = {c: jax.tree.map(lambda x, i=i: x[:, i], res) for i, c in enumerate(studies)}
    return out


def _regions(policies, rc: ReproduceConfig) -> dict:
    """The S1 and S2 safety regions of every controller: one vmapped call per controller."""
    base = env.make_params(PLATOON)
    out = {}
    for name, (runner, cfg) in policies.items():

        def regions(pol):
            return analysis.paper_regions(
                pol,
                base,
                jax.random.key(3),
                magnitudes=rc.magnitudes,
                durations=rc.durations,
                steps=rc.region_steps,
            )

        safe = np.asarray(_per_seed(regions, runner, cfg))  # (seeds, region, M, D)
        out[name] = {r: safe[:, i] for i, r in enumerate(REGIONS)}
    return out


def _worst_case(policies, rc: ReproduceConfig, report) -> dict:
    """Per controller, disturbed vehicle and norm, the smallest override found that makes
    the CAV or a follower collide (:func:`jaxplatoon.paper.robust.min_norm_by_seed`), per
    seed: every seed of a controller searched at once (its policy parameters are the
    search's data)."""
    s = _min_norm_settings(rc)
    out = {}
    for name, (runner, cfg) in policies.items():
        t0 = time.perf_counter()
        found, prob = robust.min_norm_by_seed(runner, cfg, rc.region_steps, s)
        out[name] = robust.norms(found, prob.lay.vehicles)
        report(f"  worst case, {name}: {len(found)} seed(s), {time.perf_counter() - t0:.0f} s")
    return out


def _population_params(pc: PlatoonConfig, episodes: int) -> env.EnvParams:
    """One EnvParams per episode (leading axis): a draw of drivers each with
    ``heterogeneous``, the same drivers repeated otherwise."""
    if pc.heterogeneous:
        return jax.vmap(lambda k: env.make_params(pc, key=k))(
            jax.random.split(jax.random.key(11), episodes)
        )
    return jax.tree.map(
        lambda x: jnp.broadcast_to(x, (episodes, *jnp.shape(x))), env.make_params(pc)
    )


def _statistics(policies, rc: ReproduceConfig) -> dict:
    """Per controller and driver population, each statistic per seed (mean over that
    seed's episodes of the training scenario).

    Populations with the same car-following model differ only in data, so they share one
    vmapped call (one compilation) per controller; the OVM populations are one call, IDM
    another."""
    B = rc.stats_episodes_per_seed
    groups: dict[str, list[str]] = {}
    for pop, pc in POPULATIONS.items():
        groups.setdefault(pc.model, []).append(pop)
    out = {}
    for pops in groups.values():
        params = jax.tree.map(
            lambda *xs: jnp.stack(xs), *(_population_params(POPULATIONS[q], B) for q in pops)
        )  # (population, episode, ...)
        for name, (runner, cfg) in policies.items():

            def stats(pol, params=params):
                def episode(ep_key, p):
                    traj = rollout(pol, ep_key, p, p.episode_steps)
                    m = episode_metrics(traj, p)
                    return {key: jnp.asarray(m.get(key, 0.0), jnp.float32) for key in STAT_KEYS}

                def population(p):
                    keys = jax.random.split(jax.random.key(5), B)
                    return jax.tree.map(jnp.mean, jax.vmap(episode)(keys, p))

                return jax.vmap(population)(params)

            # trained on the paper's drivers: other populations test transfer (the shared
            # SI state keeps adapting only in training, so it is frozen here)
            res = _per_seed(stats, runner, cfg)  # (seed, population)
            for i, pop in enumerate(pops):
                out.setdefault(name, {})[pop] = {
                    k: np.asarray(v)[:, i].tolist() for k, v in res.items()
                }
    # the order of POPULATIONS, whatever the grouping
    return {name: {pop: per[pop] for pop in POPULATIONS} for name, per in out.items()}


def _si_comparison(rc: ReproduceConfig) -> dict:
    """Learned SI against RLS: MSE per follower over seeds, and seed 0's trace."""
    from jaxplatoon import si
    from jaxplatoon.si.evaluate import predictions, train_online

    pc = PLATOON
    params = env.make_params(pc)
    pos = si.positions(pc.n, pc.cav)
    out = {"positions": list(pos)}
    for kind in ("learned", "rls"):
        est = si.make(kind, pc)

        def run(key, est=est):
            k_train, k_eval = jax.random.split(key)
            state, _ = train_online(
                k_train, est, params, num_platoons=rc.si_platoons, steps=rc.si_steps
            )
            f_hat, a_obs = predictions(k_eval, est, state, params, num_platoons=16)
            return jnp.mean((f_hat - a_obs) ** 2, axis=(0, 1)), f_hat[:, 0], a_obs[:, 0]

        mse, f_hat, a_obs = jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(21), rc.seeds))
        out[kind] = {
            "mse": np.asarray(mse).tolist(),  # (seeds, n_pos)
            "trace_pred": np.asarray(f_hat[0]).tolist(),  # (200, n_pos), seed 0, platoon 0
            "trace_true": np.asarray(a_obs[0]).tolist(),
        }
    return out


def _curves(trained: dict, episode_steps: int) -> dict:
    out = {}
    for name, (_, metrics, _) in trained.items():
        ret = np.asarray(metrics["mean_return"], np.float64)  # (seeds, updates)
        has = np.asarray(metrics["episodes"]) > 0
        ret = np.where(has, ret, np.nan)
        episodes = np.asarray(metrics["env_steps"][0], np.float64) / episode_steps
        out[name] = {"episodes": episodes.tolist(), "mean_return": ret.tolist()}
    return out


# ---- metrics, report ------------------------------------------------------------------


def _case_summary(cases: dict) -> dict:
    """Per controller and case: collision step per seed, min h_c, min follower h_j, and the
    executed action's range."""
    out = {}
    for name, per_case in cases.items():
        out[name] = {}
        for case, r in per_case.items():
            out[name][case] = {
                "collision_step": np.asarray(r["collision_step"]).tolist(),
                "min_h_cav": np.min(r["h_cav"], axis=-1).tolist(),
                "min_h_followers": np.min(r["h_followers"], axis=1).tolist(),
                "u_min": np.min(r["u"], axis=-1).tolist(),
                "u_max": np.max(r["u"], axis=-1).tolist(),
                # what the policy asked for and how fast the CAV went in the first 8 s
                "u_rl_mean_8s": np.mean(r["u_rl"][:, :80], axis=-1).tolist(),
                "v_cav_max_8s": np.max(
                    r["v"][:, :81, int(np.asarray(r["cav"]).flat[0])], axis=-1
                ).tolist(),
            }
    return out


def _region_metrics(regions: dict, durations) -> dict:
    out = {}
    for name, per in regions.items():
        out[name] = {}
        for region, safe in per.items():
            rows = [analysis.region_summary(s, durations) for s in safe]
            out[name][region] = {
                "safe_cells": [r["safe_cells"] for r in rows],
                "cells": rows[0]["cells"],
                "safe_percent": [r["safe_percent"] for r in rows],
                "safe_duration_s": [r["safe_duration_s"] for r in rows],  # (seeds, M)
            }
    return out


def _member_mesh(members: int):
    """A member mesh over every device when there are several (members that do not split
    evenly are padded: :func:`jaxplatoon.ppo.loop.member_job`), else None."""
    if jax.device_count() < 2 or members < 2:
        return None
    from jaxplatoon.ppo.sharding import member_mesh

    return member_mesh()


# ---- the pipeline ---------------------------------------------------------------------


def _train_stage(out: Path, rc: ReproduceConfig, report) -> dict:
    """Every trained controller of the paper: ``{name: (runner, metrics, config)}``."""
    report(f"[1/3] training {', '.join(TRAINED)}: {rc.seeds} seeds each")
    trained = {}
    for name in TRAINED:
        cfg = rc.train.replace(controller=name)
        runner, metrics = _train_one(cfg, rc.seeds, out / "runs" / name, report)
        trained[name] = (runner, metrics, cfg)
    return trained


def _budget(rc: ReproduceConfig) -> ablation.Budget:
    """What the ablation and the robust barrier's stage simulate per variant."""
    return ablation.Budget(
        train_platoons=64 if not rc.smoke else 4,
        steps=rc.region_steps,
        magnitudes=ablation.ABLATION_MAGNITUDES if not rc.smoke else rc.magnitudes,
        durations=ablation.ABLATION_DURATIONS if not rc.smoke else rc.durations,
    )


def _ablation_stage(out: Path, rc: ReproduceConfig, report) -> dict:
    """The coupling ablation's document (:func:`jaxplatoon.paper.ablation.run`)."""
    report(f"[ablation] couplings x rewards: {len(rc.ablation)} variants, {rc.seeds} seeds")
    return ablation.run(
        rc.train, rc.ablation, rc.seeds, out / "runs" / "ablation", report, _member_mesh,
        _budget(rc),
    )  # fmt: skip


def _machine() -> str:
    """This machine and JAX, as the report names them."""
    return "{cpu}, {cores} cores, jax {jax} ({backend}), {date}".format(**machine())


def _min_norm_settings(rc: ReproduceConfig) -> robust.Settings:
    """The minimum-norm search's budget of ``rc`` (:func:`jaxplatoon.falsify.min_norm`)."""
    return robust.Settings(
        radii=rc.falsify_radii, rounds=rc.falsify_rounds, budget=rc.falsify_budget
    )


def _stage_trainer(out: Path, rc: ReproduceConfig, report):
    """``train(config, run_name) -> (runner, metrics)`` of a stage: ``rc.seeds`` seeds into
    ``out/runs/<run_name>``, a complete run reused (:func:`_train_one`)."""
    return lambda cfg, name: _train_one(cfg, rc.seeds, out / "runs" / name, report)


def _robust_stage(out: Path, rc: ReproduceConfig, report) -> dict:
    """ "Robust to the car ahead" (:func:`jaxplatoon.paper.robust.run`); the paper barrier's
    rows are the training stage's runs (reused)."""
    report(f"[robust] barriers: {', '.join(b.name for b in rc.barriers)}, {rc.seeds} seeds")

    train = _stage_trainer(out, rc, report)
    doc = robust.run(
        rc.train, rc.barriers, rc.seeds, train, _budget(rc), rc.robust_settings, report,
        rc.robust_controllers,
    )  # fmt: skip
    doc["machine"] = _machine()
    return doc


def _baselines_stage(out: Path, rc: ReproduceConfig, report) -> dict:
    """ "Against shielding and constrained RL" (:func:`jaxplatoon.paper.baselines.run`);
    safe RL's rows are the training stage's runs (reused)."""
    report(f"[baselines] {', '.join(rc.baselines)}, {rc.seeds} seeds")

    s = _min_norm_settings(rc)
    train = _stage_trainer(out, rc, report)
    doc = baselines.run(rc.train, rc.seeds, train, _budget(rc), s, report, rc.baselines)
    doc["machine"] = _machine()
    return doc


def _sumo_stage(out: Path, rc: ReproduceConfig, report) -> dict:
    """ "In SUMO" (:func:`jaxplatoon.paper.in_sumo.run`): the shipped controllers, no
    training."""
    doc = in_sumo.run(rc.sumo, report)
    doc["machine"] = _machine()
    return doc


def _platoons_stage(out: Path, rc: ReproduceConfig, report) -> dict:
    """ "Several CAVs in longer platoons" (:func:`jaxplatoon.paper.platoons.run`)."""
    train = _stage_trainer(out, rc, report)
    doc = platoons.run(rc.train, rc.seeds, train, rc.platoons, report, _min_norm_settings(rc))
    doc["machine"] = _machine()
    return doc


# The stages beside the paper's (skipped where their ReproduceConfig field is empty): per
# name, the field, the stage and its figure. `reproduce --only NAME` runs one of them into
# an earlier reproduction.
EXTRA_STAGES = {
    "robust": ("barriers", _robust_stage, figures.robust_figure),
    "baselines": ("baselines", _baselines_stage, figures.baselines_figure),
    "sumo": ("sumo", _sumo_stage, in_sumo.figure),
    "platoons": ("platoons", _platoons_stage, platoons.figure),
}


def _extra_stages(out: Path, rc: ReproduceConfig, report, names=tuple(EXTRA_STAGES)) -> tuple:
    """Run the extra stages ``names`` that ``rc`` asks for: ``(documents, seconds, figure
    file names)``, the figures drawn into ``out/figures``."""
    docs, seconds, drawn = {}, {}, []
    (out / "figures").mkdir(parents=True, exist_ok=True)
    for name in names:
        field, stage, figure = EXTRA_STAGES[name]
        if not getattr(rc, field):
            continue
        t = time.perf_counter()
        docs[name] = stage(out, rc, report)
        figure(docs[name], out / "figures" / f"{name}.png")
        seconds[name], drawn = time.perf_counter() - t, [*drawn, f"{name}.png"]
    return docs, seconds, drawn


def reproduce_only(stage: str, out="results", rc: ReproduceConfig = FULL, report=print) -> dict:
    """One of :data:`EXTRA_STAGES` on its own: added to ``out/metrics.json`` (of an earlier
    reproduction, which must exist) and its report rewritten; the runs it shares with the
    reproduction are reused from ``out/runs`` where complete, else trained."""
    out = Path(out)
    path = out / "metrics.json"
    if not path.is_file():
        raise ValueError(f"{path}: no reproduction to add to; run `make reproduce` first")
    metrics = json.loads(path.read_text())
    docs, seconds, drawn = _extra_stages(out, rc, report, (stage,))
    metrics.update(docs)
    metrics["stages"].update(seconds)
    metrics["figures"] += [
        f"figures/{n}" for n in drawn if f"figures/{n}" not in metrics["figures"]
    ]
    atomic_write_text(path, json.dumps(metrics, indent=1))
    write_report(metrics, out)
    report(f"wrote {out / 'REPORT.md'} (the {stage} stage: {seconds.get(stage, 0):.0f} s)")
    return metrics


def _analyses_stage(trained: dict, rc: ReproduceConfig, report) -> dict:
    """Case studies, safety regions, statistics, SI against RLS and the training curves."""
    report("[2/3] analyses: case studies, safety regions, statistics, SI against RLS")
    policies = {"car_following": (None, None)}
    policies.update({n: (r, c) for n, (r, _, c) in trained.items()})
    cases = _case_studies(policies, rc)
    nominal_333 = {"estimator": "nominal", "nominal_alphas": (3.0, 3.0, 3.0)}
    alt = {  # "without SI" the authors' way too: the SI-trained actor, the nominal model
        f"{name}_nominal_333": (trained[name][0], trained[name][2].replace(**nominal_333))
        for name in ("safe_rl", "safe_rl_si")
    }
    cases.update(_case_studies(alt, rc))
    return {
        "cases": cases,
        "regions": _regions(policies, rc),
        "statistics": _statistics(policies, rc),
        "si": _si_comparison(rc),
        "curves": _curves(trained, env.make_params(PLATOON).episode_steps),
        "worst_case": _worst_case(policies, rc, report),
    }


def _metrics(trained: dict, results: dict, rc: ReproduceConfig, figures: list) -> dict:
    """What ``metrics.json`` holds (the report is written from it alone)."""
    return {
        # how long each training run used here took when it was trained (None: unrecorded)
        "train_wall_s": {n: m.get("wall_s") for n, (_, m, _) in trained.items()},
        "machine": _machine(),
        "config": {
            "budget": "smoke (tiny)" if rc.smoke else "paper preset",
            "seeds": rc.seeds,
            "train": dataclasses.asdict(rc.train),
            "stats_episodes": rc.stats_episodes_per_seed * rc.seeds,
            "magnitudes": list(rc.magnitudes),
            "durations": list(rc.durations),
        },
        "curves": results["curves"],
        "si": results["si"],
        "cases": _case_summary(results["cases"]),
        "regions": _region_metrics(results["regions"], rc.durations),
        "statistics": results["statistics"],
        "worst_case": {
            "window_s": MIN_NORM_WINDOW_S,
            "radii": rc.falsify_radii,
            "rounds": rc.falsify_rounds,
            "budget_per_ball": rc.falsify_budget,
            "by_controller": results["worst_case"],
        },
        "figures": [f"figures/{n}" for n in figures],
    }


def reproduce(out="results", rc: ReproduceConfig = FULL, report=print) -> dict:
    """Run every stage into ``out``; returns the metrics written to ``metrics.json``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages, t = {}, time.perf_counter()
    trained = _train_stage(out, rc, report)
    stages["train"] = time.perf_counter() - t
    ablation_doc = None
    if rc.ablation:
        t = time.perf_counter()
        ablation_doc = _ablation_stage(out, rc, report)
        stages["ablation"] = time.perf_counter() - t
    extra, seconds, extra_figures = _extra_stages(out, rc, report)
    stages.update(seconds)
    t = time.perf_counter()
    results = _analyses_stage(trained, rc, report)
    stages["analyses"] = time.perf_counter() - t
    t = time.perf_counter()
    report("[3/3] figures and report")
    fig_dir = out / "figures"
    names = figures.reproduction_figures(
        fig_dir, curves=results["curves"], si=results["si"], cases=results["cases"],
        regions=results["regions"], rc=rc,
    )  # fmt: skip
    if ablation_doc is not None:
        figures.ablation_figure(ablation_doc, fig_dir / "ablation.png")
        names.append("ablation.png")
    metrics = _metrics(trained, results, rc, [*names, *extra_figures])
    if ablation_doc is not None:
        metrics["ablation"] = ablation_doc
    metrics.update(extra)
    stages["figures"] = time.perf_counter() - t
    metrics["stages"] = stages
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1))
    write_report(metrics, out)
    stages["total"] = sum(stages.values())
    report(f"wrote {out / 'REPORT.md'} ({stages['total']:.0f} s in all)")
    return metrics
