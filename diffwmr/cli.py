"""Deprecated: the ``diffwmr`` command line moved to the ``diffwmr_cli`` package (the
repository's ``cli/``), which sits above diffwmr and diffwmr_tuning. These names still work,
with a DeprecationWarning, for one release."""

from diffwmr._deprecated import moved

MOVED = {
    "main": "diffwmr_cli.app",
    "build_parser": "diffwmr_cli.app",
    "check_out": "diffwmr_cli.common",
    "describe_conditions": "diffwmr_cli.common",
    "describe_comparison": "diffwmr_cli.commands.montecarlo",
    "MONTECARLO_FILES": "diffwmr_cli.commands.montecarlo:FILES",
    "run_example": "diffwmr_cli.commands.example:run",
    "run_montecarlo": "diffwmr_cli.commands.montecarlo:run",
}
__getattr__ = moved(__name__, MOVED)
