"""Monte Carlo robustness studies: one call from a set-up, a scenario distribution and gains
to per-scenario metrics and their statistics — on one device, or sharded across many.

Modules: :mod:`~diffwmr.montecarlo.study` (the engine: :func:`run`, :func:`compare`,
:class:`Study`), :mod:`~diffwmr.montecarlo.resume` (per-chunk checkpoints, resume),
:mod:`~diffwmr.montecarlo.stats` (Wilson and quantile intervals, summaries,
the paired comparison), :mod:`~diffwmr.montecarlo.plots` (``fan.png``, ``metrics.png``) and
:mod:`~diffwmr.montecarlo.config` (TOML study configs and presets).

Example:
    >>> from diffwmr import book, montecarlo
    >>> from diffwmr.scenarios import ScenarioSpec
    >>> spec = ScenarioSpec(q0_box=(0.1, 0.1, 0.3), measurement_std=(0.005, 0.005, 0.01))
    >>> result = montecarlo.run(book.example("3.9"), spec, n=10_000, seed=0)
    >>> result.summary()["success_rate"], result.failures[:5]
"""

import warnings

from diffwmr.metrics import cvar
from diffwmr.montecarlo.config import (
    PRESETS,
    SCHEMA,
    StudyConfig,
    load_config,
    load_gains,
    study_from_config,
    validate_config,
)
from diffwmr.montecarlo.plots import plot_studies, plot_study
from diffwmr.montecarlo.stats import (
    describe,
    format_success,
    headline,
    paired_comparison,
    quantile_ci,
    regressions,
    significance,
    significant_regression,
    summarize,
    wilson,
)
from diffwmr.montecarlo.study import METRICS, Result, Study, compare, rollouts, run


def controller_name(controller, dt=None):
    """Deprecated: the registry name is ``controller.name``."""
    del dt
    warnings.warn(
        "montecarlo.controller_name is deprecated: use controller.name",
        DeprecationWarning,
        stacklevel=2,
    )
    return controller.name


__all__ = [
    "METRICS",
    "PRESETS",
    "SCHEMA",
    "Result",
    "Study",
    "StudyConfig",
    "compare",
    "controller_name",
    "cvar",
    "describe",
    "format_success",
    "headline",
    "load_config",
    "load_gains",
    "paired_comparison",
    "plot_studies",
    "plot_study",
    "quantile_ci",
    "regressions",
    "significance",
    "significant_regression",
    "rollouts",
    "run",
    "significance",
    "study_from_config",
    "summarize",
    "validate_config",
    "wilson",
]
