"""The ``diffwmr`` command. Bad input gives one clear line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

COMMANDS = {}


def command(name, help):
    """Register ``fn(args)`` as subcommand ``name``; ``fn.configure(parser)`` adds its flags."""

    def wrap(fn):
        COMMANDS[name] = (fn, help)
        return fn

    return wrap


def _example_configure(p):
    p.add_argument("num", help="the book's example number, e.g. 3.9")
    p.add_argument("--out", default="out", help="output directory (default: out)")


@command("example", "reproduce one of the book's worked examples: NPZ + PNG")
def run_example(args):
    import numpy as np

    from diffwmr import book
    from diffwmr.plot import plot_rollout

    setup = book.example(args.num)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rollout = setup.run()
    stem = f"example_{args.num}"
    np.savez(
        out / f"{stem}.npz",
        t=np.asarray(rollout.t),
        q=np.asarray(rollout.q),
        u=np.asarray(rollout.u),
    )
    names = (
        ("v [m/s]", "α [rad]") if setup.model.command == "ackermann" else ("v [m/s]", "ω [rad/s]")
    )
    plot_rollout(
        rollout,
        setup.reference,
        title=f"Example {args.num}: {setup.title}",
        command_names=names,
        path=out / f"{stem}.png",
    )
    q_end = np.asarray(rollout.q[-1])
    print(
        f"Example {args.num} ({setup.title}): {setup.steps} steps of {setup.dt} s, "
        f"final pose ({q_end[0]:.4f}, {q_end[1]:.4f}, {q_end[2]:.4f})"
    )
    print(f"wrote {out / (stem + '.npz')} and {out / (stem + '.png')}")


run_example.configure = _example_configure


def build_parser():
    parser = argparse.ArgumentParser(
        prog="diffwmr",
        description="Differentiable wheeled-mobile-robot simulation, control and gain tuning "
        "(Wheeled Mobile Robotics, chapter 3).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (fn, help) in COMMANDS.items():
        p = sub.add_parser(name, help=help, description=help)
        fn.configure(p)
        p.set_defaults(func=fn)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, TypeError, FileNotFoundError) as err:
        print(f"diffwmr {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
