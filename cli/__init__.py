"""The ``diffwmr`` command line: the console script (:func:`entry`) and every subcommand,
one module each in :mod:`diffwmr_cli.commands` (``example``, ``montecarlo``, ``tune``,
``identify``, ``export``), each a thin layer that parses flags and calls the library.

Installed as ``diffwmr_cli`` (the repository's ``cli/`` folder; ``python -m diffwmr_cli``
runs it). It sits above both libraries — cli → diffwmr_tuning → diffwmr — so that diffwmr
never imports the tuning package. Bad input gives one clear line on stderr and exit code 2.

A new subcommand is one module in ``cli/commands/`` (its file name is the command's name)
with ``HELP``, ``configure(parser)`` and ``run(args)``; copy ``cli/commands/export.py``.
"""

from .app import build_parser, entry, main

__all__ = ["build_parser", "entry", "main"]
