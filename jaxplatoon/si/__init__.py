"""Online identification of the human drivers the safety layer depends on (spec section 6).

The CAV needs ``F_hat_j`` for the preceding HDV (feasibility constraint) and for every
follower (their CBFs): the *positions* ``cav - 1`` (when it is an HDV) and ``cav + 1 ..
n - 1``. :func:`make` builds an :class:`Estimator` once; four kinds, one module each:

- ``"oracle"`` (:mod:`.oracle`): the true model and scenario overrides (tests, analysis);
- ``"nominal"`` (:mod:`.nominal`): the linear part with fixed coefficients, no bias: the
  paper's "safe RL without SI";
- ``"rls"`` (:mod:`.rls`): recursive least squares on the linear features;
- ``"learned"`` (:mod:`.learned`): physics plus MLP bias trained online with Adam.

The state holds one model per position, shared by all platoons (identical drivers), or,
with ``per_platoon=True``, one per platoon and position (heterogeneous drivers): then every
array leaf carries a leading platoon axis (``Estimator.platoon_axis == 0``).

Example:
  >>> import jax, jaxplatoon as jp
  >>> from jaxplatoon import si
  >>> est = si.make("rls", jp.PlatoonConfig())
  >>> state = est.init(jax.random.key(0))
  >>> p = jp.make_params()
  >>> est.predict(state, jp.equilibrium(p), p).tolist()   # no deviation, no acceleration
  [0.0, 0.0, 0.0, 0.0, 0.0]
"""

from __future__ import annotations

from typing import NamedTuple

import jax

from jaxplatoon.config import PlatoonConfig
from jaxplatoon.si import learned, nominal, oracle, rls
from jaxplatoon.si.base import Estimator, features, positions, transitions
from jaxplatoon.si.learned import LearnedSIConfig
from jaxplatoon.si.rls import RLSConfig


class Options(NamedTuple):
    """What the kinds of :data:`MAKERS` are configured with."""

    learned_cfg: LearnedSIConfig
    rls_cfg: RLSConfig
    nominal_alphas: tuple
    pooled: bool = False  # one model shared by every identified driver (learned, rls)


# per kind: ``maker(n, cav, s_star, v_star, options, per_platoon) -> Estimator``
MAKERS = {
    "oracle": lambda n, cav, s, v, o, per: oracle.make(n, cav, per),
    "nominal": lambda n, cav, s, v, o, per: nominal.make(
        n, cav, s, v, tuple(o.nominal_alphas), per
    ),
    "rls": lambda n, cav, s, v, o, per: rls.make(n, cav, s, v, o.rls_cfg, per, o.pooled),
    "learned": lambda n, cav, s, v, o, per: learned.make(
        n, cav, s, v, o.learned_cfg, per, o.pooled
    ),
}
ESTIMATORS = tuple(MAKERS)


def make(
    kind: str,
    platoon: PlatoonConfig = PlatoonConfig(),
    *,
    per_platoon: bool = False,
    learned_cfg: LearnedSIConfig = LearnedSIConfig(),
    rls_cfg: RLSConfig = RLSConfig(),
    nominal_alphas: tuple[float, float, float] = (1.0, 1.0, 1.0),
    pooled: bool = False,
) -> Estimator:
    """The estimator ``kind`` for ``platoon`` (its n, cav, s* and v* are bound in).

    Args:
      kind: one of :data:`ESTIMATORS` (the keys of :data:`MAKERS`).
      per_platoon: one model per platoon (heterogeneous drivers) instead of shared ones.
      learned_cfg, rls_cfg, nominal_alphas: the configuration of that kind.
      pooled: one model shared by every identified driver instead of one each (the
        learned and RLS kinds).
    """
    if kind not in MAKERS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {kind!r}")
    options = Options(learned_cfg, rls_cfg, nominal_alphas, pooled)
    pc = platoon
    cav = pc.cavs or pc.cav  # several CAVs: the drivers every one of them reads
    return MAKERS[kind](pc.n, cav, pc.s_star, pc.v_star, options, per_platoon)


def memory_bytes(state) -> int:
    """Bytes held by an identification state (parameters, optimiser, replay)."""
    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state)))


__all__ = [
    "ESTIMATORS",
    "Estimator",
    "LearnedSIConfig",
    "RLSConfig",
    "features",
    "make",
    "memory_bytes",
    "positions",
    "transitions",
]
