"""Automatic gain tuning on top of diffwmr (diffwmr never imports it).

Modules: :mod:`tuning.parametrize` (free gains, bounds, pole designs), :mod:`tuning.objectives`
(scenario-batched costs, CVaR, divergence penalty), :mod:`tuning.pso` (particle swarm,
init/ask/tell), :mod:`tuning.gradient` (optax), :mod:`tuning.run` (configs, results,
checkpoints; ``diffwmr tune``).

Example:
    >>> import tuning
    >>> result = tuning.tune(tuning.load_config(preset="quick"), "runs/quick")
    >>> print(tuning.format_table(result))
"""

from tuning.gradient import GradientSettings
from tuning.objectives import Objective
from tuning.parametrize import Free
from tuning.pso import PSOParams
from tuning.run import format_table, load_config, tune

__all__ = [
    "Free",
    "GradientSettings",
    "Objective",
    "PSOParams",
    "format_table",
    "load_config",
    "tune",
]
