"""``diffwmr identify``: fit the plant to logged runs (:func:`diffwmr.identify.fit`),
write ``model.json`` and ``fit.png``; ``--demo`` simulates its own logs and fits them."""

from __future__ import annotations

import sys
import warnings

import jax

from diffwmr import identified
from diffwmr.files import lock
from diffwmr.identify import bags, demo, fitting, report, windows

from ..common import check_out, remove, seed

HELP = "fit the plant to logged runs: wheel radii, track width, actuator lag and delay"
POOR_FIT_EXIT = 3  # the exit status of a failed fit (bad input: 2)
FILES = ("model.json", "fit.png", "logs")
"""What identify writes into --out: ``--force`` removes them before a new fit (a failed fit
then leaves no earlier model.json behind to be mistaken for its result)."""
MAX_DELAY = 20
"""The longest ``--max-delay`` (steps: a second at 20 Hz). Every delay searched is a fit: the
demo's three logs take 21 s with the default 5 and 94 s with 20 on two shared cores."""


def configure(parser):
    parser.add_argument(
        "--log",
        action="append",
        default=[],
        metavar="FILE",
        help="a logged run (CSV, NPZ or a ROS bag); repeat for several",
    )
    bags.add_flags(parser)
    parser.add_argument("--model", default="diff_drive", choices=sorted(identified.PARAMETERS))
    parser.add_argument(
        "--free", default=None, help="comma list of parameters to fit (default: all, and pose)"
    )
    parser.add_argument(
        "--nominal",
        default="",
        help="nominal model fields, e.g. L=0.2,r=0.03 (default: the model's)",
    )
    parser.add_argument(
        "--max-delay", type=int, default=5, help="longest delay searched (samples; default 5)"
    )
    parser.add_argument(
        "--window",
        type=float,
        default=windows.DEFAULT_WINDOW,
        metavar="S",
        help="fit long logs in windows of about S seconds, each from its own start pose "
        f"(default {windows.DEFAULT_WINDOW:g}; 0: one window a log)",
    )
    parser.add_argument(
        "--wheel-speed-max",
        type=float,
        default=None,
        metavar="W",
        help="the wheels' top speed (rad/s): commands beyond it are reported; kept in model.json",
    )
    parser.add_argument(
        "--lag",
        default="continuous",
        choices=identified.LAGS,
        help="the lag's model: 'continuous' (the physical time constant, default) or "
        "'discrete' (the simulator's filter, updated once per sample)",
    )
    parser.add_argument(
        "--accept-poor-fit",
        action="store_true",
        help="write model.json even when the fit failed (it says why); otherwise exit 3",
    )
    parser.add_argument("--demo", action="store_true", help="simulate logs and fit them")
    parser.add_argument("--out", required=True, metavar="DIR")
    parser.add_argument(
        "--force", action="store_true", help="write into an --out that holds another run's files"
    )
    parser.add_argument("--seed", type=seed, default=0)


def _pairs(text, what):
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        key, sep, value = item.partition("=")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ValueError(f"{what} must be name=value pairs separated by commas, got {item!r}")
    return out


def run(args):
    """Fit (or ``--demo``) and print the table; ``--out`` and the bounds are checked, and
    ``--out`` locked, before any work."""
    if not 0 <= args.max_delay <= MAX_DELAY:
        raise ValueError(f"--max-delay must be in [0, {MAX_DELAY}] steps, got {args.max_delay}")
    if not (args.window >= 0 and args.window < float("inf")):
        raise ValueError(f"--window must be a duration ≥ 0 (s; 0: no windows), got {args.window}")
    w = args.wheel_speed_max
    if w is not None and not (0 < w < float("inf")):
        raise ValueError(f"--wheel-speed-max must be a finite speed > 0 (rad/s), got {w}")
    check_out(args.out, FILES, args.force)
    with lock(args.out):
        if args.force:
            remove(args.out, FILES)
        return _main(args)


def _main(args):
    jax.config.update("jax_enable_x64", True)
    if args.demo:
        if args.log:
            raise ValueError("--demo simulates its own logs: give no --log")
        demo.demo(args.out, args.seed)
        return 0
    if not args.log:
        raise ValueError("give at least one --log FILE (or --demo)")
    given = _pairs(args.nominal, "--nominal")
    nominal = identified.nominal_model(args.model, given)
    fields = [(k, getattr(nominal, k)) for k in nominal._fields]
    shown = ", ".join(f"{k}={v:g}" for k, v in fields if isinstance(v, (int, float)))
    origin = "--nominal" if given else "the model's default: --nominal L=…,r=… gives yours"
    print(f"nominal {args.model}: {shown} ({origin})")
    free = None if args.free is None else tuple(s.strip() for s in args.free.split(",") if s)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        logs = bags.read_logs(args.log, args.model, nominal, args)
    read = [str(w.message) for w in caught]
    fit = fitting.fit(
        logs,
        args.model,
        nominal,
        free,
        max_delay=args.max_delay,
        lag=args.lag,
        window=args.window or None,
        wheel_speed_max=args.wheel_speed_max,
    )
    if not given and args.model == "diff_drive":
        read.append(
            "no --nominal: the radii and the track width are fitted relative to the nominal "
            f"model the (v, ω) commands are turned into wheel speeds with, here the default "
            f"({shown}); with another robot's they come out as these defaults, physically "
            "wrong, with a small σ: give --nominal L=…,r=… (your controller's model)"
        )
    fit = fit._replace(warnings=[*read, *fit.warnings])
    print(report.format_table(fit))
    for warning in fit.warnings:
        print(f"warning: {warning}")
    for failure in fit.failures:
        print(f"diffwmr identify: poor fit: {failure}", file=sys.stderr)
    if fit.failures and not args.accept_poor_fit:
        print(
            "diffwmr identify: no model.json written (--accept-poor-fit writes it anyway)",
            file=sys.stderr,
        )
        return POOR_FIT_EXIT
    report.write(fit, logs, args.out)
    return 0
