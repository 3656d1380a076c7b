"""diffwmr: differentiable, jitted, vmapped wheeled-mobile-robot simulation and control
(*Wheeled Mobile Robotics*, Klančar et al., 2017, chapter 3)."""

from diffwmr import _xla

_xla.configure()  # before anything below can start JAX's backend

from diffwmr import controllers, references  # noqa: E402
from diffwmr._math import wrap_angle  # noqa: E402
from diffwmr._xla import use_every_core  # noqa: E402
from diffwmr.actuators import Actuator  # noqa: E402
from diffwmr.controllers import REGISTRY, Controller  # noqa: E402
from diffwmr.models import Ackermann, DiffDrive  # noqa: E402
from diffwmr.simulate import Noise, Rollout, Setup, Summary, simulate  # noqa: E402
from diffwmr.velocity_profile import VelocityProfile, optimal_velocity_profile  # noqa: E402

__all__ = [
    "REGISTRY",
    "Ackermann",
    "Actuator",
    "Controller",
    "DiffDrive",
    "Noise",
    "Rollout",
    "Setup",
    "Summary",
    "VelocityProfile",
    "controllers",
    "optimal_velocity_profile",
    "references",
    "running",
    "simulate",
    "use_every_core",
    "wrap_angle",
]
__version__ = "0.1.0"

# Every public submodule is reachable as an attribute (``diffwmr.book.example("3.9")``),
# imported on first use: the Monte Carlo engine, plots and configs cost nothing until then
# (``diffwmr.simulate`` is the function; its module is ``import diffwmr.simulate``).
SUBMODULES = (
    "actuators",
    "book",
    "bounded",
    "config",
    "controllers",
    "distributed",
    "falsify",
    "feasibility",
    "files",
    "identified",
    "identify",
    "integrators",
    "layout",
    "mapped",
    "metrics",
    "models",
    "montecarlo",
    "plant",
    "plot",
    "poles",
    "references",
    "running",
    "scenario_actuator",
    "scenario_fields",
    "scenarios",
    "schema",
    "user_reference",
    "validation",
    "velocity_profile",
)


def __getattr__(name):
    if name in SUBMODULES:
        import importlib

        return importlib.import_module(f"diffwmr.{name}")
    raise AttributeError(f"module 'diffwmr' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(SUBMODULES))
