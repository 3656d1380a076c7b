"""Following a path of line segments through waypoints (book 3.2.3, Fig. 3.13, Example 3.6)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffwmr._math import arctan, arctan2, cos, safe_atan2, safe_div, sin, switch, wrap_angle
from diffwmr.controllers.base import (
    Controller,
    check_option_flag,
    check_option_positive,
    check_option_temperature,
    register,
)
from diffwmr.layout import command_like
from diffwmr.validation import check_needs, check_shape, gain_check

_POINT = 1e-6  # a segment shorter than this (m) is a repeated waypoint


class LineSegmentsGains(NamedTuple):
    """Gains of the line-segment law (book 3.2.3, Example 3.6).

    Attributes:
        K1: sensitivity of the heading correction ``arctan(K1 d_n)`` (dimensionless).
        K2: proportional heading gain, ``ω = K2 e_φ`` (1/s).
        V0: cruise speed, ``v = V0 cos e_φ`` (m/s).
        Ki: integral heading gain (1/s², PID law only).
        Kd: derivative heading gain (dimensionless, PID law only).
    """

    K1: Any = 5.0
    K2: Any = 3.0
    V0: Any = 0.4
    Ki: Any = 0.0
    Kd: Any = 0.0


class SegmentState(NamedTuple):
    """The current segment and the PID memory.

    Attributes:
        segment: index ``i`` of the segment ``T_i → T_{i+1}`` followed (int32); with a
            smooth switch, the (n−1,) weights of the segments instead (summing to 1).
        integral: ``∫ e_φ dt`` (rad·s).
        error: ``e_φ`` of the previous step (rad), for the derivative term.
    """

    segment: Any
    integral: Any
    error: Any


def segment_errors(points, i, x, y):
    """Progress ``u``, normalised distance ``d_n`` and direction ``φ_lin`` of segment ``i``.

    ``v = T_{i+1} − T_i``, ``r = (x, y) − T_i``, ``v_n = (Δy, −Δx)``: ``u = vᵀr / vᵀv``,
    ``d_n = v_nᵀr / v_nᵀv_n`` (positive right of the segment), ``φ_lin = atan2(Δy, Δx)``.
    A repeated waypoint (a segment shorter than 1 µm) counts as done, ``u = 2``, so the law
    moves on to the next segment instead of stalling on it; its ``d_n`` and ``φ_lin`` are 0.

    Args:
        points: (n, 2) waypoints (m); i: segment index (traced int, ``0 ≤ i ≤ n − 2``).
    """
    start, end = points[i], points[i + 1]
    dx, dy = end[0] - start[0], end[1] - start[1]
    rx, ry = x - start[0], y - start[1]
    length2 = dx * dx + dy * dy
    u = safe_div(dx * rx + dy * ry, length2)
    return (
        jnp.where(length2 < _POINT * _POINT, 2.0, u),
        safe_div(dy * rx - dx * ry, length2),
        safe_atan2(dy, dx),
    )


_check_gains = gain_check(positive=("K1", "K2", "V0"), nonnegative=("Ki", "Kd"))


@register("line_segments", tunable=("K1", "K2"))
def line_segments(temperature=None, pid=False, dt=None):
    """Follow the polyline ``T_1 … T_n`` of ``reference.points`` (a
    :class:`~diffwmr.references.Waypoints`) segment by segment (book 3.2.3, Fig. 3.13).

    Segment ``i`` runs from ``T_i`` to ``T_{i+1}``; the law switches to the next segment when
    ``u > 1`` and a next one exists (checked before the control of that step, at most one
    switch per step). ``φ_ref = wrap(φ_lin + arctan(K1 d_n))``, ``e_φ = wrap(φ_ref − φ)``,
    ``ω = K2 e_φ``, ``v = V0 cos e_φ``. With ``pid=True`` the book's optional PID on ``e_φ``:
    ``ω = K2 e_φ + Ki ∫ e_φ dt + Kd ė_φ`` (integral by forward Euler after the step, derivative
    as the backward difference of the wrapped error).

    Args:
        temperature: None for the hard segment switch; > 0 keeps soft segment weights, the
            weight of segment ``i`` flowing to ``i + 1`` at the rate ``σ((u_i − 1)/T)`` per
            step, and steers by their weighted (circular) mean heading error.
        pid: add the integral and derivative terms (needs ``dt``).
        dt: the sampling time (s) of the PID.
    """
    check_option_temperature(temperature)
    check_option_flag("pid", pid)
    check_needs("pid=True", "the sampling time dt", not pid or dt is not None)
    if dt is not None:
        check_option_positive("dt", dt, "s")

    def segment_heading_error(gains, points, i, q):
        u, d_n, phi_lin = segment_errors(points, i, q[0], q[1])
        return u, wrap_angle(wrap_angle(phi_lin + arctan(gains.K1 * d_n)) - q[2])

    def hard_switch(gains, state, points, q):
        i = state.segment
        u, _ = segment_heading_error(gains, points, i, q)
        i = jnp.where((u > 1) & (i < points.shape[0] - 2), i + 1, i)
        return i, segment_heading_error(gains, points, i, q)[1]

    def soft_switch(gains, state, points, q):
        segments = jnp.arange(points.shape[0] - 1)
        u, e = jax.vmap(lambda i: segment_heading_error(gains, points, i, q))(segments)
        flow = (state.segment * switch(u - 1.0, temperature)).at[-1].set(0.0)
        w = state.segment - flow + jnp.concatenate([jnp.zeros_like(flow[:1]), flow[:-1]])
        # Average the segments' errors as unit vectors: wrapped errors of different segments
        # may sit on either side of ±π.
        return w, arctan2(jnp.sum(w * sin(e)), jnp.sum(w * cos(e)))

    def init(gains, q0, reference):
        q0 = jnp.asarray(q0, dtype=float)
        points = jnp.asarray(reference.points, dtype=q0.dtype)
        check_shape(
            "reference.points", points, (range(2, 2**62), 2), "be (n, 2) waypoints with n >= 2"
        )
        if temperature is None:
            segment = jnp.zeros((), jnp.int32)
        else:
            segment = jnp.zeros(points.shape[0] - 1, q0.dtype).at[0].set(1.0)
        _, e = segment_heading_error(gains, points, 0, q0)
        return SegmentState(segment, jnp.zeros_like(e), e)

    def step(gains, state, q, reference, t):
        del t
        points = jnp.asarray(reference.points, dtype=jnp.result_type(q[0]))
        advance = hard_switch if temperature is None else soft_switch
        segment, e = advance(gains, state, points, q)
        v, omega = gains.V0 * cos(e), gains.K2 * e
        integral = state.integral
        if pid:
            omega = omega + gains.Ki * integral + gains.Kd * wrap_angle(e - state.error) / dt
            integral = integral + dt * e
        return command_like(q, v, omega), SegmentState(segment, integral, e)

    return Controller(
        init, step, LineSegmentsGains(), dt=dt if pid else None, check=_check_gains, pose="soa"
    )
