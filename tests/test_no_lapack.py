"""No LAPACK call in any traced training or evaluation graph.

Batched LAPACK custom calls (QR, LU, Cholesky, triangular solves) inside a jitted graph can
deadlock XLA's CPU thread pool on a 2-core machine: both pool threads wait inside the call
for sub-tasks that only they could run. The project's matrices are tiny and written in
closed form, so its graphs must hold none. This test lowers every graph a user runs
(vmapped init, update, evaluation rollouts, SI evaluation) along every code path (every
estimator, controller, driver population and QP method), and names the offending op when
it finds one. It is structural: it looks at the lowered program, so it cannot be flaky.
The stress test below runs the real thing in a subprocess with a timeout.
"""

import itertools
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxplatoon as jp
from jaxplatoon import si
from jaxplatoon.ppo import TrainConfig, make_trainer, networks, trained_policy
from jaxplatoon.si import evaluate, rls
from jaxplatoon.testing import lapack_calls

TINY = TrainConfig(num_envs=4, num_steps=8, total_timesteps=64, update_epochs=1, num_minibatches=2)


def _config(controller, estimator, heterogeneous, qp):
    return TINY.replace(
        controller=controller,
        estimator=estimator,
        qp_method=qp,
        platoon=TINY.platoon.replace(heterogeneous=heterogeneous),
    )


def _trainer_graphs(cfg):
    init, update = make_trainer(cfg)
    keys = jax.random.split(jax.random.key(0), 2)
    runner = jax.eval_shape(init, keys[0])
    yield "vmap(init)", jax.jit(jax.vmap(init)).lower(keys)
    yield "update", jax.jit(update).lower(runner)
    # vmap adds no LAPACK call to a graph that has none, so update is lowered unbatched


def _assert_clean(graphs):
    found = {name: lapack_calls(lowered) for name, lowered in graphs}
    found = {k: v for k, v in found.items() if v}
    assert not found, f"LAPACK custom calls in traced graphs: {found}"


# Every code path, without the full product: the controllers differ only in the safety
# layer (on or off) and their default estimator, while the estimator's code is the same
# under every controller. So: every estimator, shared and per-platoon, under safe_rl_si
# (safety layer and SI both live), each other controller with its own estimator, and the
# IPM (the filter's one code path for every estimator) once per driver population.
CASES = (
    [("safe_rl_si", e, h, "exact") for e, h in itertools.product(si.ESTIMATORS, (False, True))]
    + [(c, "", h, "exact") for c, h in itertools.product(("ppo", "safe_rl"), (False, True))]
    + [("safe_rl_si", "", True, "ipm")]
)


@pytest.mark.parametrize("controller,estimator,heterogeneous,qp", CASES)
def test_training_graphs_have_no_lapack_call(controller, estimator, heterogeneous, qp):
    _assert_clean(_trainer_graphs(_config(controller, estimator, heterogeneous, qp)))


def test_evaluation_rollouts_of_a_trained_controller_have_no_lapack_call():
    qp = "ipm"
    cfg = _config("safe_rl_si", "", False, qp)
    init, _ = make_trainer(cfg)
    runner = jax.jit(init)(jax.random.key(0))
    params = jp.scenario_params(jp.make_params(), jp.brake_ahead(vehicle=1))
    graphs = []
    for name, controller in (
        ("trained", trained_policy(runner, cfg)),
        ("car_following", "car_following"),
        ("safe_policy", jp.safe_policy(lambda obs: 5.0, method=qp)),
    ):
        fn = jax.jit(lambda k, c=controller: jp.simulate(c, params, k, num_platoons=2, steps=4))
        graphs.append((name, fn.lower(jax.random.key(1))))
    _assert_clean(graphs)


@pytest.mark.parametrize(
    "kind,per_platoon", list(itertools.product(("rls", "learned"), (False, True)))
)
def test_si_evaluation_graphs_have_no_lapack_call(kind, per_platoon):
    pc = jp.PlatoonConfig(heterogeneous=per_platoon)
    if per_platoon:
        params = jax.vmap(lambda k: jp.make_params(pc, key=k))(
            jax.random.split(jax.random.key(0), 4)
        )
    else:
        params = jp.make_params(pc)
    cfg = si.LearnedSIConfig(buffer=64, batch=8)

    est = si.make(kind, pc, per_platoon=per_platoon, learned_cfg=cfg)

    def train(k):
        return evaluate.train_online(k, est, params, num_platoons=4, steps=3)

    key = jax.random.key(0)
    state = jax.eval_shape(train, key)[0]

    def score(k, st):
        return evaluate.prediction_mse(k, est, st, params, num_platoons=4, steps=3)

    _assert_clean(
        [
            ("train_online", jax.jit(train).lower(key)),
            ("prediction_mse", jax.jit(score).lower(key, state)),
        ]
    )


def test_the_qpax_comparison_path_is_the_documented_exception():
    """qpax factorises its KKT system with LAPACK; the README and ``--qp`` help say so.
    This keeps that warning true (and the detector honest: it finds real calls)."""
    calls = [
        c
        for _, g in _trainer_graphs(_config("safe_rl", "", False, "qpax"))
        for c in lapack_calls(g)
    ]
    # qpax's own factorisations (Cholesky, LU, triangular solves) and nothing else
    assert calls and {c.split()[0] for c in calls} <= {
        "lapack_spotrf_ffi",
        "lapack_sgetrf_ffi",
        "lapack_strsm_ffi",
    }, calls


def test_lapack_calls_names_the_offending_op():
    lowered = jax.jit(jax.vmap(jax.numpy.linalg.inv)).lower(jax.numpy.ones((4, 3, 3)))
    calls = lapack_calls(lowered)
    assert calls and calls[0].startswith("lapack_sgetrf_ffi in @"), calls


STRESS = textwrap.dedent(
    """
    import jax
    from jaxplatoon.ppo import PRESETS, make_trainer
    cfg = PRESETS["fast"].replace(controller="ppo", num_envs=4, num_steps=8,
                                  total_timesteps=64, update_epochs=1, num_minibatches=1)
    init, update = make_trainer(cfg)
    f = jax.jit(jax.vmap(init))
    for i in range({inits}):
        runner = jax.block_until_ready(f(jax.random.split(jax.random.key(i), 2)))
    cfg = cfg.replace(estimator="rls")  # RLS's inverses batched inside the rollout scan
    init, update = make_trainer(cfg)
    g = jax.jit(jax.vmap(lambda r: jax.lax.scan(lambda r, _: update(r), r, None, 4)))
    runner = jax.jit(jax.vmap(init))(jax.random.split(jax.random.key(0), 2))
    for _ in range({chunks}):
        runner, m = jax.block_until_ready(g(runner))
    print("ok")
    """
)


def test_stress_thousands_of_vmapped_inits_and_updates_do_not_hang():
    """The reproduction of the hang (about 400 vmapped inits sufficed): 3,000 of them and
    vmapped update chunks with RLS, in a subprocess that must finish within its timeout."""
    code = STRESS.format(inits=3000, chunks=5)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_spd_inverse_agrees_with_numpy_under_jit_and_vmap():
    """RLS's closed-form inverse: the LAPACK inverse to float round-off, in float32."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(512, 3, 3)) * rng.lognormal(0.0, 2.0, size=(512, 1, 1))
    spd = a @ np.swapaxes(a, 1, 2) + 1e-2 * np.eye(3)
    got = np.asarray(jax.jit(jax.vmap(rls.spd_inverse))(jnp.asarray(spd, jnp.float32)))
    want = np.linalg.inv(spd)
    cond = np.linalg.cond(spd)
    err = np.abs(got - want).max(axis=(1, 2)) / np.abs(want).max(axis=(1, 2))
    assert np.all(err <= 1e-6 * np.maximum(cond, 10.0)), err.max()
    not_pd = np.asarray(rls.spd_inverse(-jnp.eye(3)))
    assert not np.isfinite(not_pd).any()  # rejected by rls.update's finiteness guard


@pytest.mark.parametrize("shape", [(9, 64), (64, 64), (64, 1), (3, 7)])
def test_orthogonal_init_matches_qr_of_the_same_gaussian_draw(shape):
    """Gram-Schmidt twice equals numpy's QR with the sign of R's diagonal folded in, so the
    initial networks are those of flax's orthogonal initialiser, to round-off."""
    key = jax.random.key(3)
    w = np.asarray(jax.jit(lambda k: networks.orthogonal(2.0)(k, shape))(key)) / 2.0
    rows, cols = shape
    z = np.asarray(jax.random.normal(key, (max(rows, cols), min(rows, cols))), np.float64)
    q, r = np.linalg.qr(z)
    q = q * np.sign(np.diag(r))
    want = q.T if rows < cols else q
    np.testing.assert_allclose(w, want, atol=2e-6)
    gram = w.T @ w if rows >= cols else w @ w.T
    np.testing.assert_allclose(gram, np.eye(len(gram)), atol=1e-6)
