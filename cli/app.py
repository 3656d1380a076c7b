"""The ``diffwmr`` parser: every module of :mod:`diffwmr_cli.commands` is a subcommand of its
name (``HELP``, ``configure(parser)``, ``run(args)``), found on disk, so adding one is adding
its file. Usage errors and bad input give one line on stderr and exit code 2; SIGTERM stops a
command as Ctrl-C does (a tune or a study checkpoints, then exit 130)."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import pkgutil
import signal
import sys
import threading

from . import commands as _commands

DESCRIPTION = (
    "Differentiable wheeled-mobile-robot simulation, control and gain tuning "
    "(Wheeled Mobile Robotics, chapter 3)."
)


LISTED_FIRST = ("example", "montecarlo", "tune", "identify", "export")
"""The order ``diffwmr --help`` has always listed these in; any other subcommand follows,
by name."""


def subcommands():
    """``{name: module}`` of every subcommand, in :data:`LISTED_FIRST` order, then by name."""
    names = sorted(m.name for m in pkgutil.iter_modules(_commands.__path__))
    first = [n for n in LISTED_FIRST if n in names]
    names = first + [n for n in names if n not in first]
    return {n: importlib.import_module(f"{_commands.__name__}.{n}") for n in names}


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (and exit code 2), like every other bad input."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser():
    parser = _Parser(prog="diffwmr", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in subcommands().items():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.configure(p)
        p.set_defaults(func=module.run)
    return parser


def main(argv=None):
    """Run the command line ``argv`` (default: ``sys.argv[1:]``); returns the exit status:
    0, 2 for bad input (one line on stderr), 130 when interrupted (Ctrl-C, SIGTERM), or the
    command's own (identify's poor fit: 3)."""
    args = build_parser().parse_args(argv)
    try:
        with _terminate_as_interrupt():
            code = args.func(args)
    except (ValueError, TypeError, OSError) as err:
        message = " ".join(str(err).splitlines())  # one line, whatever the message holds
        print(f"diffwmr {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a command with nothing to save (tune and montecarlo save first)
        print(f"diffwmr {args.command}: interrupted", file=sys.stderr)
        return 130
    return code or 0


@contextlib.contextmanager
def _terminate_as_interrupt():
    """SIGTERM (what ``kill`` and a job scheduler send) handled as Ctrl-C while a command
    runs: a tune or a study checkpoints and exits 130, as it does on SIGINT. (Only in the
    main thread, where Python delivers signals; the previous handler is put back.)"""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


def entry():
    """The ``diffwmr`` console script: every CPU core in use and the persistent compilation
    cache on (:mod:`diffwmr._xla`), then the command line."""
    from diffwmr import _xla

    _xla.use_every_core()
    _xla.use_compilation_cache()
    sys.exit(main())
