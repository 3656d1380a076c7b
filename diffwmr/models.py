"""Kinematic models of the book's chapter 2: differential drive (2.2) and Ackermann (2.19).

A model is a NamedTuple of physical parameters with pure methods, so its parameters can be
differentiated and vmapped (a batch of robots with different wheelbases in one call). The
class attribute ``command`` names the input the plant takes: ``"unicycle"`` for ``(v, ω)``,
``"ackermann"`` for ``(v, α)``. ``pose = "soa"`` says its methods take a pose and a command
in either layout of :mod:`diffwmr.layout` and answer in the layout given: (3,) and (2,)
arrays, or a :class:`~diffwmr.layout.Posture` and a :class:`~diffwmr.layout.Command` of
scalars (the rollout's hot path).

A robot built differently from its nominal model (unequal wheels, another track width,
a steering offset) is one of these models with its optional fields set: a
:class:`DiffDrive`'s ``r_right``/``r_left`` (inside a :class:`WheelMismatch`, which turns the
nominal model's commands into the plant's motion; ``simulate(plant, …,
controller_model=nominal)`` builds it, :func:`commanded`), an :class:`Ackermann`'s
``speed_scale``, ``steer_gain``, ``steer_offset``. An optional field left ``None`` is absent
from the pytree. Every field's physical range: :data:`diffwmr.validation.PARAMETER_RANGES`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp

from diffwmr._math import arctan, safe_div, sincos, tan
from diffwmr.layout import command_like, posture_like

_STILL = 1e-6  # |v| below which a car cannot turn: the steering for a yaw rate is set to 0


class DiffDrive(NamedTuple):
    """Differential drive (book eq. 2.2): ``ẋ = v cos φ``, ``ẏ = v sin φ``, ``φ̇ = ω``.

    The kinematics depend only on the body velocity; the wheel radii matter where wheel
    rates become motion (:meth:`from_wheel_rates`, :class:`WheelMismatch`).

    Attributes:
        L: track width, distance between the wheels (m).
        r: wheel radius (m), of both wheels unless ``r_right``/``r_left`` are set.
        r_right, r_left: radii of the right and left wheel (m); ``None``: ``r``. Unequal
            radii are UMBmark's wheel-diameter error ``E_d = r_right / r_left`` (Borenstein
            & Feng 1996).
    """

    L: float = 0.2
    r: float = 0.03
    r_right: float | None = None
    r_left: float | None = None

    command = "unicycle"
    pose = "soa"

    @property
    def radii(self):
        """``(r_right, r_left)`` (m), ``r`` where unset."""
        return (
            self.r if self.r_right is None else self.r_right,
            self.r if self.r_left is None else self.r_left,
        )

    def derivative(self, q, u):
        """Pose derivative. ``q``: (3,) pose (m, m, rad); ``u``: (2,) ``(v, ω)`` (m/s, rad/s)."""
        s, c = sincos(q[2])
        return posture_like(q, u[0] * c, u[0] * s, u[1])

    def velocity(self, u):
        """The body's ``(v, ω)`` (m/s, rad/s) under the input ``u``: ``u`` itself."""
        return u[0], u[1]

    def wheel_speeds(self, v, omega):
        """Rim speeds ``(v_R, v_L) = v ± ωL/2`` (m/s); divide by ``r`` for wheel rates."""
        return v + 0.5 * omega * self.L, v - 0.5 * omega * self.L

    def from_wheel_speeds(self, v_right, v_left):
        """``(v, ω) = ((v_R + v_L)/2, (v_R − v_L)/L)`` (book 2.2)."""
        return 0.5 * (v_right + v_left), (v_right - v_left) / self.L

    def wheel_rates(self, v, omega):
        """Wheel angular speeds ``(ω_R, ω_L) = ((v ± ωL/2) / r_{R,L})`` (rad/s) for ``(v, ω)``."""
        v_right, v_left = self.wheel_speeds(v, omega)
        r_right, r_left = self.radii
        return v_right / r_right, v_left / r_left

    def from_wheel_rates(self, w_right, w_left):
        """``(v, ω)`` of wheel angular speeds (rad/s): rim speeds ``r_{R,L} ω_{R,L}`` (book 2.2)."""
        r_right, r_left = self.radii
        return self.from_wheel_speeds(r_right * w_right, r_left * w_left)

    def from_unicycle(self, u):
        """The command this plant takes for a unicycle command ``(v, ω)``: itself."""
        return u

    def limit(self, u):
        """Physical input limits of the plant (none for the kinematic differential drive)."""
        return u


class WheelMismatch(NamedTuple):
    """A differential drive built differently from the controller's model (book 2.2).

    The command ``(v, ω)`` is turned into wheel rates with the ``nominal`` model (its track
    width and radii), and the ``plant``'s wheels turn those rates into its motion:
    ``ω_{R,L} = (v ± ω L_n/2) / r_{n}``, ``(v_p, ω_p) = ((r_R ω_R + r_L ω_L)/2,
    (r_R ω_R − r_L ω_L)/L_p)``.
    """

    nominal: DiffDrive
    plant: DiffDrive

    command = "unicycle"
    pose = "soa"

    def derivative(self, q, u):
        """Pose derivative of the plant for the commanded ``u`` (2,) ``(v, ω)``."""
        return self.plant.derivative(q, command_like(u, *self.velocity(u)))

    def velocity(self, u):
        """The plant's ``(v, ω)`` (m/s, rad/s) for the commanded ``u``, through the wheels."""
        return self.plant.from_wheel_rates(*self.nominal.wheel_rates(u[0], u[1]))

    def from_unicycle(self, u):
        return u

    def limit(self, u):
        return self.plant.limit(u)


def commanded(plant, controller_model):
    """The plant as a controller believing in ``controller_model`` drives it.

    A differential drive's command ``(v, ω)`` becomes wheel rates by the controller's model
    (its track width and radii) and motion by the plant's wheels: a :class:`WheelMismatch`
    (a :class:`WheelMismatch` controller model converts with its ``nominal``). ``None``, a
    car, or a plant that is already a :class:`WheelMismatch` (its own ``nominal`` converts):
    the plant itself. A car's conversion ``(v, ω) → (v, α)`` is the controller model's
    :meth:`Ackermann.from_unicycle`.
    """
    if isinstance(controller_model, WheelMismatch):
        controller_model = controller_model.nominal
    if isinstance(plant, DiffDrive) and isinstance(controller_model, DiffDrive):
        return WheelMismatch(controller_model, plant)
    return plant


class Ackermann(NamedTuple):
    """Rear-wheel bicycle (book eq. 2.19): ``ẋ = v cos φ``, ``ẏ = v sin φ``, ``φ̇ = (v/d) tan α``.

    Attributes:
        d: axle distance, the wheelbase (m).
        alpha_max: steering limit ``|α| ≤ alpha_max`` (rad) on the command, applied by
            :meth:`limit`.
        speed_scale: the car moves at ``speed_scale · v`` for the command ``v`` (wheel slip,
            a wrong wheel radius); ``None``: 1.
        steer_gain, steer_offset: the wheels steer to ``steer_gain · α + steer_offset``
            (rad) for the command ``α``; ``None``: 1 and 0.
    """

    d: float = 0.1
    alpha_max: float = math.pi / 4
    speed_scale: float | None = None
    steer_gain: float | None = None
    steer_offset: float | None = None

    command = "ackermann"
    pose = "soa"

    def derivative(self, q, u):
        """Pose derivative. ``q``: (3,) pose; ``u``: (2,) ``(v, α)`` (m/s, rad)."""
        v, omega = self.velocity(u)
        s, c = sincos(q[2])
        return posture_like(q, v * c, v * s, omega)

    def velocity(self, u):
        """The car's ``(v, ω)`` (m/s, rad/s) for the input ``(v, α)``, with its
        ``speed_scale``, ``steer_gain`` and ``steer_offset``: ``ω = (v/d) tan α``."""
        v, alpha = u[0], u[1]
        if self.speed_scale is not None:
            v = self.speed_scale * v
        if self.steer_gain is not None:
            alpha = self.steer_gain * alpha
        if self.steer_offset is not None:
            alpha = alpha + self.steer_offset
        return v, v / self.d * tan(alpha)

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
        return command_like(u, u[0], self.steering(u[0], u[1]))

    def limit(self, u):
        """Clip the steering angle to ``±alpha_max``."""
        return command_like(u, u[0], jnp.clip(u[1], -self.alpha_max, self.alpha_max))


MODELS = {"diff_drive": DiffDrive, "ackermann": Ackermann}
