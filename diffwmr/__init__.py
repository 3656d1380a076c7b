"""diffwmr: differentiable, jitted, vmapped wheeled-mobile-robot simulation and control
(*Wheeled Mobile Robotics*, Klančar et al., 2017, chapter 3)."""

from diffwmr import controllers, references
from diffwmr._math import wrap_angle
from diffwmr.actuators import Actuator
from diffwmr.controllers import REGISTRY, Controller
from diffwmr.models import Ackermann, DiffDrive
from diffwmr.simulate import Noise, Rollout, Setup, Summary, simulate
from diffwmr.velocity_profile import VelocityProfile, optimal_velocity_profile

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
    "simulate",
    "wrap_angle",
]
__version__ = "0.1.0"
