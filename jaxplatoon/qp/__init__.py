"""Differentiable QP solvers: ``solve_qp(Q, q, G, h, *, method=...)``.

``min 1/2 w'Qw + q'w  s.t.  G w <= h`` for small dense problems, under jit and vmap, in
float32 and float64, differentiable with respect to Q, q, G and h.

- ``method="dense"`` (default; ``"ipm"`` is the same, its earlier name): the project's
  interior-point method for dense QPs (:mod:`jaxplatoon.qp.ipm`);
- ``method="qpax"``: ``qpax.solve_qp_primal``, for comparison, with its implicit backend
  (``backend="i"``) by default. The explicit backend (``backend="e"``, qpax's own default)
  must be asked for: on CBF-QPs it returned a wrong u (off by up to 5.3 m/s^2) on about
  1.7 % of instances, and in float32 NaN gradients on some.

The safety layer solves its CBF-QP with the structured interior-point method of
:mod:`jaxplatoon.qp.arrow` (the arrowhead form, :func:`jaxplatoon.cbf.arrow_form`); the
generic solver here is the general small-QP solver and the second opinion in the tests.
The structured closed-form solution of the CBF-QP lives in :mod:`jaxplatoon.cbf`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxplatoon.qp.ipm import IPMInfo, default_max_iter, default_tol, ipm_solve, polish

METHODS = ("dense", "qpax")
ALIASES = {"ipm": "dense"}  # the dense solver's earlier name (the safety layer's "ipm" is qp.arrow)


def _check(Q, q, G, h):
    m, p = q.shape[-1], h.shape[-1]
    if Q.shape[-2:] != (m, m) or G.shape[-2:] != (p, m):
        raise ValueError(
            f"QP shapes disagree: Q {Q.shape}, q {q.shape}, G {G.shape}, h {h.shape}; "
            "expected Q (m, m), q (m,), G (p, m), h (p,)"
        )


def solve_qp(Q, q, G, h, *, method: str = "dense", return_info: bool = False, **options):
    """Solve ``min 1/2 w'Qw + q'w s.t. G w <= h`` and return the primal ``w`` (m,).

    Args:
      Q: (m, m) symmetric positive definite; q: (m,); G: (p, m); h: (p,).
      method: "dense" (or its earlier name "ipm") or "qpax".
      return_info: also return the solver status (``IPMInfo`` for "dense"); the status is
        not differentiated, the primal stays differentiable.
      **options: "dense": ``max_iter`` (20), ``tol`` (1e-6 float32 /
        1e-12 float64), ``unroll`` (1 iteration per loop trip; more
        unrolled iterations compile longer and were no faster), ``polish`` (True: finish
        with the exact active-set solution where it is valid, see
        :func:`jaxplatoon.qp.ipm.polish`);
        "qpax": ``backend`` ("i", the default here, or "e": see the warning above) and the
        keywords of ``qpax.solve_qp_primal``.

    Example:
      >>> import jax.numpy as jnp
      >>> from jaxplatoon.qp import solve_qp
      >>> w = solve_qp(jnp.eye(1) * 2, jnp.zeros(1), jnp.array([[-1.0]]), jnp.array([-1.0]))
      >>> round(float(w[0]), 4)   # min w^2 s.t. w >= 1
      1.0
    """
    Q, q, G, h = (jnp.asarray(a) for a in (Q, q, G, h))
    _check(Q, q, G, h)
    method = ALIASES.get(method, method)
    if method == "dense":
        dtype = jnp.result_type(Q, q, G, h)
        Q, q, G, h = (a.astype(dtype) for a in (Q, q, G, h))
        max_iter = int(options.pop("max_iter", default_max_iter(dtype)))
        tol = float(options.pop("tol", default_tol(dtype)))
        unroll = int(options.pop("unroll", 1))
        polish_on = bool(options.pop("polish", True))
        if options:
            raise ValueError(f"unknown ipm options {sorted(options)}")
        x, info = ipm_solve(Q, q, G, h, max_iter, tol, unroll)
        if polish_on:
            x_pol, valid = polish(
                Q, q, G, h, jax.lax.stop_gradient(info.z), jax.lax.stop_gradient(info.s)
            )
            x = jnp.where(valid, x_pol, x)
        return (x, jax.lax.stop_gradient(info)) if return_info else x
    if method == "qpax":
        import qpax

        m = q.shape[-1]
        A = jnp.zeros((0, m), q.dtype)
        b = jnp.zeros((0,), q.dtype)
        options.setdefault("backend", "i")
        x = qpax.solve_qp_primal(Q, q, A, b, G, h, **options)
        return (x, None) if return_info else x
    raise ValueError(f"method must be one of {METHODS}, got {method!r}")


__all__ = ["IPMInfo", "METHODS", "ipm_solve", "solve_qp"]
