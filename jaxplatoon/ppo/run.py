"""Training runs on disk: progress, metrics, orbax checkpoints, resume, evaluation.

A run directory holds
- ``config.json``: the :class:`TrainConfig` (and the seed);
- ``metrics.jsonl``: one JSON object per PPO update;
- ``checkpoints/<update>/``: orbax checkpoints of the whole :class:`RunnerState`;
- ``training_curve.png``, ``eval.json``, ``eval.md``: written at the end;
- ``status.json``: ``{"complete": true, ...}`` once everything above is in place.

Every file is replaced atomically (temporary file, then rename) and orbax finalises a
checkpoint directory only once it is complete, so an interrupted run never leaves a
half-written file. Resuming restores the newest checkpoint and replays the remaining
updates exactly: the run ends with the parameters and metrics of an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon import env, si
from jaxplatoon.config import (
    HeterogeneityConfig,
    IDMConfig,
    OVMConfig,
    PlatoonConfig,
    RewardConfig,
)
from jaxplatoon.io import atomic_write_text
from jaxplatoon.ppo.train import TrainConfig, components, make_trainer, policy_mean


def config_to_dict(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    p = dict(d.pop("platoon"))
    platoon = PlatoonConfig(
        **{
            **p,
            "ovm": OVMConfig(**p["ovm"]),
            "idm": IDMConfig(**p["idm"]),
            "heterogeneity": HeterogeneityConfig(
                **{k: tuple(v) for k, v in p["heterogeneity"].items()}
            ),
            "reward": RewardConfig(
                **{
                    **p["reward"],
                    "follower_ttc_weights": tuple(p["reward"]["follower_ttc_weights"]),
                }
            ),
        }
    )
    ls = d.pop("learned_si")
    learned = si.LearnedSIConfig(**{**ls, "hidden": tuple(ls["hidden"])})
    return TrainConfig(**d, platoon=platoon, learned_si=learned)


def _to_py(tree) -> dict:
    return {k: (float(v) if np.ndim(v) == 0 else np.asarray(v).tolist()) for k, v in tree.items()}


class _Checkpoints:
    """Step-numbered orbax checkpoints of the runner state."""

    def __init__(self, root: Path):
        import orbax.checkpoint as ocp

        self.root = root
        self.root.mkdir(parents=True, exist_ok=True)
        self._ckpt = ocp.StandardCheckpointer()

    def steps(self) -> list[int]:
        return sorted(int(p.name) for p in self.root.iterdir() if p.is_dir() and p.name.isdigit())

    def save(self, step: int, state) -> None:
        path = (self.root / f"{step:06d}").absolute()
        if path.exists():
            return
        self._ckpt.save(path, state)
        self._ckpt.wait_until_finished()

    def restore(self, step: int, like):
        abstract = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype) if hasattr(x, "shape") else x, like
        )
        return self._ckpt.restore((self.root / f"{step:06d}").absolute(), abstract)


def _key_data(runner):
    return runner._replace(key=jax.random.key_data(runner.key))


def _key_wrap(runner):
    return runner._replace(key=jax.random.wrap_key_data(runner.key))


def train_run(
    config: TrainConfig,
    run_dir,
    *,
    seed: int = 0,
    progress=print,
    stop_after_updates: int | None = None,
    evaluate_at_end: bool = True,
):
    """Train (or resume) into ``run_dir``; returns ``(runner, metrics_rows)``.

    ``stop_after_updates`` ends the process-level loop early (as an interruption would),
    leaving a resumable directory.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = run_dir / "config.json"
    cfg_doc = {"seed": seed, "config": config_to_dict(config)}
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if old != json.loads(json.dumps(cfg_doc)):
            raise ValueError(
                f"{run_dir} holds a run with a different configuration; choose another --run-dir"
            )
    else:
        atomic_write_text(cfg_path, json.dumps(cfg_doc, indent=2))

    init, update = make_trainer(config)
    chunk = config.updates_per_chunk

    def run_chunk(runner, n):
        return jax.lax.scan(lambda r, _: update(r), runner, None, n)

    run_chunk = jax.jit(run_chunk, static_argnums=1)
    ckpts = _Checkpoints(run_dir / "checkpoints")
    runner = jax.jit(init)(jax.random.key(seed))
    metrics_path = run_dir / "metrics.jsonl"
    rows: list[dict] = []
    done_updates = 0
    if ckpts.steps():
        done_updates = ckpts.steps()[-1]
        runner = _key_wrap(ckpts.restore(done_updates, _key_data(runner)))
        if metrics_path.exists():
            rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line]
            rows = [r for r in rows if r["update"] <= done_updates]
        progress(f"resumed {run_dir} at update {done_updates}/{config.num_updates}")

    total = config.num_updates
    t_start, steps_start = time.perf_counter(), done_updates * config.batch_size
    while done_updates < total:
        if stop_after_updates is not None and done_updates >= stop_after_updates:
            return runner, rows
        n = min(chunk, total - done_updates)
        t0 = time.perf_counter()
        runner, m = run_chunk(runner, n)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        new_rows = [_to_py({k: v[i] for k, v in m.items()}) for i in range(n)]
        for r in new_rows:
            r["update"] = int(r["update"])
        rows += new_rows
        done_updates += n
        atomic_write_text(metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
        ckpts.save(done_updates, _key_data(runner))
        last = [r for r in rows[-n:] if r["episodes"] > 0]
        ret = f"{np.mean([r['mean_return'] for r in last]):9.1f}" if last else "        -"
        sps = (done_updates * config.batch_size - steps_start) / (time.perf_counter() - t_start)
        progress(
            f"update {done_updates:4d}/{total}  steps {done_updates * config.batch_size:8d}  "
            f"episodes {int(sum(r['episodes'] for r in rows)):5d}  return {ret}  "
            f"collisions {int(sum(r['collisions'] for r in rows[-n:])):3d}  "
            f"infeasible {int(sum(r['infeasible'] for r in rows[-n:])):3d}  "
            f"{n * config.batch_size / dt:8.0f} steps/s (chunk)  {sps:8.0f} steps/s (run)"
        )
    if evaluate_at_end:
        finish_run(config, runner, rows, run_dir, progress=progress)
    return runner, rows


def load_run(run_dir):
    """``(config, runner)`` from a run directory's config and newest checkpoint."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise ValueError(f"{run_dir} is not a run directory (no config.json)")
    doc = json.loads((run_dir / "config.json").read_text())
    config = config_from_dict(doc["config"])
    ckpts = _Checkpoints(run_dir / "checkpoints")
    if not ckpts.steps():
        raise ValueError(f"{run_dir} has no checkpoint yet")
    init, _ = make_trainer(config)
    like = _key_data(jax.jit(init)(jax.random.key(doc["seed"])))
    return config, _key_wrap(ckpts.restore(ckpts.steps()[-1], like))


def trained_policy(runner, config: TrainConfig):
    """The trained controller for :func:`jaxplatoon.simulate`: the mean action through the
    safety layer (for the safe controllers) with the final identification state."""
    params = jax.lax.stop_gradient(runner.params)
    safe_action, estimator = components(config)
    si_state = runner.si_state
    if estimator.platoon_axis is not None and si_state is not None:
        si_state = jax.tree.map(lambda x: x[0], si_state)  # platoon 0's drivers' models

    def policy(key, obs, state, env_params):
        del key
        f_hat = estimator.predict(si_state, state, env_params)
        mu, mu_s = policy_mean(params, obs, state.s, state.v, f_hat, env_params, safe_action)
        u, info = safe_action(params["cbf"], mu_s, state, f_hat, env_params)
        return u, {"infeasible": info.infeasible, "u_safe": u - mu, "h_cav": info.h_cav}

    return policy


SCENARIOS = {
    "S1 brake ahead (HDV 1, -4 m/s^2, 2.5 s + 2.5 s)": ("brake", 1, 4.0),
    "S1 brake ahead (head, -4 m/s^2, 2.5 s + 2.5 s)": ("brake", 0, 4.0),
    "S2 surge behind (HDV 3, +1 m/s^2, 4 s + 4 s)": ("surge", 3, 1.0),
    "S2 surge behind (HDV 4, +1 m/s^2, 4 s + 4 s)": ("surge", 4, 1.0),
}


def evaluate_controllers(controllers: dict, platoon: PlatoonConfig, key, num_platoons=64):
    """Return metrics of each controller on the training scenario and S1/S2."""
    from jaxplatoon.rollout import simulate
    from jaxplatoon.scenarios import brake_ahead, surge_behind

    base = env.make_params(platoon.replace(heterogeneous=False))
    dists = [
        brake_ahead(vehicle=veh, decel=mag)
        if kind == "brake"
        else surge_behind(vehicle=veh, accel=mag)
        for kind, veh, mag in SCENARIOS.values()
    ]
    sp = env.scenario_params(base, dists[0])
    sp = jax.tree.map(lambda x: jnp.broadcast_to(x, (len(dists), *jnp.shape(x))), sp)
    sp = sp.replace(disturbance=jax.tree.map(lambda *xs: jnp.stack(xs), *dists))
    out = {}
    for name, pol in controllers.items():
        res = {}
        _, m = simulate(pol, base, key, num_platoons=num_platoons)
        res["training scenario"] = {
            "mean_return": float(m["return"].mean()),
            "collision_rate": float(m["collision"].mean()),
            "mean_headway": float(m["mean_headway"].mean()),
            "string_stability": float(m["string_stability"].mean()),
        }
        _, m = simulate(pol, sp, key, num_platoons=len(dists), batched_params=True)
        for i, sname in enumerate(SCENARIOS):
            res[sname] = {
                "collision": bool(m["collision"][i]),
                "min_spacing": [round(float(x), 3) for x in m["min_spacing"][i]],
                "min_h_cav": float(m["min_h_cav"][i]),
                "return": float(m["return"][i]),
                "infeasible": int(m["infeasible"][i]) if "infeasible" in m else 0,
            }
        out[name] = res
    return out


def eval_markdown(ev: dict) -> str:
    lines = [
        "# Evaluation",
        "",
        "## Training scenario (64 platoons, 400 steps, head random walk)",
        "",
        "| controller | mean return | collision rate | mean CAV headway (s) |"
        " string-stability ratio |",
        "|---|---|---|---|---|",
    ]
    for name, res in ev.items():
        r = res["training scenario"]
        lines.append(
            f"| {name} | {r['mean_return']:.1f} | {r['collision_rate']:.3f} | "
            f"{r['mean_headway']:.2f} | {r['string_stability']:.3f} |"
        )
    for sname in SCENARIOS:
        lines += [
            "",
            f"## {sname}",
            "",
            "| controller | collision | min spacing (veh 1..n-1, m) |"
            " min h_c (m) | infeasible QPs |",
            "|---|---|---|---|---|",
        ]
        for name, res in ev.items():
            r = res[sname]
            lines.append(
                f"| {name} | {r['collision']} | {r['min_spacing']} | "
                f"{r['min_h_cav']:.3f} | {r['infeasible']} |"
            )
    return "\n".join(lines) + "\n"


def finish_run(config: TrainConfig, runner, rows, run_dir, *, progress=print):
    """Figures, evaluation summary and the completion marker."""
    from jaxplatoon.figures import training_curve

    run_dir = Path(run_dir)
    training_curve(rows, run_dir / "training_curve.png", title=config.controller)
    ev = evaluate_controllers(
        {config.controller: trained_policy(runner, config), "car_following": "car_following"},
        config.platoon,
        jax.random.key(1234),
    )
    atomic_write_text(run_dir / "eval.json", json.dumps(ev, indent=2))
    md = eval_markdown(ev)
    atomic_write_text(run_dir / "eval.md", md)
    atomic_write_text(
        run_dir / "status.json",
        json.dumps(
            {"complete": True, "updates": len(rows), "env_steps": len(rows) * config.batch_size},
            indent=2,
        ),
    )
    progress(md)
    return ev
