"""The paper as an application of the library: ``make reproduce``.

- :mod:`.pipeline`: the stages (train the paper's controllers over seeds, the analyses,
  the figures) and :func:`reproduce`, which runs them into ``results/``;
- :mod:`.claims`: the paper's claims as data, each with the metric that measures ours
  and the rule that decides whether it holds;
- :mod:`.ablation`: the coupling ablation that chose the default coupling;
- :mod:`.robust`: the safe controllers with the robust CAV barrier beside the paper's;
- :mod:`.baselines`: against a test-time shield and PPO-Lagrangian, on the same seeds;
- :mod:`.report`: ``REPORT.md`` from ``metrics.json``;
- :mod:`.figures`: every figure of the paper.

The library below never imports this package.
"""

from jaxplatoon.paper.claims import CLAIMS, Claim, table
from jaxplatoon.paper.pipeline import FULL, SMOKE, ReproduceConfig, reproduce, reproduce_only
from jaxplatoon.paper.report import write_report

__all__ = [
    "CLAIMS",
    "Claim",
    "FULL",
    "ReproduceConfig",
    "SMOKE",
    "reproduce",
    "reproduce_only",
    "table",
    "write_report",
]
