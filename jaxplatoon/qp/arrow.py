"""An interior-point method for arrowhead QPs: the structure of the CBF-QP.

Solves, for one shared scalar ``x`` and one private variable ``y_r`` per constraint row,
``min 1/2 q0 x^2 + 1/2 sum_r d_r y_r^2  s.t.  a_r x + e_r y_r <= h_r  (r = 1..p)``
with ``q0 > 0`` and ``d > 0``. A row with ``e_r = 0`` touches only ``x`` (its ``y_r`` is a
placeholder that stays exactly 0). The safety layer's QP is of this form: ``x = u_safe``,
``y_j = sigma_j`` on the follower rows (see :func:`jaxplatoon.cbf.arrow_form`).

Layout: rows first. Row data are ``(p, ...)`` arrays and per-problem scalars ``(...)``,
with any trailing batch axes, so each operation covers every constraint of every problem
at once and a reduction over the rows is a sum of contiguous (batch,) vectors. Under
``jax.vmap`` the solver loop moves the mapped axis behind the rows itself (a
``jax.custom_batching.custom_vmap`` rule); it measured 2.8 times faster than the
row-minor layout vmap would give. A vmapped batch above :data:`BLOCK_LANES` problems runs
block by block (:func:`_blocks`), so that each block's loop ends with its own slowest lane.

The Newton matrix ``Q + G' diag(w) G`` (``w = z / s``) is an arrowhead:
``H_xx = q0 + sum a^2 w``, ``H_xr = a e w``, ``H_rr = d + e^2 w``. Eliminating the
private variables leaves one scalar equation for ``dx``, with the Schur complement
``q0 + sum a^2 w d / H_rr`` (a sum of positive terms, no cancellation), and one division
per row for ``dy``. The method is :mod:`jaxplatoon.qp.mehrotra`'s predictor-corrector on
this structure (:func:`structure`), the same loop as the dense :mod:`jaxplatoon.qp.ipm`'s:
CVXOPT-style start, 95 % steps to the boundary, converged or failing lanes frozen, the
lowest-residual iterate returned.

Finishing: :func:`polish` solves the equality-constrained QP on the rows the IPM found
active in closed form and keeps it where it is primal feasible with non-negative
multipliers (refining the set twice otherwise). Its derivative is the exact active-set
sensitivity, obtained by differentiating the closed form. Lanes where the polish is not
valid keep the IPM iterate, differentiated through the KKT conditions at the solution in
a ``jax.custom_vjp`` (paper eq. "derivative of KKT"). With ``finish_early`` the search
runs after every trip of the loop, and the last trip's result is the answer: it is not
searched again after the loop.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxplatoon.qp import mehrotra
from jaxplatoon.qp.ipm import IPMInfo, default_tol  # the same KKT tolerance as the dense IPM


class ArrowQP(NamedTuple):
    """The data of an arrowhead QP: ``q0`` (...), ``d, a, e, h`` (p, ...)."""

    q0: jax.Array
    d: jax.Array
    a: jax.Array
    e: jax.Array
    h: jax.Array


def _gx(qp, x, y):
    """G [x; y], (p, ...)."""
    return qp.a * x + qp.e * y


def _gt(qp, v):
    """G' v as (x part (...), y part (p, ...))."""
    return jnp.sum(qp.a * v, 0), qp.e * v


def _factor(qp, w):
    """The arrowhead Newton matrix for weights w: ``(1 / H_rr, H_xr, 1 / Schur)``."""
    inv_rr = 1.0 / (qp.d + qp.e * qp.e * w)
    h_xr = qp.a * qp.e * w
    schur = qp.q0 + jnp.sum(qp.a * qp.a * w * qp.d * inv_rr, 0)
    return inv_rr, h_xr, 1.0 / schur


def _arrow_solve(fac, rx, ry):
    """Solve ``H [dx; dy] = [rx; ry]`` with the factors of :func:`_factor`."""
    inv_rr, h_xr, inv_schur = fac
    dx = (rx - jnp.sum(h_xr * ry * inv_rr, 0)) * inv_schur
    return dx, (ry - h_xr * dx) * inv_rr


def structure(qp: ArrowQP) -> mehrotra.Structure:
    """The arrowhead QP as the KKT structure of :mod:`jaxplatoon.qp.mehrotra`: the
    variable is ``(x, y)``, the Newton step :func:`_arrow_solve`."""
    return mehrotra.Structure(
        h=qp.h,
        gx=lambda v: _gx(qp, *v),
        gt=lambda v: _gt(qp, v),
        grad=lambda v: (qp.q0 * v[0], qp.d * v[1]),
        factor=lambda w: _factor(qp, w),
        solve=lambda fac, r: _arrow_solve(fac, *r),
        start_rhs=_gt(qp, qp.h),
        scale=1.0 + jnp.max(jnp.abs(qp.h), 0),
    )


def _loop(qp: ArrowQP, max_iter: int, tol: float, unroll: int, finish_early: bool):
    """The IPM and its polish on rows-first data, not differentiated: ``(x, y, s, z,
    iterations, residual, active, polish_valid, x_polished, y_polished)``, the polished
    point being the IPM's where the polish is not valid."""
    search = start = None
    if finish_early:  # the active-set search after every trip finishes lanes early

        def search(best):
            _, s, z, _ = best
            return _search(qp, z, s)

        def start(best):  # before any trip: the IPM's own rows and no valid polish
            (x0, y0), s0, z0, res0 = best
            return z0 > s0, jnp.zeros(res0.shape, bool), x0, y0

    best, k, found = mehrotra.solve(structure(qp), max_iter, tol, unroll, search, start)
    (x, y), s, z, res = best  # the iterate with the lowest residual, usually the last
    active, valid, xp, yp = found if finish_early else _search(qp, z, s)
    return x, y, s, z, k, res, active, valid, jnp.where(valid, xp, x), jnp.where(valid, yp, y)


BLOCK_LANES = 1024  # problems per while loop under vmap; larger batches go block by block


def _blocks(loop, qp: ArrowQP, size: int, block: int):
    """``loop`` over a rows-first batch (trailing axis ``size``) in blocks of at most
    ``block`` problems, one after the other (``lax.map``).

    Each block's while loop stops when its own slowest lane does, instead of every lane
    waiting for the slowest of the whole batch, and its working set stays in cache: on
    2 CPU cores a batch of 65,536 CBF-QPs ran 4 to 6 times faster in blocks of 1,024. Lanes
    are independent, so the solutions are the same to round-off (XLA fuses the loop inside
    the map differently). Block ``j`` holds lanes ``j, j + n, j + 2n, ...`` (n blocks), so
    a batch split over devices in contiguous pieces stays split inside every block: each
    device solves its own lanes of each block. The block
    count is the smallest one, up to twice the fewest, that divides the batch; failing
    that, the batch is padded to whole blocks with copies of its last problem, and the
    copies dropped (padding a split batch costs the devices an exchange)."""
    fewest = -(-size // block)
    if fewest <= 1:  # one block, or an empty batch
        return loop(qp)
    n = next((k for k in range(fewest, 2 * fewest + 1) if size % k == 0), fewest)
    per = -(-size // n)
    pad = n * per - size

    def split(v):  # (..., size) -> (n, ..., per)
        v = jnp.concatenate([v, jnp.repeat(v[..., -1:], pad, axis=-1)], -1) if pad else v
        return jnp.moveaxis(v.reshape(*v.shape[:-1], per, n), -1, 0)

    def join(v):  # (n, ..., per) -> (..., size)
        return jnp.moveaxis(v, 0, -1).reshape(*v.shape[1:-1], per * n)[..., :size]

    return tuple(map(join, jax.lax.map(loop, ArrowQP(*map(split, qp)))))


@functools.cache
def _vmappable_loop(max_iter: int, tol: float, unroll: int, finish_early: bool, block: int):
    """:func:`_loop` whose ``vmap`` puts the mapped axis last (rows first, batch minor),
    in blocks of at most ``block`` problems (:func:`_blocks`)."""

    @jax.custom_batching.custom_vmap
    def loop(qp):
        return _loop(qp, max_iter, tol, unroll, finish_early)

    @loop.def_vmap
    def rule(axis_size, in_batched, qp):
        def batch_last(v, batched):
            if not batched:
                return jnp.broadcast_to(v[..., None], (*v.shape, axis_size))
            return jnp.moveaxis(v, 0, -1)

        out = _blocks(loop, ArrowQP(*map(batch_last, qp, in_batched[0])), axis_size, block)
        return tuple(jnp.moveaxis(v, -1, 0) for v in out), (True,) * len(out)

    return loop


def _run(qp, max_iter, tol, unroll, finish_early=False):
    block = int(BLOCK_LANES)  # read at trace time: a changed value builds a new rule
    return _vmappable_loop(int(max_iter), float(tol), int(unroll), bool(finish_early), block)(
        jax.tree.map(jax.lax.stop_gradient, qp)
    )


@jax.custom_vjp
def kkt_point(qp: ArrowQP, x, y, z, s):
    """``(x, y)``, an optimal point of ``qp`` with multipliers z and slacks s, unchanged;
    its VJP is the sensitivity of that point to ``qp`` from the KKT conditions (zero for
    the point itself)."""
    del qp, z, s
    return x, y


def _kkt_fwd(qp, x, y, z, s):
    return (x, y), (qp, x, y, z, s)


def _kkt_bwd(res, cts):
    """With ``H (ax, ay) = (gx, gy)`` and ``v = w * G (ax, ay)``: ``dL/dh = v``,
    ``dL/dG = -(z a' + v [x; y]')``, ``dL/dQ = -(a [x; y]' + [x; y] a')/2``, read off at
    the entries the arrowhead form keeps."""
    qp, x, y, z, s = res
    (ax, ay), v = mehrotra.kkt_adjoint(structure(qp), z, s, cts)
    grads = ArrowQP(q0=-ax * x, d=-ay * y, a=-(z * ax + v * x), e=-(z * ay + v * y), h=v)
    zero = jax.tree.map(jnp.zeros_like, (x, y, z, s))
    return (grads, *zero)


kkt_point.defvjp(_kkt_fwd, _kkt_bwd)


def _limits(qp: ArrowQP, max_iter, tol):
    """``(max_iter, tol)``, the dtype's defaults where None."""
    dtype = jnp.result_type(qp.h.dtype, jnp.float32)
    max_iter = default_max_iter(dtype) if max_iter is None else max_iter
    return max_iter, default_tol(dtype) if tol is None else tol


def arrow_ipm(qp: ArrowQP, max_iter: int | None = None, tol: float | None = None, unroll=1):
    """Interior-point solution ``((x, y), IPMInfo)`` of an :class:`ArrowQP` (rows first,
    any trailing batch axes; or one problem under ``vmap``), without the polish.
    Differentiable in the QP data through ``(x, y)`` (:func:`kkt_point`). ``max_iter`` and
    ``tol`` default as in :func:`solve`."""
    max_iter, tol = _limits(qp, max_iter, tol)
    x, y, s, z, k, res, *_ = _run(qp, max_iter, tol, unroll)
    return kkt_point(qp, x, y, z, s), IPMInfo(res <= tol, k, res, z, s)


def _equality_solution(qp: ArrowQP, active):
    """The minimiser with the ``active`` rows held as equalities, in closed form, and its
    multipliers: ``(x, y, lam)``. A shared-only active row (e = 0) fixes x: where several
    are active, the one the unconstrained-in-x solution violates most; private rows give
    ``y_r = (h_r - a_r x) / e_r``."""
    private = qp.e != 0
    e_safe = jnp.where(private, qp.e, 1.0)
    on = active & private
    coef = jnp.where(on, qp.d / (e_safe * e_safe), 0.0)
    x_free = jnp.sum(coef * qp.a * qp.h, 0) / (qp.q0 + jnp.sum(coef * qp.a * qp.a, 0))
    fixed = active & ~private
    has_fixed = jnp.any(fixed, 0)
    violation = (qp.a * x_free - qp.h) / jnp.where(private | (qp.a == 0), 1.0, jnp.abs(qp.a))
    r = jnp.argmax(jnp.where(fixed, jax.lax.stop_gradient(violation), -jnp.inf), 0)
    a_r = jnp.take_along_axis(qp.a, r[None], 0)[0]
    h_r = jnp.take_along_axis(qp.h, r[None], 0)[0]
    x = jnp.where(has_fixed, h_r / jnp.where(has_fixed, a_r, 1.0), x_free)
    y = jnp.where(on, (qp.h - qp.a * x) / e_safe, 0.0)
    lam_priv = jnp.where(on, -qp.d * y / e_safe, 0.0)
    lam_r = -(qp.q0 * x + jnp.sum(qp.a * lam_priv, 0)) / jnp.where(has_fixed, a_r, 1.0)
    at_r = jnp.arange(qp.h.shape[0]).reshape((-1,) + (1,) * r.ndim) == r
    lam = jnp.where(at_r & has_fixed, lam_r, lam_priv)
    return x, y, lam


def _search(qp: ArrowQP, z, s, refinements: int = 2):
    """:func:`active_set` with the closed-form point on the final set:
    ``(active, valid, x, y)``."""
    qp, z, s = jax.lax.stop_gradient((qp, z, s))
    eps = 32 * jnp.finfo(qp.h.dtype).eps
    tol = eps * (1.0 + jnp.max(jnp.abs(qp.h), 0))
    # each row's feasibility to its own scale: a far-off row (a follower's gap after a
    # collision, |h| ~ 10^3) must not loosen the check of the CAV's row (|h| ~ 1)
    row_tol = eps * (1.0 + jnp.abs(qp.h))

    def trip(it, carry):  # a fori_loop body: the closed form is traced (and compiled) once
        active = carry[0]
        x, y, lam = _equality_solution(qp, active)
        violated = _gx(qp, x, y) > qp.h + row_tol
        negative = lam < -tol
        ok = ~jnp.any(violated | negative, 0) & jnp.isfinite(x) & jnp.all(jnp.isfinite(y), 0)
        refined = jnp.where(ok, active, (active & ~negative) | violated)
        return jnp.where(it < refinements, refined, active), ok, x, y

    active = z > s
    zero = jnp.zeros(active.shape[1:], qp.h.dtype)
    init = (active, jnp.zeros(active.shape[1:], bool), zero, jnp.zeros_like(qp.h))
    # x, y were solved on the final set (the last trip does not change it)
    return jax.lax.fori_loop(0, refinements + 1, trip, init)


def active_set(qp: ArrowQP, z, s, refinements: int = 2):
    """The polish's active set for an interior-point solution ``(z, s)``:
    ``(active (p, ...), valid (...))``.

    Starts from the rows the IPM found active (``z > s``), solves the equality-constrained
    QP on them in closed form (:func:`_equality_solution`), and refines the set
    ``refinements`` times (drop rows with a negative multiplier, add violated rows).
    Valid when the solution on the final set is primal feasible and its multipliers are
    non-negative to round-off. Not differentiated.
    """
    return _search(qp, z, s, refinements)[:2]


def polish(qp: ArrowQP, z, s):
    """Active-set polish of an interior-point solution ``(z, s)``: ``((x, y), valid)``,
    the exact solution on the rows of :func:`active_set`. Differentiable in ``qp`` with
    the active set held fixed: the exact active-set sensitivity."""
    active, valid = active_set(qp, z, s)
    x, y, _ = _equality_solution(qp, active)
    return (x, y), valid


def default_max_iter(dtype) -> int:
    """Iteration cap on the CBF-QPs: 10 in float32, 12 in float64.

    Under vmap a batch runs until its slowest lane stops, so the cap sets the cost. The
    polish needs only the active set: on the test generator's CBF-QPs it is valid on
    every instance after 5 iterations (99.98 % after 4), and the tests check the
    accuracy that results.
    """
    return 10 if jnp.dtype(dtype) == jnp.float32 else 12


def solve(
    qp: ArrowQP,
    *,
    max_iter: int | None = None,
    tol: float | None = None,
    unroll: int = 1,
    polished: bool = True,
    finish_early: bool = True,
):
    """The IPM, then the polish where it is valid: ``((x, y), IPMInfo)``.

    The forward pass is one call of the solver loop (IPM, active-set search and closed
    form, all in the rows-first layout). The VJP is the closed form's on the final active
    set where the polish is valid (the exact active-set sensitivity) and the KKT one
    (:func:`kkt_point`) elsewhere.

    Args:
      qp: an :class:`ArrowQP`, rows first (``(p, ...)``; one problem under ``vmap``).
      max_iter, tol: :func:`default_max_iter`, :func:`default_tol` of the dtype if None.
      unroll: iterations per trip of the ``while_loop``.
      polished: False returns the IPM's point (:func:`arrow_ipm`).
      finish_early: after each trip, also stop the lanes whose polish is already valid
        (its point is then the exact solution; the result is the same, sooner).

    ``IPMInfo.converged`` is True where the residual met ``tol`` or the polish is valid.

    Example:
      >>> import jax.numpy as jnp
      >>> from jaxplatoon.qp import arrow
      >>> # min x^2 + sigma^2  s.t.  x <= 1 (no slack),  -x - sigma <= -3 (x + sigma >= 3)
      >>> qp = arrow.ArrowQP(q0=jnp.float32(2.0), d=jnp.array([1.0, 2.0]),
      ...                    a=jnp.array([1.0, -1.0]), e=jnp.array([0.0, -1.0]),
      ...                    h=jnp.array([1.0, -3.0]))
      >>> (x, y), info = arrow.solve(qp)
      >>> round(float(x), 4), round(float(y[1]), 4), bool(info.converged)
      (1.0, 2.0, True)
    """
    max_iter, tol = _limits(qp, max_iter, tol)
    if not polished:
        return arrow_ipm(qp, max_iter, tol, unroll)
    out = _run(qp, max_iter, tol, unroll, finish_early)
    _, _, s, z, k, res, _, valid, _, _ = out
    return _polished(qp, out), IPMInfo((res <= tol) | valid, k, res, z, s)


@jax.custom_vjp
def _polished(qp, out):
    return out[-2], out[-1]


def _polished_fwd(qp, out):
    return (out[-2], out[-1]), (qp, out)


def _polished_bwd(res, cts):
    qp, (x, y, s, z, _, _, active, valid, _, _) = res
    _, vjp_pol = jax.vjp(lambda qp: _equality_solution(qp, active)[:2], qp)
    _, vjp_kkt = jax.vjp(lambda qp: kkt_point(qp, x, y, z, s), qp)
    (g_pol,), (g_kkt,) = vjp_pol(cts), vjp_kkt(cts)
    grads = jax.tree.map(lambda p, k: jnp.where(valid, p, k), g_pol, g_kkt)
    return grads, jax.tree.map(_zero_cotangent, res[1])


def _zero_cotangent(v):
    if jnp.issubdtype(v.dtype, jnp.inexact):
        return jnp.zeros_like(v)
    return np.zeros(v.shape, jax.dtypes.float0)


_polished.defvjp(_polished_fwd, _polished_bwd)
