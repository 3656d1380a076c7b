"""Deprecated: what ``diffwmr identify`` writes moved to :mod:`diffwmr.identify.report`,
its demo to :mod:`diffwmr.identify.demo`, the subcommand to ``diffwmr_cli.commands.identify``.
These names still work, with a DeprecationWarning, for one release."""

from diffwmr._deprecated import moved

MOVED = {
    **dict.fromkeys(("write", "quality", "plot", "format_table"), "diffwmr.identify.report"),
    "configure": "diffwmr_cli.commands.identify",
    "main": "diffwmr_cli.commands.identify:run",
    **dict.fromkeys(("POOR_FIT_EXIT", "FILES", "MAX_DELAY"), "diffwmr_cli.commands.identify"),
}
__getattr__ = moved(__name__, MOVED, rest="diffwmr.identify.demo")
