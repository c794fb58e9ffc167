"""Command line: ``python -m jaxplatoon train|evaluate ...``."""

from __future__ import annotations

import argparse
import sys


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="jaxplatoon", description="Safe RL for mixed-autonomy platoons in JAX.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    t = sub.add_parser("train", help="train a controller (until the trainer lands: a demo)")
    t.add_argument("--platoons", type=int, default=1024, help="platoons simulated at once")
    t.add_argument("--seed", type=int, default=0)
    e = sub.add_parser("evaluate", help="evaluate a built-in controller on S1 and S2")
    e.add_argument("--controller", default="car_following")
    return p


def _demo(platoons: int, seed: int) -> int:
    import time

    import jax

    import jaxplatoon as jp

    print("jaxplatoon: the trainer is not built yet; running the car-following demo.")
    params = jp.make_params()
    t0 = time.perf_counter()
    _, m = jp.simulate("car_following", params, jax.random.key(seed), num_platoons=platoons)
    jax.block_until_ready(m)
    el = time.perf_counter() - t0
    print(
        f"{platoons} platoons x {params.episode_steps} steps in {el:.2f} s (compile included): "
        f"collisions {int(m['collision'].sum())}, mean return {float(m['return'].mean()):.1f}, "
        f"mean CAV headway {float(m['mean_headway'].mean()):.2f} s"
    )
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "train":
        if args.platoons < 1:
            build_parser().error("--platoons must be >= 1")
        return _demo(args.platoons, args.seed)
    if args.command == "evaluate":
        import jax

        import jaxplatoon as jp

        base = jp.make_params()
        for name, d in (("S1", jp.brake_ahead(vehicle=1)), ("S2", jp.surge_behind(vehicle=3))):
            try:
                _, m = jp.simulate(args.controller, jp.scenario_params(base, d), jax.random.key(0))
            except ValueError as err:
                print(f"jaxplatoon: error: {err}", file=sys.stderr)
                return 2
            print(
                f"{name}: collision {bool(m['collision'][0])}, min spacing "
                f"{[round(float(x), 2) for x in m['min_spacing'][0]]}"
            )
        return 0
    return 2
