"""``python -m experiments.leaderboard [--quick] --out DIR``: see :mod:`experiments.leaderboard`."""

from __future__ import annotations

import argparse
import copy
import time

from diffwmr import use_every_core

from . import config
from .run import experiment


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m experiments.leaderboard",
        description="Tune every tracking law of the book on the same scenarios, budget and "
        "goals, then stress-test book vs tuned gains.",
    )
    parser.add_argument("--out", required=True, help="results directory")
    parser.add_argument("--quick", action="store_true", help="toy sizes, one law (the test suite)")
    parser.add_argument("--stress-scenarios", type=int, help="scenarios of the stress study")
    parser.add_argument("--sweep-scenarios", type=int, help="scenarios per sweep point")
    parser.add_argument("--slow-scenarios", type=int, nargs=2, metavar=("STRESS", "SWEEP"),
                        help="the same two for the slow laws (MPC); 0 sweep: none")
    parser.add_argument("--laws", help="run only these law indices (e.g. 0,2,5); rows of a "
                        "directory add up, the leaderboard is written when all are done")
    parser.add_argument("--partial", action="store_true",
                        help="write the leaderboard of the laws done so far (none is run)")
    args = parser.parse_args(argv)
    use_every_core()  # one XLA:CPU device per core: the studies shard over all of them
    exp = copy.deepcopy(config.QUICK if args.quick else config.FULL)
    if args.stress_scenarios is not None:
        exp["stress"]["n_scenarios"] = args.stress_scenarios
    if args.sweep_scenarios is not None:
        exp["sweeps"]["n_scenarios"] = args.sweep_scenarios
    if args.slow_scenarios is not None:
        exp["stress"]["n_scenarios_slow"], exp["sweeps"]["n_scenarios_slow"] = args.slow_scenarios
    only = None if args.laws is None else {int(i) for i in args.laws.split(",")}
    tic = time.perf_counter()
    log = lambda text: print(f"[{time.perf_counter() - tic:7.1f} s] {text}", flush=True)
    board = experiment(exp, args.out, log, set() if args.partial else only, args.partial)
    if board is not None:
        log(f"done: {args.out}/leaderboard.md")


if __name__ == "__main__":
    main()
