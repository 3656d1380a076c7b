"""Trajectory tracking (book 3.3): the Lyapunov-based laws of Examples 3.9–3.12.

Every law works on the tracking error in the robot frame
``e = (e_x, e_y, e_φ)`` (:func:`~diffwmr.controllers.base.robot_frame_error`) against the
reference pose ``(x_r, y_r, φ_ref)`` and commands

    ``v = v_ref cos e_φ + K_x e_x``,   ``ω = ω_ref + (feedback)``.

The commands are unicycle-style ``(v, ω)``; on an Ackermann plant :func:`diffwmr.simulate`
turns them into ``α = arctan(d ω / v)`` and the plant clips ``|α| ≤ alpha_max``.

Gain schedules (factory argument ``schedule``):

- ``"scheduled"`` (the book's, default): design parameters ``ζ, g`` (:class:`TrackingGains`),
  ``K_x = K_φ = 2ζ √(ω_ref² + g v_ref²)`` and ``K_y = g v_ref`` evaluated at every step.
- ``"constant"`` (the book's alternative): constant ``K_x, K_y, K_φ``
  (:class:`ConstantTrackingGains`, book values 3, 30, 3) in place of the scheduled ones, i.e.
  ``g v_ref`` is replaced by ``K_y``. The Lyapunov guarantees below need ``K_y = g v_ref`` and
  hold only for the scheduled gains.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from diffwmr._math import safe_norm
from diffwmr.controllers.base import (
    Controller,
    check_positive,
    register,
    robot_frame_error,
    stateless_init,
)

SCHEDULES = ("scheduled", "constant")


class TrackingGains(NamedTuple):
    """Design parameters of the scheduled laws (Examples 3.9–3.11): damping ``zeta`` (-)
    and ``g`` (1/m²) in ``K_x = K_φ = 2ζ√(ω_ref² + g v_ref²)``, ``K_y = g v_ref``."""

    zeta: Any = 0.9
    g: Any = 85.0


class ConstantTrackingGains(NamedTuple):
    """Constant gains (the book's alternative): ``Kx`` (1/s), ``Ky`` (1/m·s), ``Kphi`` (1/s)."""

    Kx: Any = 3.0
    Ky: Any = 30.0
    Kphi: Any = 3.0


class Schedule(NamedTuple):
    """The gains of one step: ``Kx`` (1/s), ``Ky`` (1/(m·s)), ``Kphi`` (1/s)."""

    Kx: Any
    Ky: Any
    Kphi: Any


def gain_schedule(zeta, g, v_ref, omega_ref):
    """The book's schedule: ``K_x = K_φ = 2ζ√(ω_ref² + g v_ref²)``, ``K_y = g v_ref``.

    Finite in value and gradient where the reference stands still (``v_ref = ω_ref = 0``).
    """
    K = 2.0 * zeta * safe_norm(omega_ref, jnp.sqrt(g) * v_ref)
    return Schedule(K, g * v_ref, K)


def _schedule_of(schedule):
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if schedule == "scheduled":
        return lambda gains, ref: gain_schedule(gains.zeta, gains.g, ref.v, ref.omega)
    return lambda gains, ref: Schedule(gains.Kx, gains.Ky, gains.Kphi)


def _lyapunov_law(feedback, schedule, defaults, check):
    """A tracking law ``v = v_ref cos e_φ + K_x e_x``, ``ω = ω_ref + feedback(gains, e, K)``."""
    gains_at = _schedule_of(schedule)

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        e = robot_frame_error(q, ref.pose)
        K = gains_at(gains, ref)
        v = ref.v * jnp.cos(e[2]) + K.Kx * e[0]
        omega = ref.omega + feedback(gains, e, K)
        return jnp.stack([v, omega]), state

    return Controller(stateless_init, step, defaults[schedule], check=check[schedule])


def _check_scheduled(gains):
    check_positive(gains, "zeta", "g")


def _check_constant(gains):
    check_positive(gains, "Kx", "Ky", "Kphi")


_DEFAULTS = {"scheduled": TrackingGains(), "constant": ConstantTrackingGains()}
_CHECKS = {"scheduled": _check_scheduled, "constant": _check_constant}


def _linear_feedback(gains, e, K):
    return K.Ky * e[1] + K.Kphi * e[2]


@register("linear_tracking")
def linear_tracking(schedule="scheduled"):
    """Linear tracking law (book Example 3.9): ``ω = ω_ref + K_y e_y + K_φ e_φ``.

    Linearised about zero error with frozen ``v_ref, ω_ref`` the error poles are
    ``−2ζa`` and ``−ζa ± a√(ζ² − 1)``, ``a = √(ω_ref² + g v_ref²)``.
    """
    return _lyapunov_law(_linear_feedback, schedule, _DEFAULTS, _CHECKS)
