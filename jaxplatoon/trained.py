"""Where a trained controller comes from, for the commands that drive one: ``--run-dir``
(a run directory's newest checkpoint) or ``--pretrained`` (a shipped controller), and
behind the safety layer where ``--controller`` names a shield."""

from __future__ import annotations

import functools
import sys

from jaxplatoon.controllers import SHIELDS


def add_trained_options(parser, what: str) -> None:
    """``--run-dir`` and ``--pretrained``: where a trained controller comes from."""
    from jaxplatoon.pretrained import NAMES

    parser.add_argument("--run-dir", help=f"a run directory (its newest checkpoint is {what})")
    parser.add_argument(
        "--pretrained", choices=NAMES, help="a controller shipped with the package "
        "(paper preset, seed 0; no training needed)",
    )  # fmt: skip


def from_args(args, load=None):
    """``(config, policy)`` of ``--run-dir`` or ``--pretrained``, behind the safety layer
    where ``--controller`` names a shield (``ppo_shielded``); None where neither is given.
    Both at once is a ``ValueError``. ``load``: :func:`load_parts` for ``(config, parts)``."""
    load = load or load_trained
    if args.run_dir is not None and args.pretrained is not None:
        raise ValueError("give --run-dir or --pretrained, not both")
    shield = getattr(args, "controller", None)
    shield = shield if shield in SHIELDS else None
    if args.pretrained is not None:
        return load(pretrained=args.pretrained, shield=shield)
    if args.run_dir is not None:
        return load(run_dir=args.run_dir, shield=shield)
    if shield is not None:
        raise ValueError(f"{shield} shields a trained actor: give --run-dir or --pretrained")
    return None


def parts_from_args(args):
    """:func:`from_args` with the arrays apart: ``(config, make, parts)``, ``make(parts)``
    the policy, so that the programs that run it take ``parts`` as arguments (one program
    per configuration, not one per run, :class:`jaxplatoon.evaluation.WithParts`)."""
    got = from_args(args, load=load_parts)
    if got is None:
        return None
    cfg, parts = got
    if cfg.platoon.cavs:
        return cfg, functools.partial(policy_of, cfg), parts
    from jaxplatoon.ppo.policy import policy_of_parts

    return cfg, policy_of_parts(cfg), parts


def load_trained(run_dir=None, pretrained=None, shield=None):
    """``(config, policy)`` of a run directory's newest checkpoint or a shipped name; with
    ``shield`` (a :data:`~jaxplatoon.controllers.SHIELDS` name) its actor behind the layer.
    A run of several CAVs gives :func:`jaxplatoon.multi.evaluate.trained_policy`."""
    cfg, parts = load_parts(run_dir, pretrained, shield)
    return cfg, policy_of(cfg, parts)


def policy_of(cfg, parts):
    """The trained policy of ``parts`` (a runner, or its agent and SI state) under ``cfg``:
    :func:`jaxplatoon.ppo.trained_policy`, or with several CAVs
    :func:`jaxplatoon.multi.evaluate.trained_policy`."""
    if cfg.platoon.cavs:
        from jaxplatoon.multi.evaluate import trained_policy
    else:
        from jaxplatoon.ppo.policy import trained_policy
    return trained_policy(parts, cfg)


def load_parts(run_dir=None, pretrained=None, shield=None):
    """``(config, PolicyParts)`` of what :func:`load_trained` loads."""
    from jaxplatoon.ppo.policy import PolicyParts

    if pretrained is not None:
        from jaxplatoon.pretrained import load_pretrained

        ctrl = load_pretrained(pretrained)
        cfg, parts = ctrl.config, ctrl.parts
    else:
        from jaxplatoon.ppo.checkpoint import load_run

        cfg, runner = load_run(run_dir, report=lambda s: print(s, file=sys.stderr))
        parts = PolicyParts(runner.agent, runner.si_state)
    if shield is not None:
        if SHIELDS[shield] != cfg.controller:
            raise ValueError(f"{shield} shields a {SHIELDS[shield]} actor, not {cfg.controller}")
        cfg = cfg.shield()
    return cfg, parts
