"""Falsification: the worst case a controller meets, searched through the simulator.

The paper's safety evidence is two scenario families on a grid. Here an adversary searches
the disturbances themselves, through the differentiable simulator and safety layer, with
many searches vmapped into one program:

- **Search space** (:class:`SearchSpace`): piecewise-constant acceleration overrides of
  the HDVs and the head (a :class:`~jaxplatoon.scenarios.Profile`, default [-6, 6] m/s^2
  in 1-s segments over the whole episode), perturbations of the initial spacings and
  speeds, and the HDVs' OVM parameters within the heterogeneous ranges of the
  :class:`~jaxplatoon.config.PlatoonConfig`. Optionally the CAV's own command ``u_rl``
  (:func:`guarantee`'s adversary, the command the safety layer then filters).
- **Objectives** (minimised): the CAV's ``h_c = s_c - tau v_c`` (the hard guarantee), the
  CAV's spacing and each follower's spacing, each its minimum over the episode up to its
  first collision (:func:`series`).
- **Minimum-norm collisions** (:func:`min_norm`): per disturbed vehicle, the smallest
  override profile found (L-infinity norm in m/s^2, L2 norm ``sqrt(sum_k a_k^2 segment_s)``
  in m/s^1.5) that makes a spacing of the CAV or a follower reach 0, everything else
  nominal. Found by searching balls of a grid of radii at once and refining the grid
  between the largest clean and the smallest colliding radius. What is found is an upper
  bound on the true minimum: a falsifier finds counterexamples, it proves nothing.
- **Searchers** (:data:`SEARCHERS`), compared on the same number of simulated episodes:
  ``gradient`` (Adam through the rollout on a soft minimum, restarts vmapped, projected
  onto the bounds), ``es`` (a separable evolution strategy: weighted recombination of the
  best quarter and rank-mu adaptation of per-coordinate step sizes, as sep-CMA-ES without
  evolution paths) and ``random`` (uniform samples, the baseline). evosax's CMA-ES was not
  used: it eigendecomposes its covariance (a LAPACK call inside the jitted program, which
  the project keeps out, :mod:`tests.test_no_lapack`) and would add a dependency.
- **The guarantee at scale** (:func:`guarantee`): the safety layer, the CAV commanded by an
  adversarial profile too, against episodes an evolution strategy proposes; it counts
  every feasible step that leaves the CAV's safe set, and reports the infeasible ones.

Every search runs in normalised coordinates ``y in [0, 1]^D`` of the space's box.

The package: :mod:`~jaxplatoon.falsify.space` (the search space and objectives),
:mod:`~jaxplatoon.falsify.search` (problems and searchers, the worst case),
:mod:`~jaxplatoon.falsify.min_norm`, :mod:`~jaxplatoon.falsify.guarantee` and
:mod:`~jaxplatoon.falsify.report` (one controller's report).
"""

from jaxplatoon.falsify.guarantee import bounded_lead_space, guarantee, oracle_layer
from jaxplatoon.falsify.min_norm import Collision, min_norm
from jaxplatoon.falsify.report import (
    MIN_NORM_WINDOW_S,
    describe_point,
    falsify,
    markdown,
    trace,
    trace_figure,
    vehicle_name,
    write,
)
from jaxplatoon.falsify.search import (
    SEARCH,
    SEARCHERS,
    Found,
    Problem,
    es_search,
    gradient_search,
    objectives,
    problem,
    random_search,
    search,
    worst_case,
)
from jaxplatoon.falsify.space import (
    NORMS,
    Layout,
    SearchSpace,
    Task,
    command_policy,
    decode,
    layout,
    norms_of,
    objective,
    overrides,
    project,
    series,
    stack,
    task,
)

__all__ = [
    "MIN_NORM_WINDOW_S", "NORMS", "SEARCH", "SEARCHERS", "Collision", "Found", "Layout",
    "bounded_lead_space",
    "Problem", "SearchSpace", "Task", "command_policy", "decode", "describe_point",
    "es_search", "falsify", "gradient_search", "guarantee", "layout", "markdown", "min_norm",
    "norms_of", "objective", "objectives", "oracle_layer", "overrides", "problem", "project",
    "random_search", "search", "series", "stack", "task", "trace", "trace_figure",
    "vehicle_name", "worst_case", "write",
]  # fmt: skip
