"""The ``diffwmr`` command. Bad input gives one clear line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from diffwmr import _xla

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
    from diffwmr.simulate import Rollout

    setup = book.example(args.num)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rollout = setup.run()
    stem = f"example_{args.num}"
    if not isinstance(rollout, Rollout):  # a planning example (3.17): a velocity profile
        from diffwmr.velocity_profile import save_profile

        npz, png = save_profile(rollout, out, stem, title=f"Example {args.num}: {setup.title}")
        print(
            f"Example {args.num} ({setup.title}): {len(rollout.u)} points, "
            f"total time {float(rollout.total_time):.4f} s"
        )
        print(f"wrote {npz} and {png}")
        return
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


def _montecarlo_configure(p):
    from diffwmr.montecarlo import PRESETS

    source = p.add_mutually_exclusive_group()
    source.add_argument(
        "--config", help="TOML study config (sections study, scenarios, actuator, criteria)"
    )
    source.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="a built-in study (default: 'default', 100 000 scenarios of Example 3.9)",
    )
    p.add_argument("--gains", help='tuning result JSON {"controller": name, "gains": {...}}')
    p.add_argument("--n", type=int, help="number of scenarios (overrides the config)")
    p.add_argument("--seed", type=int, help="seed (overrides the config)")
    p.add_argument("--out", default="out/montecarlo", help="output directory")
    p.add_argument("--no-plots", action="store_true", help="skip fan.png and metrics.png")


@command("montecarlo", "Monte Carlo robustness study: summary.json, metrics.npz, plots")
def run_montecarlo(args):
    import json

    import jax
    import numpy as np

    from diffwmr import montecarlo as mc

    config = mc.load_config(args.config) if args.config else mc.PRESETS[args.preset or "default"]
    study = mc.study_from_config(config)
    for flag in ("n", "seed"):
        if getattr(args, flag) is not None:
            study = study._replace(**{flag: getattr(args, flag)})
    gains = mc.load_gains(args.gains, study) if args.gains else study.setup.gains
    result = mc.run(
        study.setup,
        study.spec,
        n=study.n,
        seed=study.seed,
        gains=gains,
        criteria=study.criteria,
        chunk_size=study.chunk_size,
        progress=True,
    )
    if jax.process_index() != 0:
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "setup": study.setup.name,
        "controller": study.controller_name,
        "gains": {k: float(v) for k, v in gains._asdict().items()},
        "devices": jax.device_count(),
        "seconds": result.seconds,
    } | result.summary()
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    np.savez(
        out / "metrics.npz",
        index=np.arange(result.n_scenarios),
        success=result.success,
        diverged=result.diverged,
        **result.metrics,
    )
    if not args.no_plots:
        mc.plot_study(result, study.setup, study.spec, out, gains=gains)
    lo, hi = summary["success_ci"]
    print(
        f"{result.n_scenarios} scenarios of {study.setup.name} ({study.controller_name}) in "
        f"{result.seconds:.1f} s on {jax.device_count()} device(s): success "
        f"{summary['success_rate']:.2%} [{lo:.2%}, {hi:.2%}], {summary['n_failures']} failures "
        f"({summary['n_diverged']} diverged); wrote {out}"
    )


run_montecarlo.configure = _montecarlo_configure


def _tune_configure(p):
    source = p.add_mutually_exclusive_group()
    source.add_argument("--config", help="TOML config file (see tuning.run)")
    source.add_argument("--preset", help="built-in config: default (about a minute) or quick")
    p.add_argument("--out", required=True, help="results directory")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from DIR/checkpoint.npz (with no --config/--preset: DIR/config.json)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


@command("tune", "tune a controller's gains over many scenarios: swarm and/or gradient")
def run_tune(args):
    import json

    from tuning import run  # lazily: diffwmr never imports tuning at module level

    saved = Path(args.out) / "config.json"
    if args.resume and args.config is None and args.preset is None and saved.exists():
        try:
            config = run.resolve(json.loads(saved.read_text()))
        except json.JSONDecodeError as err:
            raise ValueError(
                f"{saved} is corrupt ({err}); resume with --config or --preset"
            ) from None
    else:
        config = run.load_config(args.config, args.preset)
    try:
        result = run.tune(config, args.out, resume=args.resume, progress=not args.no_progress)
    except KeyboardInterrupt:
        print(
            f"interrupted: checkpoint saved in {args.out}; continue with --resume",
            file=sys.stderr,
        )
        raise SystemExit(130) from None
    print(f"{result['controller']} on example {result['example']} ({result['method']}):")
    print(run.format_table(result))
    print(f"wrote {args.out}/result.json, convergence.png and trajectories.png")


run_tune.configure = _tune_configure


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (and exit code 2), like every other bad input."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser():
    parser = _Parser(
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
    except (ValueError, TypeError, OSError) as err:
        message = " ".join(str(err).splitlines())  # one line, whatever the message holds
        print(f"diffwmr {args.command}: error: {message}", file=sys.stderr)
        return 2
    return 0


def entry():
    """The ``diffwmr`` command: every CPU core in use (one XLA:CPU device each, see
    :func:`diffwmr._xla.use_every_core`), then :func:`main`."""
    _xla.use_every_core()
    sys.exit(main())


if __name__ == "__main__":
    entry()
