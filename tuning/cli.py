"""Deprecated: the ``diffwmr`` console script and the ``tune``, ``identify`` and ``export``
subcommands moved to the ``diffwmr_cli`` package (the repository's ``cli/``). These names,
and ``python -m diffwmr_tuning.cli``, still work, with a DeprecationWarning, for one
release."""

from diffwmr._deprecated import moved

MOVED = {
    "main": "diffwmr_cli.app",
    "entry": "diffwmr_cli.app",
    "TUNE_FILES": "diffwmr_cli.commands.tune:FILES",
    "run_tune": "diffwmr_cli.commands.tune:run",
    "run_identify": "diffwmr_cli.commands.identify:run",
    "run_export": "diffwmr_cli.commands.export:run",
}
__getattr__ = moved("diffwmr_tuning.cli", MOVED)  # (its name, under python -m too)

if __name__ == "__main__":
    __getattr__("entry")()
