"""Regenerate the shipped controllers: ``python -m jaxplatoon.pretrained [NAME...]``.

Trains each (the paper preset, the default coupling, seed 0: :func:`~jaxplatoon.
pretrained.train_command`) into ``runs/pretrained/<name>`` (resumed, or reused once
complete), then exports it into the package (:func:`~jaxplatoon.pretrained.export`) and
prints its recorded evaluation."""

from __future__ import annotations

import sys

from jaxplatoon import pretrained


def main(argv=None) -> int:
    names = list(sys.argv[1:] if argv is None else argv) or list(pretrained.NAMES)
    for name in names:
        if name not in pretrained.NAMES:
            print(f"unknown pretrained controller {name!r}; shipped: {pretrained.NAMES}")
            return 2
    from jaxplatoon import cli

    for name in names:
        run_dir = f"runs/pretrained/{name}"
        cmd = pretrained.train_command(name).split()[3:] + ["--run-dir", run_dir]
        print(f"{pretrained.train_command(name)} --run-dir {run_dir}", flush=True)
        if cli.main(cmd):
            return 1
        ctrl = pretrained.export(run_dir, name)
        print(f"exported {name} to {pretrained.HERE / name}")
        from jaxplatoon.evaluation import eval_markdown

        print(eval_markdown(ctrl.evaluation))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
