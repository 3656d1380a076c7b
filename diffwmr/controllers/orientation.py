"""Orientation control and forward-motion control, the building blocks of book 3.2.1–3.2.2."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp

from diffwmr._math import safe_norm, wrap_angle
from diffwmr.controllers.base import (
    Controller,
    check_option_choice,
    check_option_flag,
    check_option_positive,
    register,
    stateless_init,
)
from diffwmr.layout import command_like
from diffwmr.validation import gain_check

DRIVES = ("diff", "ackermann")


def _check_drive(drive):
    check_option_choice("drive", drive, DRIVES)
    return "unicycle" if drive == "diff" else "ackermann"


def heading_error(phi_ref, phi, wrap_error=True):
    """``e_φ = φ_ref − φ`` (book 3.1), wrapped to ``[-π, π)`` unless ``wrap_error`` is False."""
    e = phi_ref - phi
    return wrap_angle(e) if wrap_error else e


def forward_speed(K, D, v_max=math.inf):
    """Forward-motion law (book 3.9): ``v = K D`` saturated at ``v_max``."""
    return jnp.minimum(K * D, v_max)


class OrientationGains(NamedTuple):
    """P orientation law: gain ``K`` (1/s) and the forward speed ``V`` held meanwhile (m/s)."""

    K: Any = 2.0
    V: Any = 0.0


class OrientationPIGains(NamedTuple):
    """PI orientation law: gains ``K1`` (1/s), ``K2`` (1/s²) and forward speed ``V`` (m/s)."""

    K1: Any = 2.0
    K2: Any = 1.0
    V: Any = 0.0


class IntegralState(NamedTuple):
    """``∫ e_φ dt`` up to the current step (rad·s)."""

    integral: Any


@register("orientation", tunable=("K",))
def orientation(drive="diff", wrap_error=True):
    """P orientation law toward the reference heading ``φ_ref(t)``.

    Differential drive (3.3): ``ω = K e_φ``, closed loop ``K/(s + K)`` (time constant ``1/K``).
    Ackermann (3.5–3.6): ``α = K e_φ``; for ``v = V`` and small angles the time constant is
    ``d/(K V)``. The command is ``(V, ω)`` resp. ``(V, α)``.
    """
    command = _check_drive(drive)
    check_option_flag("wrap_error", wrap_error)

    def step(gains, state, q, reference, t):
        e = heading_error(reference.sample(t).phi, q[2], wrap_error)
        return command_like(q, gains.V, gains.K * e), state

    defaults = OrientationGains(V=0.0 if drive == "diff" else 0.5)
    return Controller(stateless_init, step, defaults, command, check=_check_k, pose="soa")


_check_k = gain_check(positive=("K",))


_check_k1k2 = gain_check(positive=("K1", "K2"))


@register("orientation_pi", tunable=("K1", "K2"))
def orientation_pi(dt, drive="diff", wrap_error=True):
    """Second-order (PI) orientation law: ``ω = K1 e_φ + K2 ∫ e_φ dt`` (book 3.4; α for 3.7).

    Differential drive: ``ω_n = √K2``, ``ζ = K1/(2√K2)``. Ackermann, linearised at ``v = V``:
    ``ω_n = √(K2 V/d)``, ``ζ = K1 √(V/d)/(2√K2)``. The integral is updated by forward Euler
    after the command of the step.
    """
    command = _check_drive(drive)
    check_option_positive("dt", dt, "s")
    check_option_flag("wrap_error", wrap_error)

    def init(gains, q0, reference):
        del gains, reference
        return IntegralState(jnp.zeros_like(jnp.asarray(q0)[2]))

    def step(gains, state, q, reference, t):
        e = heading_error(reference.sample(t).phi, q[2], wrap_error)
        turn = gains.K1 * e + gains.K2 * state.integral
        return command_like(q, gains.V, turn), IntegralState(state.integral + dt * e)

    defaults = OrientationPIGains(V=0.0 if drive == "diff" else 0.5)
    return Controller(init, step, defaults, command, dt=dt, check=_check_k1k2, pose="soa")


class ForwardGains(NamedTuple):
    """Forward-motion gain ``K`` (1/s)."""

    K: Any = 1.0


@register("forward_motion", tunable=("K",))
def forward_motion(v_max=math.inf):
    """Forward-motion law alone (book 3.9): ``v = min(K D, v_max)``, ``ω = 0``.

    It only reaches the goal if the robot already faces it; the pose laws of book 3.2.3
    combine it with orientation control.
    """
    check_option_positive("v_max", v_max, "m/s", infinite_ok=True)

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        D = safe_norm(ref.x - q[0], ref.y - q[1])
        speed = forward_speed(gains.K, D, v_max)
        return command_like(q, speed, jnp.zeros_like(speed)), state

    return Controller(stateless_init, step, ForwardGains(), check=_check_k, pose="soa")
