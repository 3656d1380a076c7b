"""The subcommands of ``diffwmr``, one module each (:mod:`diffwmr_cli.app`)."""
