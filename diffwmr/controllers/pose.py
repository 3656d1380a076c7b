"""Control to a reference pose (book 3.2.3): reference position, intermediate point,
intermediate direction, and the line + circle path.

Every switching law has a static ``temperature`` option: ``None`` (default) is the book's hard
switch; a positive temperature replaces each switch ``[x > 0]`` by the sigmoid
``σ(x / temperature)`` (:func:`diffwmr._math.switch`), so gradient-based tuning sees the
thresholds (``r``, ``d_tol``, the stop radius …) and the gains across a switch. The smooth law
tends to the hard one as ``temperature → 0``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from diffwmr._math import (
    arctan2,
    cos,
    fold_half,
    safe_atan2,
    safe_div,
    safe_norm,
    sin,
    switch,
    wrap_angle,
)
from diffwmr.controllers.base import (
    Controller,
    check_option_flag,
    check_option_positive,
    check_option_temperature,
    register,
    stateless_init,
)
from diffwmr.controllers.orientation import _check_drive, heading_error
from diffwmr.layout import command_like
from diffwmr.validation import check_range, echo, gain_check, is_concrete


def _blend(w, on, off):
    """``on`` where the switch weight ``w`` is 1, ``off`` where it is 0 (exact for 0/1)."""
    return w * on + (1.0 - w) * off


def _latch(flag, x, temperature):
    """A flag that turns on once ``x > 0`` and stays on: ``f + (1 − f) [x > 0]``."""
    return flag + (1.0 - flag) * switch(x, temperature)


# --- reference position (3.10–3.13, Example 3.1) --------------------------------------------


class ReferencePositionGains(NamedTuple):
    """Gains of the reference-position law (book 3.11–3.13).

    Attributes:
        K1: orientation gain (1/s for ω; rad/rad for the Ackermann steering α).
        K2: forward-motion gain (1/s).
        D_stop: stop radius (m): zero command while ``D ≤ D_stop``; 0 disables it.
    """

    K1: Any = 5.0
    K2: Any = 0.8
    D_stop: Any = 0.0


_check_reference_position = gain_check(positive=("K1", "K2"), nonnegative=("D_stop",))


@register("reference_position", tunable=("K1", "K2"))
def reference_position(
    drive="diff",
    upgraded=False,
    wrap_error=True,
    v_max=math.inf,
    turn_max=math.inf,
    temperature=None,
):
    """Drive to the reference position, final heading free (book 3.10–3.13).

    ``φ_r = atan2(y_ref − y, x_ref − x)`` (3.10), ``e = φ_r − φ`` (wrapped unless
    ``wrap_error`` is False), ``D = ‖(x_ref, y_ref) − (x, y)‖``.

    - basic law (3.11–3.12): ``ω = K1 e``, ``v = K2 D``;
    - ``upgraded=True`` (3.13): ``ω = K1 arctan(tan e)``, ``v = K2 D sgn(cos e)`` — when the
      goal lies behind the robot it backs up instead of turning round.

    ``drive="ackermann"`` commands the steering angle directly, ``α = K1 e`` (3.6; Example 3.1),
    the plant's ``alpha_max`` limiting it. Reversing a car turns its yaw the other way
    (``φ̇ = (v/d) tan α``, 2.19), so the upgraded law steers ``α = K1 sgn(cos e) arctan(tan e)``.
    The command is zero while ``D ≤ D_stop`` (the stop radius, book 3.13).

    A reference may move (book 3.3.1: a moving reference point). Acceleration limiting by the
    first-order filter ``τ_f v̇* + v* = v`` (book 3.2.2) is the plant's
    ``diffwmr.Actuator(tau=...)``, passed to :func:`diffwmr.simulate` as ``actuator``.

    Args:
        drive: ``"diff"`` (command ``(v, ω)``) or ``"ackermann"`` (command ``(v, α)``).
        upgraded: use the upgraded law 3.13.
        wrap_error: wrap ``e`` to ``[-π, π)``; Example 3.1 does not.
        v_max: saturation ``|v| ≤ v_max`` (m/s).
        turn_max: saturation of ``|ω|`` (rad/s) or ``|α|`` (rad).
        temperature: None for the hard stop radius and ``sgn(cos e)``; > 0 for sigmoid blends
            (``sgn(cos e) → 2σ(cos e/T) − 1``, the folded error a blend of the front's and the
            rear's heading error with the same weight).
    """
    command = _check_drive(drive)
    check_option_flag("upgraded", upgraded)
    check_option_flag("wrap_error", wrap_error)
    check_option_positive("v_max", v_max, "m/s", infinite_ok=True)
    check_option_positive("turn_max", turn_max, "rad/s or rad", infinite_ok=True)
    check_option_temperature(temperature)

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        dx, dy = ref.x - q[0], ref.y - q[1]
        D = safe_norm(dx, dy)
        e = heading_error(safe_atan2(dy, dx), q[2], wrap_error)
        if not upgraded:
            direction, turn_error = 1.0, e
        elif temperature is None:
            direction, turn_error = jnp.sign(cos(e)), fold_half(e)
        else:
            w = switch(cos(e), temperature)
            direction = 2.0 * w - 1.0
            turn_error = _blend(w, wrap_angle(e), wrap_angle(e + jnp.pi))
        v = jnp.clip(gains.K2 * D * direction, -v_max, v_max)
        turn = gains.K1 * turn_error
        if upgraded and drive == "ackermann":
            turn = turn * direction
        turn = jnp.clip(turn, -turn_max, turn_max)
        moving = switch(D - gains.D_stop, temperature)
        return command_like(q, moving * v, moving * turn), state

    defaults = ReferencePositionGains() if drive == "diff" else ReferencePositionGains(0.2, 0.3)
    return Controller(
        stateless_init, step, defaults, command, check=_check_reference_position, pose="soa"
    )


# --- via an intermediate point (Example 3.3) ------------------------------------------------


class IntermediatePointGains(NamedTuple):
    """Gains of the intermediate-point law (book 3.2.3, Example 3.3).

    Attributes:
        Kv: forward-motion gain, ``v = Kv D`` (1/s).
        Kw: orientation gain, ``ω = Kw e_φ`` (1/s).
        r: distance of the intermediate point from the goal (m).
        d_tol: switch and stop tolerance (m).
    """

    Kv: Any = 0.8
    Kw: Any = 5.0
    r: Any = 0.5
    d_tol: Any = 0.05


class PhaseState(NamedTuple):
    """The phase of a two-phase law: 0. before the switch, 1. after it (in between when smooth)."""

    phase: Any


_check_intermediate_point = gain_check(positive=("Kv", "Kw", "r", "d_tol"))


def intermediate_target(reference_sample, r):
    """The intermediate point ``(x_ref − r cos φ_ref, y_ref − r sin φ_ref)`` (book 3.2.3)."""
    ref = reference_sample
    return ref.x - r * cos(ref.phi), ref.y - r * sin(ref.phi)


@register("intermediate_point", tunable=("Kv", "Kw"))
def intermediate_point(temperature=None):
    """Reference pose via an intermediate point (book 3.2.3, Fig. 3.4, Example 3.3).

    ``x_t = x_ref − r cos φ_ref``, ``y_t = y_ref − r sin φ_ref``. Phase 0 steers to the
    intermediate point, ``e_φ = wrap(atan2(y_t − y, x_t − x) − φ)``; the step that first finds
    that point nearer than ``d_tol`` still steers to it and sets phase 1, which the next steps
    read (as the book's code: the switch sets a state); phase 1 steers to the goal heading,
    ``e_φ = wrap(φ_ref − φ)``. Throughout ``v = Kv D``, ``ω = Kw e_φ``, and the command is
    zero while ``D < d_tol``.

    Args:
        temperature: None for the hard phase switch and stop rule; > 0 blends both by
            sigmoids (the phase then rises smoothly from 0 to 1 and never falls).
    """
    check_option_temperature(temperature)

    def init(gains, q0, reference):
        del gains, reference
        return PhaseState(jnp.zeros_like(jnp.asarray(q0, dtype=float)[2]))

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        xt, yt = intermediate_target(ref, gains.r)
        d_t = safe_norm(xt - q[0], yt - q[1])
        D = safe_norm(ref.x - q[0], ref.y - q[1])
        phase = _latch(state.phase, gains.d_tol - d_t, temperature)
        e_point = wrap_angle(safe_atan2(yt - q[1], xt - q[0]) - q[2])
        e_goal = wrap_angle(ref.phi - q[2])
        e = _blend(state.phase, e_goal, e_point)  # the phase set by the earlier steps
        moving = switch(D - gains.d_tol, temperature)
        u = command_like(q, moving * (gains.Kv * D), moving * (gains.Kw * e))
        return u, PhaseState(phase)

    return Controller(
        init, step, IntermediatePointGains(), check=_check_intermediate_point, pose="soa"
    )


# --- via an intermediate direction (Example 3.4) --------------------------------------------


class IntermediateDirectionGains(NamedTuple):
    """Gains of the intermediate-direction law (book 3.2.3, Fig. 3.7, Example 3.4).

    Attributes:
        Kv: forward-motion gain (1/s).
        Kw: orientation gain (1/s).
        r: the fixed cathetus of the triangle (m).
    """

    Kv: Any = 0.8
    Kw: Any = 5.0
    r: Any = 0.2


_check_intermediate_direction = gain_check(positive=("Kv", "Kw", "r"))


@register("intermediate_direction", tunable=("Kv", "Kw"))
def intermediate_direction(temperature=None):
    """Reference pose via an intermediate direction (book 3.2.3, Fig. 3.7, Example 3.4).

    ``α = wrap(φ_r − φ_ref)``, ``β = arctan(r/D)`` given the sign of ``α`` (positive at
    ``α = 0``). The heading target is ``φ_r + α`` if ``|α| < |β|`` and ``φ_r + β`` otherwise —
    bumpless, both are equal at the switch. ``ω = Kw wrap(target − φ)``, ``v = Kv D``; no stop
    rule. At the goal ``β = π/2`` (``arctan2(r, D)``), finite in value and gradient.

    Args:
        temperature: None for the hard switch; > 0 blends the two targets by
            ``σ((|β| − |α|)/T)``.
    """
    check_option_temperature(temperature)

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        dx, dy = ref.x - q[0], ref.y - q[1]
        D = safe_norm(dx, dy)
        phi_r = safe_atan2(dy, dx)
        alpha = wrap_angle(phi_r - ref.phi)
        beta = arctan2(gains.r, D)
        beta = jnp.where(alpha < 0, -beta, beta)
        w = switch(jnp.abs(beta) - jnp.abs(alpha), temperature)
        target = phi_r + _blend(w, alpha, beta)
        e = wrap_angle(target - q[2])
        return command_like(q, gains.Kv * D, gains.Kw * e), state

    return Controller(
        stateless_init,
        step,
        IntermediateDirectionGains(),
        check=_check_intermediate_direction,
        pose="soa",
    )


# --- line + circle path (Fig. 3.10, Example 3.5) --------------------------------------------


class LineCircleGains(NamedTuple):
    """Parameters of the line + circle law (book 3.2.3, Fig. 3.10, Example 3.5).

    Attributes:
        K: heading feedback gain (1/s). The book gives none for Example 3.5; see
            :func:`line_circle` for why 20.
        R: arc radius (m), e.g. the car's minimum turning radius.
        curve_zone: diameter (m) of the disc about the circle centre inside which the robot
            drives on the arc (must exceed ``2R``).
        v_max: top speed (m/s); the goal accuracy is ``v_max Ts``.
        a_max: acceleration and braking (m/s²).
    """

    K: Any = 20.0
    R: Any = 0.297
    curve_zone: Any = 0.6
    v_max: Any = 0.4
    a_max: Any = 5.0


class LineCircleState(NamedTuple):
    """The speed of the ramp ``v`` (m/s) and the braking flag (1. once the goal is reached)."""

    v: Any
    braking: Any


class LineCircleGeometry(NamedTuple):
    """The line + circle path from the robot to a goal pose (scalars, m, rad and 1/m).

    Attributes:
        cx, cy: centre of the circle of radius ``R``; side: +1 (arc driven counter-clockwise)
            or −1 (clockwise).
        distance: robot–centre distance ``l``.
        xt, yt: tangent point; phi_t: direction of the tangent line from the robot to it.
        phi_tang: heading, at the robot, of the arc recomputed through the robot.
        curvature: signed curvature of that arc (+ counter-clockwise); ``1/R`` on the circle.
    """

    cx: Any
    cy: Any
    side: Any
    distance: Any
    xt: Any
    yt: Any
    phi_t: Any
    phi_tang: Any
    curvature: Any


def line_circle_geometry(q, goal, R):
    """Construct the book's line + circle path (Fig. 3.10) from the robot pose to the goal.

    The circle of radius ``R`` through the goal, tangent to the goal heading, is the one of the
    two whose centre is nearer the robot (on the robot's side of the goal's heading line);
    the goal heading then fixes the driving direction on the arc (centre on the left:
    counter-clockwise). Of the two tangents from the robot, the one whose direction matches
    that driving direction is taken (the sign of the cross product of radius and tangent
    vectors: the centre lies on the left of a counter-clockwise tangent, ``φ_t = ψ − α`` with
    ``ψ`` the bearing of the centre and ``α = arcsin(R/l)``). Inside the circle (``l ≤ R``) the
    tangent degenerates to the bearing ``ψ ∓ π/2``, finite in value and gradient.

    The arc, recomputed through the robot's position (book: "the robot is always on the
    reference straight line or on the reference circle"), is the circle through the robot and
    the goal tangent to the goal heading: with ``θ_c`` the bearing of the goal and ``D`` its
    distance, its heading at the robot is ``φ_tang = 2 θ_c − φ_ref`` (a chord makes equal
    angles with the arc at both ends) and its curvature ``2 sin(φ_ref − θ_c)/D``; on the
    circle of radius ``R`` these are the circle's tangent and ``±1/R``.

    Args:
        q: (3,) robot pose; goal: ``(x, y, φ)`` of the goal pose; R: radius (m).
    """
    gx, gy, gphi = goal
    fx, fy = cos(gphi), sin(gphi)
    wx, wy = gx - q[0], gy - q[1]
    side = jnp.where(fy * wx - fx * wy >= 0, 1.0, -1.0)
    cx, cy = gx - side * R * fy, gy + side * R * fx
    ux, uy = cx - q[0], cy - q[1]
    distance = safe_norm(ux, uy)
    h2 = distance * distance - R * R
    outside = h2 > 0
    tangent_length = jnp.where(outside, jnp.sqrt(jnp.where(outside, h2, 1.0)), 0.0)
    phi_t = wrap_angle(safe_atan2(uy, ux) - side * arctan2(R, tangent_length))
    xt = q[0] + tangent_length * cos(phi_t)
    yt = q[1] + tangent_length * sin(phi_t)
    theta_c = safe_atan2(wy, wx)
    phi_tang = wrap_angle(2.0 * theta_c - gphi)
    curvature = safe_div(2.0 * sin(gphi - theta_c), safe_norm(wx, wy))
    return LineCircleGeometry(cx, cy, side, distance, xt, yt, phi_t, phi_tang, curvature)


def _check_curve_zone(gains):
    if not is_concrete((gains.curve_zone, gains.R)):  # checked where it is concrete
        return
    # NumPy, not jnp: inside a trace even operations on constants are staged
    twice_r = 2 * np.asarray(gains.R, dtype=float)
    text = f"> 2 R (the arc lies inside the zone; R = {echo(gains.R)})"
    check_range("gain curve_zone", gains.curve_zone, twice_r, open_low=True, text=text)


_check_line_circle = gain_check(
    positive=("K", "R", "curve_zone", "v_max", "a_max"), extra=_check_curve_zone
)


@register("line_circle", book_example="3.5")
def line_circle(dt, temperature=None):
    """Reference pose along a tangent line and a circular arc (book 3.2.3, Fig. 3.10, Ex. 3.5).

    The path (:func:`line_circle_geometry`) is recomputed every step from the current pose, so
    the robot is always on its reference line or circle. Phase 1 (on the line) drives to the
    tangent point, ``ω = K wrap(φ_t − φ)``. Phase 2 (on the arc) adds the arc's feedforward,
    ``ω = v/R + K wrap(φ_tang − φ)``, where ``1/R`` and ``φ_tang`` are the signed curvature
    and the heading at the robot of the arc recomputed through the robot (equal to ``±1/R``
    and the circle's tangent on the designed circle). Recomputing the arc through the robot
    keeps it aimed at the goal: on the fixed circle the Euler steps (each chord leaves the
    circle outward) push the robot off the arc, it misses the goal by more than the accuracy
    and goes round again. Following the recomputed arc, the heading error ``e`` obeys
    ``ė = (2v/s − K) e`` at the distance ``s`` to go, so ``K`` must be large: the default
    ``K = 20`` keeps it stable down to ``s = 2 v_max/K = 4 cm`` (the book gives no gain).

    Curve zone (our reading of Example 3.5, "curve zone 0.6", ``R = 0.297``): the phase is
    decided every step from the recomputed path — phase 2 while the robot is within
    ``curve_zone/2`` of the circle centre. With ``R = 0.99 · 0.6/2 = 0.297`` the zone reaches
    3 mm beyond the circle, so on the tangent line the switch comes about
    ``√(0.3² − 0.297²) ≈ 4.2 cm`` before the tangent point ("when the distance to the
    intermediate point is small enough"), and a robot inside the circle (where no tangent
    exists) always follows the arc.

    Speed: ``v`` ramps by ``a_max Ts`` per step up to ``v_max``; once the goal is nearer than
    the goal accuracy ``v_max Ts`` (checked before the control of that step) the law brakes,
    ``v`` falling by ``a_max Ts`` per step to 0, with ``ω = 0``: the path is done.

    Args:
        dt: the sampling time ``Ts`` (s) of the ramp.
        temperature: None for the hard phase and brake switches; > 0 blends them by sigmoids.
    """
    check_option_positive("dt", dt, "s")
    check_option_temperature(temperature)

    def init(gains, q0, reference):
        del gains, reference
        zero = jnp.zeros_like(jnp.asarray(q0, dtype=float)[2])
        return LineCircleState(zero, zero)

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        geo = line_circle_geometry(q, (ref.x, ref.y, ref.phi), gains.R)
        D = safe_norm(ref.x - q[0], ref.y - q[1])
        braking = _latch(state.braking, gains.v_max * dt - D, temperature)
        dv = gains.a_max * dt
        v = _blend(
            braking,
            jnp.maximum(state.v - dv, 0.0),
            jnp.minimum(state.v + dv, gains.v_max),
        )
        on_arc = switch(0.5 * gains.curve_zone - geo.distance, temperature)
        omega_line = gains.K * wrap_angle(geo.phi_t - q[2])
        omega_arc = v * geo.curvature + gains.K * wrap_angle(geo.phi_tang - q[2])
        omega = (1.0 - braking) * _blend(on_arc, omega_arc, omega_line)
        return command_like(q, v, omega), LineCircleState(v, braking)

    return Controller(init, step, LineCircleGains(), dt=dt, check=_check_line_circle, pose="soa")
