"""System identification of the differentiable model: fit the plant (wheel radii, track
width or wheelbase and steering, actuator lag and delay, initial poses) to a robot's logged
runs, and keep the fit as ``model.json`` (:mod:`diffwmr.identified` loads it as a plant).

Modules: :mod:`~diffwmr.identify.logs` (CSV and NPZ logs), :mod:`~diffwmr.identify.bags`
(ROS 1 and 2 bags: clocks, frames), :mod:`~diffwmr.identify.reading` (either),
:mod:`~diffwmr.identify.windows` (frame jumps, windows),
:mod:`~diffwmr.identify.openloop` (the replay: commands held from their times, a delay in
seconds, the lag), :mod:`~diffwmr.identify.solver` (Levenberg–Marquardt over the windows),
:mod:`~diffwmr.identify.fitting` (the fit), :mod:`~diffwmr.identify.residuals` (σ and the
residual tests), :mod:`~diffwmr.identify.diagnose` (explained motion, nominal, saturation),
:mod:`~diffwmr.identify.report` (model.json, fit.png, the table) and
:mod:`~diffwmr.identify.demo` (simulated logs from a known truth, against UMBmark).

Example:
    >>> from diffwmr import identify
    >>> fit = identify.fit([identify.read_log("run1.csv"), identify.read_log("run2.npz")])
    >>> print(identify.format_table(fit))
"""

from .fitting import Fit, fit, replay
from .logs import Log
from .reading import read_log
from .report import format_table, write

__all__ = ["Fit", "Log", "fit", "format_table", "read_log", "replay", "write"]
