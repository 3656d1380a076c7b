"""Control laws of the book's chapter 3; each a factory returning a :class:`Controller`.

``REGISTRY`` maps a law's name to its factory; ``make(name, **config)`` builds one.
"""

from diffwmr.controllers import feedforward as _feedforward  # noqa: F401  (registers)
from diffwmr.controllers import fuzzy as _fuzzy  # noqa: F401  (registers)
from diffwmr.controllers import mpc as _mpc  # noqa: F401  (registers)
from diffwmr.controllers import orientation as _orientation  # noqa: F401  (registers)
from diffwmr.controllers import path as _path  # noqa: F401  (registers)
from diffwmr.controllers import pose as _pose  # noqa: F401  (registers)
from diffwmr.controllers import pso_control as _pso_control  # noqa: F401  (registers)
from diffwmr.controllers import residual as _residual  # noqa: F401  (registers)
from diffwmr.controllers import tracking as _tracking  # noqa: F401  (registers)
from diffwmr.controllers import visual as _visual  # noqa: F401  (registers)
from diffwmr.controllers.base import (
    REGISTRY,
    Controller,
    NoState,
    heading_error_cos,
    make,
    register,
    robot_frame_error,
)

__all__ = [
    "REGISTRY",
    "Controller",
    "NoState",
    "heading_error_cos",
    "make",
    "register",
    "robot_frame_error",
]
