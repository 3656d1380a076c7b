"""Automatic gain tuning on top of diffwmr (diffwmr never imports it). Installed as
``diffwmr_tuning``; in a clone of the repository it is also importable as ``tuning``.

Modules: :mod:`~diffwmr_tuning.parametrize` (free gains, bounds, pole designs),
:mod:`~diffwmr_tuning.objectives` (scenario-batched costs, CVaR, the lexicographic divergence
score), :mod:`~diffwmr_tuning.pso` (particle swarm, init/ask/tell),
:mod:`~diffwmr_tuning.gradient` (optax), and a run's pieces: :mod:`~diffwmr_tuning.config`,
:mod:`~diffwmr_tuning.problem`, :mod:`~diffwmr_tuning.loop`,
:mod:`~diffwmr_tuning.checkpoint`, :mod:`~diffwmr_tuning.report`, :mod:`~diffwmr_tuning.run`
(``diffwmr tune``, whose command line is ``diffwmr_cli.commands.tune``), and
:mod:`~diffwmr_tuning.export` (a result's gains as ROS 2 parameters).

Example:
    >>> import diffwmr_tuning as tuning
    >>> result = tuning.tune(tuning.load_config(preset="quick"), "runs/quick")
    >>> print(tuning.format_table(result))
"""

from .gradient import GradientSettings
from .objectives import Objective
from .parametrize import Free
from .pso import PSOParams
from .run import format_table, load_config, tune

__all__ = [
    "Free",
    "GradientSettings",
    "Objective",
    "PSOParams",
    "format_table",
    "load_config",
    "tune",
]
