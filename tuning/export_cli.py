"""Deprecated: the ROS 2 parameters file moved to :mod:`diffwmr_tuning.export`, the
``export`` subcommand to ``diffwmr_cli.commands.export``. These names still work, with a
DeprecationWarning, for one release."""

from diffwmr._deprecated import moved

MOVED = {
    **dict.fromkeys(
        ("NODE", "PARAMETER", "YAML11_WORDS", "read_gains", "parameters", "ros_params"),
        "diffwmr_tuning.export",
    ),
    "configure": "diffwmr_cli.commands.export",
    "main": "diffwmr_cli.commands.export:run",
}
__getattr__ = moved(__name__, MOVED)
