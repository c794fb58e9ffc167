"""Random CBF-QP instances for tests and benchmarks: plausible and adversarial states; and
the programs a call compiles (:func:`compiled_names`)."""

from __future__ import annotations

import jax
import jax.monitoring
import jax.numpy as jnp

from jaxplatoon import cbf

KINDS = ("plausible", "h_near_zero", "huge_u_rl", "slack_active", "bound_active", "infeasible")


def random_cbf_instances(key, batch: int, n: int = 5, cav: int = 2, dtype=jnp.float32):
    """``batch`` CBF-QPs as ``(CBFTerms, u_rl)``, each field with a leading batch axis.

    One sixth of the batch of each kind in :data:`KINDS`:
    plausible states the environment reaches (spacings 2-40 m, a platoon speed in 0-30 m/s
    with per-vehicle deviations up to 3 m/s, estimated accelerations in [-3, 3], gains
    across their ranges, u_rl in [-8, 8]); CAV CBF near
    zero; |u_rl| up to 1e3; followers closing fast so their slacks are active; u_rl far
    outside the actuator box; and hard bounds below a_min (infeasible).
    """
    ks = jax.random.split(key, 10)
    kind = jnp.arange(batch) % len(KINDS)
    u01 = lambda k, shape=(): jax.random.uniform(k, (batch, *shape), dtype)  # noqa: E731
    tau, a_min, a_max = 0.3, -5.0, 5.0
    k0, k1 = jax.random.split(ks[0])
    v = jnp.clip(30.0 * u01(k0)[:, None] + 3.0 * (2.0 * u01(k1, (n,)) - 1.0), 0.0, 30.0)
    s = 2.0 + 38.0 * u01(ks[1], (n,))
    f_hat = -3.0 + 6.0 * u01(ks[2], (n,))
    nf = n - 1 - cav
    k = cbf.CBFGains(
        k_cav=0.1 + 9.9 * u01(ks[3]),
        k_followers=0.1 + 9.9 * u01(ks[4], (nf,)),
        k_feas=1.0 + 19.0 * u01(ks[5]),
    )
    u_rl = -8.0 + 16.0 * u01(ks[6])
    # h near zero: s_c = tau v_c + tiny
    s_c_near = tau * v[:, cav] + 1e-3 * u01(ks[7])
    s = s.at[:, cav].set(jnp.where(kind == 1, s_c_near, s[:, cav]))
    u_rl = jnp.where(kind == 2, 1e3 * (2.0 * u01(ks[8]) - 1.0), u_rl)
    # slack active: followers much faster than the CAV and close
    v_fast = v.at[:, cav + 1 :].set(v[:, cav : cav + 1] + 10.0)
    v = jnp.where((kind == 3)[:, None], v_fast, v)
    s = jnp.where((kind == 3)[:, None], s.at[:, cav + 1 :].set(s[:, cav : cav + 1] * 0.5), s)
    u_rl = jnp.where(kind == 4, jnp.sign(u_rl) * (a_max + 3.0), u_rl)
    # infeasible: closing fast on a short gap with weak feasibility gain
    v_inf = v.at[:, cav].set(v[:, cav - 1] + 15.0)
    s_inf = s.at[:, cav].set(tau * v_inf[:, cav] + 0.1)
    v = jnp.where((kind == 5)[:, None], v_inf, v)
    s = jnp.where((kind == 5)[:, None], s_inf, s)

    def one(s, v, f, kc, kf_, kff, u):
        g = cbf.CBFGains(kc, kf_, kff)
        return cbf.cbf_terms(s, v, f, g, cav, tau, a_min, a_max)

    terms = jax.vmap(one)(s, v, f_hat, k.k_cav, k.k_followers, k.k_feas, u_rl)
    return terms, u_rl, kind


def lapack_calls(lowered) -> list[str]:
    """The LAPACK custom calls in a lowered computation, each with where it comes from.

    ``lowered`` is the result of ``jax.jit(f).lower(...)``. Batched LAPACK calls inside a
    jitted graph can deadlock XLA's CPU thread pool on small machines, so the project's
    training and evaluation graphs must have none; the structural test (and a user's own
    check) calls this. Each entry names the call, the function of the lowered module that
    holds it and the JAX name stack, e.g.
    ``"lapack_sgeqrf_ffi in @_orthogonal (vmap(init)/qr)"``.
    """
    import re

    text = lowered.as_text(debug_info=True)
    locs = dict(re.findall(r"^(#loc\d*) = (.*)$", text, flags=re.M))

    def names(ref: str, depth: int = 0) -> list[str]:
        body = locs.get(ref, "")
        out = re.findall(r'loc\("([^"]*)"', body)
        for inner in re.findall(r"#loc\d+", body):
            if depth < 30:
                out += names(inner, depth + 1)
        return out

    calls, func = [], "?"
    for line in text.splitlines():
        if f := re.search(r"func\.func (?:public |private )?@([\w.]+)", line):
            func = f.group(1)
        if m := re.search(r"custom_call @(lapack_\w+)", line):
            ref = re.findall(r"loc\((#loc\d+)\)\s*$", line)
            stack = [n for n in (names(ref[0]) if ref else []) if n and not n.endswith(".py")]
            calls.append(f"{m.group(1)} in @{func} ({stack[0] if stack else '?'})")
    return calls


def harder_instances(t: cbf.CBFTerms, u, key):
    """``(terms, u_rl)`` of :func:`random_cbf_instances` pushed towards the solvers' limits:
    |u_rl| from 1e-2 to 1e3 times its draw, follower terms from 1e-2 to 1e2 times theirs,
    and on half the lanes an interval [a_min, ub] only 1e-7 to 1 m/s^2 wide (a nearly
    degenerate vertex)."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    n = u.shape[0]
    u = u * 10.0 ** jax.random.uniform(k1, (n,), minval=-2.0, maxval=3.0)
    c = t.c_followers * 10.0 ** jax.random.uniform(k2, (n, 1), minval=-2.0, maxval=2.0)
    width = 10.0 ** jax.random.uniform(k3, (n,), minval=-7.0, maxval=0.0)
    narrow = jax.random.bernoulli(k4, 0.5, (n,))
    ub = jnp.where(narrow, t.a_min + width, t.ub_cbf)
    return t._replace(c_followers=c, ub_cbf=ub), u


def random_dense_qps(key, batch: int, m: int = 3, p: int = 6, dtype=jnp.float32):
    """``batch`` strictly convex QPs ``(Q, q, G, h, x_star)`` with a known solution.

    Each problem draws ``Q = A A' + 0.1 I``, rows G and a solution x*; a random number
    (0 to m + 1) of rows are made exactly tight at x* (``h = G x*``), the rest get a
    positive slack. The tight rows get multipliers ``lam >= 0``, a quarter of them 0
    (weakly active), and ``q = -Q x* - G' lam``, so x* satisfies the KKT conditions. With
    m + 1 tight rows the solution is a degenerate vertex (more active rows than variables).
    """
    ks = jax.random.split(key, 7)
    A = jax.random.normal(ks[0], (batch, m, m), dtype)
    Q = A @ jnp.swapaxes(A, 1, 2) + 0.1 * jnp.eye(m, dtype=dtype)
    G = jax.random.normal(ks[1], (batch, p, m), dtype)
    x_star = 2.0 * jax.random.normal(ks[2], (batch, m), dtype)
    n_tight = jax.random.randint(ks[3], (batch, 1), 0, m + 2)
    order = jnp.argsort(jax.random.uniform(ks[4], (batch, p)), axis=1)
    tight = order < n_tight  # a random subset of n_tight rows
    slack = jax.random.uniform(ks[5], (batch, p), dtype, 0.1, 2.0)
    h = jnp.einsum("bpm,bm->bp", G, x_star) + jnp.where(tight, 0.0, slack)
    k_lam, k_zero = jax.random.split(ks[6])
    lam = jax.random.uniform(k_lam, (batch, p), dtype, 0.1, 3.0)
    lam = jnp.where(tight & ~jax.random.bernoulli(k_zero, 0.25, (batch, p)), lam, 0.0)
    q = -jnp.einsum("bij,bj->bi", Q, x_star) - jnp.einsum("bpm,bp->bm", G, lam)
    return Q, q, G, h, x_star


def dense_qp_oracle(Q, q, G, h):
    """The exact solution of small batched QPs ``min 1/2 x'Qx + q'x s.t. G x <= h`` by
    enumerating active sets in float64 NumPy (an oracle independent of the solvers).

    Every set of at most m rows is tried: the KKT system ``[Q G_A'; G_A 0]`` is solved and
    scored by its largest violation of the other KKT conditions (``G x <= h``,
    ``lam >= 0``). With Q positive definite the solution is unique and is the candidate of
    least violation (round-off, about 1e-15); at a degenerate vertex several sets give the
    same point. Returns ``(x (B, m), violation (B,), cond (B,))``, cond the condition
    number of the selected KKT matrix (how far float32 round-off can move the solution).
    """
    import itertools

    import numpy as np

    Q, q, G, h = (np.asarray(a, np.float64) for a in (Q, q, G, h))
    B, p, m = G.shape
    best = np.full((B,), np.inf)
    x_best = np.full((B, m), np.nan)
    cond_best = np.full((B,), np.inf)
    for k in range(m + 1):
        for rows in itertools.combinations(range(p), k):
            rows = list(rows)
            K = np.zeros((B, m + k, m + k))
            K[:, :m, :m] = Q
            K[:, :m, m:] = np.swapaxes(G[:, rows], 1, 2)
            K[:, m:, :m] = G[:, rows]
            rhs = np.concatenate([-q, h[:, rows]], axis=1)
            cond = np.linalg.cond(K)
            singular = cond > 1e12
            K[singular] = np.eye(m + k)
            sol = np.linalg.solve(K, rhs[..., None])[..., 0]
            x, lam = sol[:, :m], sol[:, m:]
            primal = np.max(np.einsum("bpm,bm->bp", G, x) - h, axis=1, initial=0.0)
            dual = np.max(-lam, axis=1, initial=0.0)
            viol = np.where(singular, np.inf, np.maximum(primal, dual))
            better = viol < best
            best = np.where(better, viol, best)
            x_best[better] = x[better]
            cond_best = np.where(better, cond, cond_best)
    return x_best, best, cond_best


def event_scalars(run_dir) -> tuple[dict, dict]:
    """``({tag: [(step, value), ...]}, hyperparameters)`` of the TensorBoard event files in
    ``run_dir``, read by TensorBoard's own loader (every file of the folder, in order): an
    oracle for :mod:`jaxplatoon.ppo.events` that shares none of its code."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    scalars = {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}
    hparams = {}
    for content in acc.PluginTagToContent("hparams").values():
        data = plugin_data_pb2.HParamsPluginData.FromString(content)
        if data.HasField("session_start_info"):
            for k, v in data.session_start_info.hparams.items():
                hparams[k] = getattr(v, v.WhichOneof("kind"))
    return scalars, hparams


def compiled_names(fn) -> list[str]:
    """The names (``jit(name)``) of the programs compiled, or read from the persistent
    compilation cache, while ``fn()`` runs: one per program JAX did not already hold."""
    names = []

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            names.append(kw.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        fn()
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return names
