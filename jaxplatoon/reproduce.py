"""``make reproduce``: train the paper's controllers over seeds, run every analysis, and
write ``results/`` (figures, ``metrics.json``, ``REPORT.md``).

Stages, each timed:
1. **train**: PPO, safe RL and safe RL with SI, ``seeds`` seeds each as one vmapped
   trainer, chunk by chunk with progress; a complete run under ``results/runs/`` with the
   same configuration is reused.
2. **analyses** (:mod:`jaxplatoon.analysis`): case studies (S1: HDV 1 / the head brakes;
   S2: HDV 3 / HDV 4 surges), the S1 and S2 safety regions over every seed, training curves,
   SI against RLS over seeds, and episode statistics on the training scenario with the
   paper's, heterogeneous and IDM drivers.
3. **report**: :func:`write_report` turns ``metrics.json`` into one row per claim of the
   paper; it refuses to write a partial table.

The case studies and safety regions use each controller's seed-0 policy for the figures
and every seed for the numbers (mean and 95 % interval over seeds).
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import ablation, analysis, env
from jaxplatoon.analysis import fmt_ci
from jaxplatoon.config import PlatoonConfig
from jaxplatoon.controllers import as_policy
from jaxplatoon.io import atomic_write_bytes, atomic_write_text, machine, markdown_table
from jaxplatoon.ppo.config import PRESETS, TrainConfig
from jaxplatoon.ppo.train import PolicyParts, make_chunk, make_trainer, trained_policy
from jaxplatoon.rollout import metrics as episode_metrics
from jaxplatoon.rollout import rollout
from jaxplatoon.scenarios import case_studies

TRAINED = ("ppo", "safe_rl", "safe_rl_si")
CONTROLLERS = ("car_following", *TRAINED)
CASES = case_studies()  # an application module: arrays at import are fine here
REGIONS = analysis.REGIONS
POPULATIONS = {
    "identical OVM": PlatoonConfig(),
    "heterogeneous OVM": PlatoonConfig(heterogeneous=True),
    "IDM": PlatoonConfig(model="idm"),
}


@dataclasses.dataclass(frozen=True)
class ReproduceConfig:
    """Budgets of one reproduction; :data:`FULL` is the paper's, :data:`SMOKE` a tiny one
    that exercises every stage (the test suite runs it)."""

    train: TrainConfig = PRESETS["paper"]
    seeds: int = 5
    magnitudes: tuple = tuple(analysis.REGION_MAGNITUDES)
    durations: tuple = tuple(analysis.REGION_DURATIONS)
    case_steps: int = 400
    region_steps: int = 400
    stats_episodes_per_seed: int = 200  # x seeds >= 1,000 episodes per controller
    si_steps: int = 4000
    si_platoons: int = 32
    ablation: tuple = ablation.VARIANTS  # the coupling ablation's variants (() skips it)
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
    smoke=True,
)


# ---- stage 1: training ----------------------------------------------------------------


def _train_one(config: TrainConfig, seeds: int, run_dir: Path, report) -> tuple:
    """Train ``seeds`` seeds of ``config`` vmapped (or reuse a complete run); returns
    ``(runner with a leading seed axis, metrics dict of (seeds, updates) arrays)``."""
    from jaxplatoon.ppo.checkpoint import Checkpoints, read_config, write_config

    init, update = make_trainer(config)
    keys = jax.random.split(jax.random.key(0), seeds)
    like = jax.eval_shape(jax.vmap(init), keys)  # the structure a checkpoint restores into
    status = run_dir / "status.json"
    why = "incomplete"
    if status.exists() and (run_dir / "metrics.npz").exists():
        try:
            old, old_seeds = read_config(run_dir)
        except ValueError as err:
            old, old_seeds, why = None, None, str(err)
        if old == config and old_seeds == seeds:
            _, runner = Checkpoints(run_dir / "checkpoints", read_only=True).restore_newest(
                like, report
            )
            if runner is not None:
                with np.load(run_dir / "metrics.npz") as z:
                    report(f"  {config.controller}: reusing the complete run in {run_dir}")
                    metrics = {k: z[k] for k in z.files}
                metrics["wall_s"] = json.loads(status.read_text()).get("wall_s")
                return runner, metrics
            why = "no checkpoint restores"
        elif old is not None:
            why = "a different configuration"
    if run_dir.exists():  # never reuse or overwrite a stale run: set it aside, keep it
        aside = run_dir.with_name(f"{run_dir.name}.superseded-{time.strftime('%Y%m%dT%H%M%S')}")
        run_dir.rename(aside)
        report(f"  {config.controller}: {run_dir} holds {why}; moved it to {aside}")
    run_dir.mkdir(parents=True)
    write_config(run_dir, config, seeds)  # "seed" records the number of seeds here

    chunk = jax.jit(jax.vmap(make_chunk(update, config.updates_per_chunk), in_axes=(0, None)))
    runner, rows, done, t0 = jax.jit(jax.vmap(init))(keys), [], 0, time.perf_counter()
    while done < config.num_updates:
        n = min(config.updates_per_chunk, config.num_updates - done)
        runner, m = chunk(runner, n)
        rows.append({k: v[:, :n] for k, v in jax.device_get(m).items()})
        done += n
        steps = done * config.batch_size * seeds
        ret = np.asarray(rows[-1]["mean_return"])[np.asarray(rows[-1]["episodes"]) > 0]
        report(
            f"  {config.controller}: update {done}/{config.num_updates}, "
            f"{steps / (time.perf_counter() - t0):,.0f} steps/s over {seeds} seeds, "
            f"return {ret.mean() if ret.size else float('nan'):.1f}"
        )
    metrics = {k: np.concatenate([np.asarray(r[k]) for r in rows], axis=1) for k in rows[0]}
    Checkpoints(run_dir / "checkpoints").save(done, runner)
    buf = io.BytesIO()
    np.savez(buf, **metrics)
    atomic_write_bytes(run_dir / "metrics.npz", buf.getvalue())
    wall = time.perf_counter() - t0
    atomic_write_text(status, json.dumps({"complete": True, "updates": done, "wall_s": wall}))
    metrics["wall_s"] = wall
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
    """Every controller in every case of :data:`CASES`: one vmapped call per controller."""
    base = env.make_params()
    ps = env.scenario_batch(base, CASES.values())
    out = {}
    for name, (runner, cfg) in policies.items():

        def cases(pol):
            return jax.vmap(
                lambda p: analysis.case_study(pol, p, jax.random.key(7), rc.case_steps)
            )(ps)

        res = jax.tree.map(np.asarray, _per_seed(cases, runner, cfg))  # (seeds, case, ...)
        out[name] = {c: jax.tree.map(lambda x, i=i: x[:, i], res) for i, c in enumerate(CASES)}
    return out


def _regions(policies, rc: ReproduceConfig) -> dict:
    """The S1 and S2 safety regions of every controller: one vmapped call per controller."""
    base = env.make_params()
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


STAT_KEYS = (
    "collision",
    "min_h_cav",
    "infeasible",
    "mean_abs_u_safe",
    "string_stability",
    "return",
)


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

    pc = PlatoonConfig()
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


def _episodes_to_converge(episodes, ret) -> float:
    """Episodes until a seed's return first comes within 10 % of the way from its final
    level (mean of the last fifth of updates) to its first one."""
    ret = np.asarray(ret, np.float64)
    ok = ~np.isnan(ret)
    if not ok.any():
        return float("nan")  # no episode finished within the budget
    e, r = np.asarray(episodes)[ok], ret[ok]
    final = r[-max(1, len(r) // 5) :].mean()
    thresh = final - 0.1 * abs(final - r[0])
    hit = np.nonzero(r >= thresh)[0]
    return float(e[hit[0]]) if hit.size else float("nan")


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


REQUIRED = ("machine", "stages", "config", "curves", "si", "cases", "regions", "statistics")


def claims(metrics: dict) -> list[dict]:
    """One row per claim of the paper: the claim, our value, whether it holds, a note."""
    missing = [k for k in REQUIRED if k not in metrics]
    if missing:
        raise ValueError(f"metrics.json lacks {missing}: rerun `make reproduce`")
    rows = []
    curves = metrics["curves"]
    conv = {}
    for name in TRAINED:
        if name not in curves:
            raise ValueError(f"metrics.json: curves lack {name!r}")
        c = curves[name]
        conv[name] = [_episodes_to_converge(c["episodes"], r) for r in c["mean_return"]]
    faster = np.nanmean(conv["safe_rl_si"]) < np.nanmean(conv["ppo"])
    rows.append(
        {
            "claim": "Training with the safety layer converges faster than PPO (Fig. training)",
            "paper": "faster",
            "ours": f"episodes to converge: safe_rl_si {fmt_ci(conv['safe_rl_si'])}, "
            f"safe_rl {fmt_ci(conv['safe_rl'])}, ppo {fmt_ci(conv['ppo'])}",
            "holds": "yes" if faster else "no",
            "note": "converged = within 10 % of the first-to-final return gap",
        }
    )
    si_m = metrics["si"]
    pos = si_m["positions"]
    for veh in (4, 3):
        j = pos.index(veh)
        lm = [r[j] for r in si_m["learned"]["mse"]]
        rm = [r[j] for r in si_m["rls"]["mse"]]
        rows.append(
            {
                "claim": f"Learned SI predicts better than RLS (MSE, vehicle {veh})",
                "paper": "0.0019 vs 0.0024",
                "ours": f"{fmt_ci(lm)} vs {fmt_ci(rm)}",
                "holds": "yes" if np.mean(lm) < np.mean(rm) else "no",
                "note": "the paper's text names vehicle 4; the authors' Compare_SI.py scores "
                "their first follower model, vehicle 3 here, so both are reported",
            }
        )
    reg = metrics["regions"]
    ppo_s1 = np.asarray(reg["ppo"]["S1"]["safe_cells"], np.float64)
    lay_s1 = np.asarray(reg["safe_rl_si"]["S1"]["safe_cells"], np.float64)
    growth = 100.0 * (lay_s1 - ppo_s1) / np.maximum(ppo_s1, 1.0)
    g = growth.mean()
    rows.append(
        {
            "claim": "S1 (HDV 1 brakes): the safety layer grows the safe region",
            "paper": "almost +60 %",
            "ours": f"{fmt_ci(growth)} % (safe_rl_si vs ppo cells)",
            "holds": "yes" if g >= 50 else ("direction only" if g > 0 else "no"),
            "note": "safe = no collision in the platoon over the episode",
        }
    )
    d_lay = np.asarray(reg["safe_rl_si"]["S2"]["safe_duration_s"], np.float64)
    d_ppo = np.asarray(reg["ppo"]["S2"]["safe_duration_s"], np.float64)
    gain = (d_lay - d_ppo).mean(axis=1)  # per seed, mean over magnitudes
    rows.append(
        {
            "claim": "S2 (HDV 3 surges): the safe duration grows on average",
            "paper": "+0.8 s",
            "ours": f"{fmt_ci(gain)} s (mean over magnitudes)",
            "holds": "yes"
            if gain.mean() >= 0.6
            else ("direction only" if gain.mean() > 0 else "no"),
            "note": "safe duration = longest window with every shorter one safe",
        }
    )
    cases = metrics["cases"]
    train_cfg = metrics["config"]["train"]
    b, tau = train_cfg.get("slack_weight", 1.0), train_cfg["platoon"]["tau"]

    def collides(name, case):
        steps = cases[name][case]["collision_step"]
        return sum(s >= 0 for s in steps), len(steps)

    def case_row(case, claim, expect):
        parts, ok, wrong = [], True, []
        for name, should_collide in expect.items():
            k, n = collides(name, case)
            parts.append(f"{name} {k}/{n}")
            right = (k == n) if should_collide else (k == 0)
            ok &= right
            if not right and not should_collide:
                wrong.append(name)
        note = ""
        if wrong:  # the evidence on the colliding seeds of a safe controller
            c = cases[wrong[-1]][case]
            hit = [i for i, step in enumerate(c["collision_step"]) if step >= 0]
            u_rl = np.asarray(c["u_rl_mean_8s"])[hit]
            v_top = np.asarray(c["v_cav_max_8s"])[hit]
            pc = train_cfg["platoon"]
            cap = pc["v_star"] + tau * abs(pc["a_min"])
            note = (
                f"{wrong[-1]}, colliding seeds {hit}: mean u_rl over the first 8 s "
                f"{', '.join(f'{x:.2f}' for x in u_rl)} m/s^2, CAV top speed "
                f"{', '.join(f'{x:.2f}' for x in v_top)} m/s (the feasibility bound caps it "
                f"near v_(c-1) + tau |a_min| = {cap:.1f} m/s); with b_j = {b:g} and tau = "
                f"{tau:g} s the QP corrects only b tau^2 / (1 + b tau^2) = "
                f"{100 * b * tau**2 / (1 + b * tau**2):.1f} % of a follower CBF's violation "
                "through u and leaves the rest in the slack"
            )
        return {
            "claim": claim,
            "paper": ", ".join(f"{n} {'collides' if c else 'safe'}" for n, c in expect.items()),
            "ours": "seeds colliding: " + ", ".join(parts),
            "holds": "yes" if ok else "no",
            "note": note,
        }

    rows.append(
        case_row(
            "S1_hdv1_brakes",
            "S1 case: car-following and safe RL with SI stay safe, PPO collides",
            {"car_following": False, "safe_rl_si": False, "ppo": True},
        )
    )
    u = cases["safe_rl_si"]["S1_hdv1_brakes"]
    in_box = min(u["u_min"]) >= -5.0 - 1e-4 and max(u["u_max"]) <= 5.0 + 1e-4
    rows.append(
        {
            "claim": "S1 case: safe RL with SI's input stays within the actuator limits",
            "paper": "within [-5, 5] m/s^2",
            "ours": f"u in [{min(u['u_min']):.3f}, {max(u['u_max']):.3f}]",
            "holds": "yes" if in_box else "no",
            "note": "",
        }
    )
    rows.append(
        case_row(
            "S2_hdv3_surges",
            "S2 case, HDV 3 surges: car-following and PPO collide, safe RL with and "
            "without SI avoid it",
            {"car_following": True, "ppo": True, "safe_rl": False, "safe_rl_si": False},
        )
    )
    r = case_row(
        "S2_hdv4_surges",
        "S2 case, HDV 4 surges: car-following, PPO and safe RL without SI collide, safe RL "
        "with SI avoids it",
        {"car_following": True, "ppo": True, "safe_rl": True, "safe_rl_si": False},
    )
    alt = cases.get("safe_rl_nominal_333", {}).get("S2_hdv4_surges")
    alt_si = cases.get("safe_rl_si_nominal_333", {}).get("S2_hdv4_surges")
    if alt is not None:
        k = sum(s >= 0 for s in alt["collision_step"])
        note = (
            f"safe RL without SI uses the nominal model (1, 1, 1); with the authors' "
            f"(3, 3, 3) at test time {k}/{len(alt['collision_step'])} seeds collide"
        )
        if alt_si is not None:  # the authors' "without SI": their SI actor, nominal model
            k = sum(s >= 0 for s in alt_si["collision_step"])
            note += (
                '; the authors\' own "without SI" (the SI-trained actor evaluated with the '
                f"nominal (3, 3, 3)) collides in {k}/{len(alt_si['collision_step'])} seeds"
            )
        r["note"] = (note + ". " + r["note"]).strip()
    rows.append(r)
    return rows


def _member_mesh(members: int):
    """A member mesh over every device when there are several and ``members`` splits
    evenly over them, else None (one device)."""
    n = jax.device_count()
    if n < 2 or members % n:
        return None
    from jaxplatoon.ppo.sharding import member_mesh

    return member_mesh()


def ablation_section(metrics: dict) -> list[str]:
    """The report's coupling-ablation section (empty without an ablation)."""
    doc = metrics.get("ablation")
    if doc is None:
        return []
    train = metrics["config"]["train"]
    default = ablation.Variant(
        "safe_rl_si",
        _reward_name(train["platoon"]["reward"]),
        train.get("coupling", "consistent"),
        train.get("correction_weight") if "penalty" in train.get("coupling", "") else None,
    ).name
    chosen = doc["chosen"]
    c = doc["criteria"]
    g = doc["grid"]
    lines = [
        "## Coupling ablation",
        "",
        "How PPO is coupled to the safety layer (`TrainConfig.coupling`) and with which reward "
        f"(`--reward`): every variant trained with the paper preset on {doc['seeds']} seeds "
        "(seeds 0.. of `train --seed`), PPO with the same reward on the same seeds as its "
        "baseline. Return, |u - mu| (the layer's correction of the actor's mean) and row "
        "activity on the training scenario (64 platoons, the deterministic policy); mu_eq the "
        "actor's raw mean at equilibrium; k_j the trained follower gains; case studies as "
        "above; the region gains over the PPO seed of the same reward on a "
        f"{len(g['magnitudes'])} x {len(g['durations'])} grid (0-6 m/s^2 x 0-8 s in steps "
        "of 0.5).",
        "",
        f"The default is chosen by: S2 safe in both cases in >= {c['s2_safe_share']:.0%} of "
        f"seeds, S1 safe, S1 region >= +{c['s1_region_gain_percent']:g} %, S2 duration >= "
        f"+{c['s2_duration_gain_s']:g} s, a return within {c['return_within']:.0%} of PPO's, "
        f"and a mean |u - mu| <= {c['max_correction']:g} m/s^2.",
        "",
        ablation.table(doc),
        "",
        f"The criteria recommend: **{chosen}**. This report's `safe_rl_si` and `safe_rl` "
        f"were trained with: **{default}**"
        + (" (the same)." if chosen == default else " (not the recommended variant)."),
        "",
        *_shortfall(doc),
        "![coupling ablation](figures/ablation.png)",
        "",
    ]
    return lines


def _shortfall(doc: dict) -> list[str]:
    """Which criteria the recommended variant fails, with its measurements."""
    chosen = doc["variants"].get(doc["chosen"]) if doc["chosen"] else None
    if chosen is None:
        return []
    failed = [k for k, ok in chosen["verdict"].items() if not ok]
    if not failed:
        return ["It meets every criterion.", ""]
    c = doc["criteria"]
    col = chosen["collides"]
    both = zip(col["S2_hdv3_surges"], col["S2_hdv4_surges"], strict=True)
    s2_safe = sum(not (a or b) for a, b in both)
    measured = {
        "S2 safe (both cases)": f"S2 safe in both cases in {s2_safe}/{len(chosen['return'])} seeds",
        "S1 safe": "S1 collides in some seed",
        "S1 region": f"S1 region {fmt_ci(chosen['s1_region_gain_percent'])} % against "
        f"+{c['s1_region_gain_percent']:g} %",
        "S2 duration": f"S2 safe duration {fmt_ci(chosen['s2_duration_gain_s'])} s against "
        f"+{c['s2_duration_gain_s']:g} s",
        "return": f"return {100 * ablation.relative_return(chosen):+.0f} % of PPO's against "
        f"-{100 * c['return_within']:g} %",
        "correction": f"mean |u - mu| {fmt_ci(chosen['correction'])} m/s^2 against "
        f"{c['max_correction']:g}",
    }
    others = sum(all(r["verdict"].values()) for r in doc["variants"].values())
    return [
        ("No variant meets every criterion" if not others else "")
        + ("; the" if not others else "The")
        + " recommended one fails: "
        + "; ".join(measured[k] for k in failed)
        + ".",
        "",
    ]


def _reward_name(reward: dict) -> str:
    from jaxplatoon.config import REWARD_PRESETS, config_to_dict

    def plain(d):  # as JSON has it (tuples become lists)
        return json.loads(json.dumps(d))

    for name, preset in REWARD_PRESETS.items():
        if plain(config_to_dict(preset)) == plain({**config_to_dict(preset), **reward}):
            return name
    return "custom"


def _train_wall_sentence(walls) -> str:
    if not walls:
        return ""
    return (
        "Training runs used (their own wall-clock when trained, compilation included): "
        + ", ".join(f"{k} {'unrecorded' if v is None else f'{v:.0f} s'}" for k, v in walls.items())
        + "."
    )


def write_report(metrics: dict, out) -> str:
    """``out/REPORT.md`` from ``metrics``; raises ``ValueError`` naming what is missing
    and writes nothing when the inputs are incomplete."""
    rows = claims(metrics)  # validates first: nothing is written on bad input
    stages = metrics["stages"]
    lines = [
        "# Reproduction report",
        "",
        f"Machine: {metrics['machine']}. Budget: {metrics['config']['budget']}.",
        "",
        "Stage wall-clock: " + ", ".join(f"{k} {v:.0f} s" for k, v in stages.items()) + ".",
        _train_wall_sentence(metrics.get("train_wall_s")),
        "",
        "Values are means over seeds with a 95 % Student-t interval (± half-width).",
        "",
        markdown_table(["claim", "paper", "ours", "holds", "note"], rows),
        "",
        *ablation_section(metrics),
        "## Figures",
        "",
        *[f"- `{name}`" for name in metrics.get("figures", [])],
        "",
        "## Statistics beyond the paper",
        "",
        "Training scenario (head random walk), "
        f"{metrics['config']['stats_episodes']} episodes per controller and population.",
        "",
    ]
    stat_rows = []
    for name, per in metrics["statistics"].items():
        for pop, st in per.items():
            stat_rows.append(
                {"controller": name, "drivers": pop, **{k: fmt_ci(v) for k, v in st.items()}}
            )
    lines += [markdown_table(["controller", "drivers", *STAT_KEYS], stat_rows), ""]
    text = "\n".join(lines)
    atomic_write_text(Path(out) / "REPORT.md", text)
    return text


# ---- the pipeline ---------------------------------------------------------------------


def reproduce(out="results", rc: ReproduceConfig = FULL, report=print) -> dict:
    """Run every stage into ``out``; returns the metrics written to ``metrics.json``."""
    from jaxplatoon import figures

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = {}
    t = time.perf_counter()
    report(f"[1/3] training {', '.join(TRAINED)}: {rc.seeds} seeds each, vmapped")
    trained = {}
    for name in TRAINED:
        cfg = rc.train.replace(controller=name)
        runner, metrics = _train_one(cfg, rc.seeds, out / "runs" / name, report)
        trained[name] = (runner, metrics, cfg)
    stages["train"] = time.perf_counter() - t

    ablation_doc = None
    if rc.ablation:
        t = time.perf_counter()
        report(f"[ablation] couplings x rewards: {len(rc.ablation)} variants, {rc.seeds} seeds")
        budget = ablation.Budget(
            train_platoons=64 if not rc.smoke else 4,
            steps=rc.region_steps,
            magnitudes=ablation.ABLATION_MAGNITUDES if not rc.smoke else rc.magnitudes,
            durations=ablation.ABLATION_DURATIONS if not rc.smoke else rc.durations,
        )
        ablation_doc = ablation.run(
            rc.train, rc.ablation, rc.seeds, out / "runs" / "ablation", report, _member_mesh,
            budget,
        )  # fmt: skip
        stages["ablation"] = time.perf_counter() - t

    t = time.perf_counter()
    report("[2/3] analyses: case studies, safety regions, statistics, SI against RLS")
    policies = {"car_following": (None, None)}
    policies.update({n: (r, c) for n, (r, _, c) in trained.items()})
    cases = _case_studies(policies, rc)
    runner_sr, _, cfg_sr = trained["safe_rl"]
    runner_si, _, cfg_si = trained["safe_rl_si"]
    nominal_333 = {"estimator": "nominal", "nominal_alphas": (3.0, 3.0, 3.0)}
    alt = {  # "without SI" the authors' way too: the SI-trained actor, the nominal model
        "safe_rl_nominal_333": (runner_sr, cfg_sr.replace(**nominal_333)),
        "safe_rl_si_nominal_333": (runner_si, cfg_si.replace(**nominal_333)),
    }
    cases.update(_case_studies(alt, rc))
    regions = _regions(policies, rc)
    stats = _statistics(policies, rc)
    si_cmp = _si_comparison(rc)
    curves = _curves(trained, env.make_params().episode_steps)
    stages["analyses"] = time.perf_counter() - t

    t = time.perf_counter()
    report("[3/3] figures and report")
    fig_dir = out / "figures"
    names = figures.reproduction_figures(
        fig_dir, curves=curves, si=si_cmp, cases=cases, regions=regions, rc=rc
    )
    if ablation_doc is not None:
        figures.ablation_figure(ablation_doc, fig_dir / "ablation.png")
        names.append("ablation.png")
    metrics = {
        # how long each training run used here took when it was trained (None: unrecorded)
        "train_wall_s": {n: m.get("wall_s") for n, (_, m, _) in trained.items()},
        "machine": "{cpu}, {cores} cores, jax {jax} ({backend}), {date}".format(**machine()),
        "config": {
            "budget": "smoke (tiny)" if rc.smoke else "paper preset",
            "seeds": rc.seeds,
            "train": dataclasses.asdict(rc.train),
            "stats_episodes": rc.stats_episodes_per_seed * rc.seeds,
            "magnitudes": list(rc.magnitudes),
            "durations": list(rc.durations),
        },
        "curves": curves,
        "si": si_cmp,
        "cases": _case_summary(cases),
        "regions": _region_metrics(regions, rc.durations),
        "statistics": stats,
        "figures": [f"figures/{n}" for n in names],
    }
    if ablation_doc is not None:
        metrics["ablation"] = ablation_doc
    stages["figures"] = time.perf_counter() - t
    metrics["stages"] = stages
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1))
    write_report(metrics, out)
    stages["total"] = sum(stages.values())
    report(f"wrote {out / 'REPORT.md'} ({stages['total']:.0f} s in all)")
    return metrics
