"""``python -m diffwmr_cli ARGS``: the ``diffwmr`` console script."""

from .app import entry

entry()
