"""Kinematic models of the book's chapter 2: differential drive (2.2) and Ackermann (2.19).

A model is a NamedTuple of physical parameters with pure methods, so its parameters can be
differentiated and vmapped (a batch of robots with different wheelbases in one call). The
class attribute ``command`` names the input the plant takes: ``"unicycle"`` for ``(v, ω)``,
``"ackermann"`` for ``(v, α)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from diffwmr._math import arctan, safe_div, sincos, tan

_STILL = 1e-6  # |v| below which a car cannot turn: the steering for a yaw rate is set to 0


class DiffDrive(NamedTuple):
    """Differential drive (book eq. 2.2): ``ẋ = v cos φ``, ``ẏ = v sin φ``, ``φ̇ = ω``.

    Attributes:
        L: track width, distance between the wheels (m).
        r: wheel radius (m).
    """

    L: float = 0.2
    r: float = 0.03

    command = "unicycle"

    def derivative(self, q, u):
        """Pose derivative. ``q``: (3,) pose (m, m, rad); ``u``: (2,) ``(v, ω)`` (m/s, rad/s)."""
        s, c = sincos(q[2])
        return jnp.stack([u[0] * c, u[0] * s, u[1]])

    def wheel_speeds(self, v, omega):
        """Rim speeds ``(v_R, v_L) = v ± ωL/2`` (m/s); divide by ``r`` for wheel rates."""
        return v + 0.5 * omega * self.L, v - 0.5 * omega * self.L

    def from_wheel_speeds(self, v_right, v_left):
        """``(v, ω) = ((v_R + v_L)/2, (v_R − v_L)/L)`` (book 2.2)."""
        return 0.5 * (v_right + v_left), (v_right - v_left) / self.L

    def from_unicycle(self, u):
        """The command this plant takes for a unicycle command ``(v, ω)``: itself."""
        return u

    def limit(self, u):
        """Physical input limits of the plant (none for the kinematic differential drive)."""
        return u


class Ackermann(NamedTuple):
    """Rear-wheel bicycle (book eq. 2.19): ``ẋ = v cos φ``, ``ẏ = v sin φ``, ``φ̇ = (v/d) tan α``.

    Attributes:
        d: axle distance, the wheelbase (m).
        alpha_max: steering limit ``|α| ≤ alpha_max`` (rad), applied by :meth:`limit`.
    """

    d: float = 0.1
    alpha_max: float = math.pi / 4

    command = "ackermann"

    def derivative(self, q, u):
        """Pose derivative. ``q``: (3,) pose; ``u``: (2,) ``(v, α)`` (m/s, rad)."""
        v = u[0]
        s, c = sincos(q[2])
        return jnp.stack([v * c, v * s, v / self.d * tan(u[1])])

    def steering(self, v, omega):
        """Structural equivalence: the steering ``α = arctan(d ω / v)`` that gives yaw rate ω.

        At standstill (``|v| < 1e-6``) a car cannot turn and ``α = 0`` (finite gradient).
        """
        still = jnp.abs(v) < _STILL
        return jnp.where(still, 0.0, arctan(safe_div(self.d * omega, jnp.where(still, 1.0, v))))

    def yaw_rate(self, v, alpha):
        """``ω = (v/d) tan α``, the inverse of :meth:`steering`."""
        return v / self.d * tan(alpha)

    def from_unicycle(self, u):
        """``(v, ω) → (v, α)`` by structural equivalence."""
        return jnp.stack([u[0], self.steering(u[0], u[1])])

    def limit(self, u):
        """Clip the steering angle to ``±alpha_max``."""
        return jnp.stack([u[0], jnp.clip(u[1], -self.alpha_max, self.alpha_max)])


MODELS = {"diff_drive": DiffDrive, "ackermann": Ackermann}
