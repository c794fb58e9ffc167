"""Random CBF-QP instances for tests and benchmarks: plausible and adversarial states."""

from __future__ import annotations

import jax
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
