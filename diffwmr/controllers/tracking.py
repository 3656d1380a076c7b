"""Trajectory tracking (book 3.3): a moving reference point (Example 3.7), feedback
linearisation with pole placement (3.24–3.34, Example 3.8) and the Lyapunov-based laws of
Examples 3.9–3.12.

Lyapunov-based laws
-------------------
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
import numpy as np

from diffwmr import poles as _poles
from diffwmr._math import cos, fold_half, safe_atan2, safe_norm, sin, sinc, tan, wrap_angle
from diffwmr.controllers.base import (
    Controller,
    check_option_choice,
    check_option_positive,
    heading_error_cos,
    register,
    robot_frame_error,
    stateless_init,
)
from diffwmr.layout import command_like
from diffwmr.validation import check_integers, check_range, gain_check

SCHEDULES = ("scheduled", "constant")


class TrackingGains(NamedTuple):
    """Design parameters of the scheduled laws (Examples 3.9–3.11): damping ``zeta`` (-)
    and ``g`` (1/m²) in ``K_x = K_φ = 2ζ√(ω_ref² + g v_ref²)``, ``K_y = g v_ref``."""

    zeta: Any = 0.9
    g: Any = 85.0


class ConstantTrackingGains(NamedTuple):
    """Constant gains (the book's alternative): ``Kx`` (1/s), ``Ky`` (1/(m·s)), ``Kphi`` (1/s)."""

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

    Args:
        zeta: damping (-), > 0; g: (1/m²), > 0.
        v_ref: reference speed (m/s); omega_ref: reference yaw rate (rad/s).
    Returns:
        :class:`Schedule` ``(Kx, Ky, Kphi)``.
    """
    K = 2.0 * zeta * safe_norm(omega_ref, jnp.sqrt(g) * v_ref)
    return Schedule(K, g * v_ref, K)


def _constant(gains, ref):
    del ref
    return Schedule(gains.Kx, gains.Ky, gains.Kphi)


def _scheduled(gains, ref):
    return gain_schedule(gains.zeta, gains.g, ref.v, ref.omega)


def _lyapunov_law(feedback, schedule, defaults, checks, constant=_constant):
    """A tracking law ``v = v_ref cos e_φ + K_x e_x``, ``ω = ω_ref + feedback(gains, e, K)``.

    ``constant(gains, ref) -> Schedule`` reads the gains of ``schedule="constant"``.
    """
    check_option_choice("schedule", schedule, SCHEDULES)
    gains_at = _scheduled if schedule == "scheduled" else constant

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        e = robot_frame_error(q, ref.pose)
        K = gains_at(gains, ref)
        v = ref.v * heading_error_cos(q, ref.pose) + K.Kx * e[0]
        omega = ref.omega + feedback(gains, e, K)
        return command_like(q, v, omega), state

    return Controller(stateless_init, step, defaults[schedule], check=checks[schedule], pose="soa")


_check_scheduled = gain_check(positive=("zeta", "g"))


_check_constant = gain_check(positive=("Kx", "Ky", "Kphi"))


_DEFAULTS = {"scheduled": TrackingGains(), "constant": ConstantTrackingGains()}
_CHECKS = {"scheduled": _check_scheduled, "constant": _check_constant}


def _linear_feedback(gains, e, K):
    return K.Ky * e[1] + K.Kphi * e[2]


@register(
    "linear_tracking", tunable=("zeta", "g"), bounds={"zeta": (0.1, 10.0), "g": (1.0, 1000.0)}
)
def linear_tracking(schedule="scheduled"):
    """Linear tracking law (book Example 3.9): ``ω = ω_ref + K_y e_y + K_φ e_φ``.

    Linearised about zero error with frozen ``v_ref, ω_ref`` the error poles are
    ``−2ζa`` and ``−ζa ± a√(ζ² − 1)``, ``a = √(ω_ref² + g v_ref²)``.
    """
    return _lyapunov_law(_linear_feedback, schedule, _DEFAULTS, _CHECKS)


def _position_part(g, e):
    return 0.5 * g * (e[0] ** 2 + e[1] ** 2)


def lyapunov_nonlinear(gains, e):
    """Lyapunov function of the nonlinear law (book Example 3.10):
    ``V = (g/2)(e_x² + e_y²) + e_φ²/2``, with ``V̇ = −g K_x e_x² − K_φ e_φ² ≤ 0``.

    Args:
        gains: :class:`TrackingGains` (only ``g`` is used).
        e: (3,) robot-frame error ``(e_x, e_y, e_φ)``.
    """
    return _position_part(gains.g, e) + 0.5 * e[2] ** 2


def _nonlinear_feedback(gains, e, K):
    return K.Ky * sinc(e[2]) * e[1] + K.Kphi * e[2]


@register("nonlinear_tracking", tunable=("zeta", "g"))
def nonlinear_tracking(schedule="scheduled"):
    """Nonlinear tracking law (book Example 3.10):
    ``ω = ω_ref + g v_ref (sin e_φ / e_φ) e_y + K_φ e_φ``.

    ``V̇ ≤ 0`` for :func:`lyapunov_nonlinear` (scheduled gains); ``sin e_φ/e_φ`` is
    :func:`~diffwmr._math.sinc`, smooth at ``e_φ = 0``.
    """
    return _lyapunov_law(_nonlinear_feedback, schedule, _DEFAULTS, _CHECKS)


def lyapunov_periodic(gains, e):
    """Lyapunov function of the periodic law (Example 3.11), derived here:
    ``V = (g/2)(e_x² + e_y²) + 2 tan²(e_φ/2)``, with
    ``V̇ = −g K_x e_x² − 4 K_φ tan²(e_φ/2) ≤ 0`` for ``|e_φ| < π``.

    The book's ``e_φ²/2`` is its second-order approximation: with the ``cos⁴(e_φ/2)`` factor
    of the law, ``V̇`` of ``(g/2)(e_x² + e_y²) + e_φ²/2`` keeps the indefinite cross term
    ``g v_ref e_y (sin e_φ − e_φ cos⁴(e_φ/2))``, while the heading term ``W`` here solves
    ``W'(e_φ) cos⁴(e_φ/2) = sin e_φ`` and cancels it.

    Args:
        gains: :class:`TrackingGains` (only ``g`` is used).
        e: (3,) robot-frame error ``(e_x, e_y, e_φ)``.
    """
    return _position_part(gains.g, e) + 2.0 * tan(0.5 * e[2]) ** 2


def _periodic_feedback(gains, e, K):
    return K.Ky * cos(0.5 * e[2]) ** 4 * e[1] + K.Kphi * sin(e[2])


@register("periodic_tracking", tunable=("zeta", "g"))
def periodic_tracking(schedule="scheduled"):
    """Periodic tracking law (book Example 3.11):
    ``ω = ω_ref + g v_ref cos⁴(e_φ/2) e_y + K_φ sin e_φ``.

    ``2π``-periodic in ``e_φ``; ``V̇ ≤ 0`` for :func:`lyapunov_periodic` (scheduled gains).
    """
    return _lyapunov_law(_periodic_feedback, schedule, _DEFAULTS, _CHECKS)


class FourStateGains(NamedTuple):
    """Design parameters of the four-state law (Example 3.12): ``zeta``, ``g`` as in
    :class:`TrackingGains`, ``a > 2`` (-) and the positive integer ``n`` (-), held as an
    integer-valued float so the gains stay one differentiable pytree."""

    zeta: Any = 0.9
    g: Any = 85.0
    a: Any = 10.0
    n: Any = 2.0


class FourStateConstantGains(NamedTuple):
    """Constant gains of the four-state law: ``Kx`` (= ``K_s``, 1/s), ``Ky`` (1/(m·s)),
    ``a > 2`` and the positive integer ``n``."""

    Kx: Any = 3.0
    Ky: Any = 30.0
    a: Any = 10.0
    n: Any = 2.0


def _check_a_n(gains):
    check_range("gain a", gains.a, 2.0, open_low=True)
    check_integers("gain n", gains.n, 1, np.inf, text="a positive integer (1, 2, …)")


_check_four_state_scheduled = gain_check(positive=("zeta", "g"), extra=_check_a_n)
_check_four_state_constant = gain_check(positive=("Kx", "Ky"), extra=_check_a_n)


def lyapunov_four_state(gains, e):
    """Lyapunov function of the four-state law (Example 3.12), derived here:
    ``V = (g/2)(e_x² + e_y²) − a e_c / (a + e_c)``, ``e_c = cos e_φ − 1``, with
    ``V̇ = −g K_x e_x² − K_s e_s² (1 + e_c/a)^{2n−2} ≤ 0`` (``a > 2`` keeps ``1 + e_c/a > 0``).

    The heading term solves ``W'(e_φ) (1 + e_c/a)² = sin e_φ``; it equals ``e_φ²/2`` to second
    order, the book's ``V``.

    Args:
        gains: :class:`FourStateGains` (``g`` and ``a`` are used).
        e: (3,) robot-frame error ``(e_x, e_y, e_φ)``.
    """
    e_c = cos(e[2]) - 1.0
    return _position_part(gains.g, e) - gains.a * e_c / (gains.a + e_c)


def _four_state_feedback(gains, e, K):
    e_s, e_c = sin(e[2]), cos(e[2]) - 1.0
    shape = 1.0 + e_c / gains.a
    # K.Kphi is K_s = K_x under both schedules
    return K.Ky * e[1] * shape**2 + K.Kphi * e_s * shape ** (2 * gains.n)


@register("four_state_tracking", tunable=("zeta", "g"))
def four_state_tracking(schedule="scheduled"):
    """Four-state tracking law (book Example 3.12): with ``e_s = sin e_φ``,
    ``e_c = cos e_φ − 1``: ``ω = ω_ref + g v_ref e_y (1 + e_c/a)² + K_s e_s (1 + e_c/a)^{2n}``,
    ``K_s = K_x``.

    ``V̇ ≤ 0`` for :func:`lyapunov_four_state` (scheduled gains). With ``schedule="constant"``
    the gains are :class:`FourStateConstantGains` (``K_s = K_x``, ``g v_ref → K_y``).
    """
    defaults = {"scheduled": FourStateGains(), "constant": FourStateConstantGains()}
    checks = {"scheduled": _check_four_state_scheduled, "constant": _check_four_state_constant}
    return _lyapunov_law(_four_state_feedback, schedule, defaults, checks, _four_state_constant)


def _four_state_constant(gains, ref):
    del ref
    return Schedule(gains.Kx, gains.Ky, gains.Kx)  # K_s = K_x in the place of K_φ


# --- Moving reference point (Example 3.7) -------------------------------------------------


_ABEAM = 1e-9  # |cos e| below which the moving point counts as abeam (a tie)


class MovingPointGains(NamedTuple):
    """Reference-position law aimed at the moving point: speed gain ``K_v`` (1/s) in
    ``v = K_v D sgn(cos e)``; turn gain ``K_phi`` in ``α = K_phi arctan(tan e)`` (-) or
    ``ω = K_phi arctan(tan e)`` (1/s)."""

    K_v: Any = 5.0
    K_phi: Any = 2.0


_check_moving_point = gain_check(positive=("K_v", "K_phi"))


@register("moving_point", tunable=("K_v", "K_phi"))
def moving_point(drive="ackermann", v_max=0.8):
    """Chase the moving reference point ``(x_r(t), y_r(t))`` (book Example 3.7, law 3.13).

    ``e = wrap(atan2(y_r − y, x_r − x) − φ)``, ``v = K_v D sgn(cos e)`` clipped to
    ``|v| ≤ v_max`` (m/s), and ``α = K_phi arctan(tan e)`` (``drive="ackermann"``, the book's;
    the plant clips ``|α| ≤ alpha_max``) or ``ω = K_phi arctan(tan e)`` (``drive="diff"``).
    With the point abeam (``|cos e| < 1e-9``) it drives forward and steers by ``e``, as the
    book's MATLAB does at its start (``cos(π/2) > 0`` in floating point).
    Without feedforward it lags the reference: at steady speed ``D ≈ v_ref / K_v``.

    Unlike ``reference_position(upgraded=True, drive="ackermann")`` the steering is not
    flipped while reversing: this is the book's Example 3.7 law as written.
    """
    check_option_choice("drive", drive, ("diff", "ackermann"))
    check_option_positive("v_max", v_max, "m/s", infinite_ok=True)

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        dx, dy = ref.x - q[0], ref.y - q[1]
        e = wrap_angle(safe_atan2(dy, dx) - q[2])
        # At the book's start the point lies exactly abeam (e = π/2, where MATLAB's
        # cos(π/2) = 6e-17 > 0 drives forward and steers toward it): break that tie the same
        # way, so rounding cannot reverse the car or flip its steering.
        cos_e = cos(e)
        abeam = jnp.abs(cos_e) < _ABEAM
        direction = jnp.where(abeam | (cos_e > 0), 1.0, -1.0)
        v = gains.K_v * safe_norm(dx, dy) * direction
        turn = gains.K_phi * jnp.where(abeam, e, fold_half(e))
        return command_like(q, jnp.clip(v, -v_max, v_max), turn), state

    command = "ackermann" if drive == "ackermann" else "unicycle"
    return Controller(
        stateless_init, step, MovingPointGains(), command, check=_check_moving_point, pose="soa"
    )


# --- Feedback linearisation (3.24–3.34, Example 3.8) --------------------------------------


class FeedbackLinearizationGains(NamedTuple):
    """State-feedback gains of the two double integrators (book 3.34): ``k1, k3`` (1/s²) on
    the position errors, ``k2, k4`` (1/s) on the velocity errors; the book's poles ``−2 ± i``
    on both axes give ``k1 = k3 = 5``, ``k2 = k4 = 4``."""

    k1: Any = 5.0
    k2: Any = 4.0
    k3: Any = 5.0
    k4: Any = 4.0


def feedback_linearization_gains(poles_x, poles_y=None):
    """Gains placing the poles of ``s² + k2 s + k1`` (x axis) and ``s² + k4 s + k3`` (y axis).

    Differentiable in the poles (see :mod:`diffwmr.poles` for complex poles).

    Args:
        poles_x: (2,) poles of the x-axis error (1/s), real or a conjugate pair.
        poles_y: (2,) poles of the y-axis error; ``None`` uses ``poles_x``.
    Returns:
        :class:`FeedbackLinearizationGains`.
    """
    k1, k2 = _poles.double_integrator_gains(poles_x)
    k3, k4 = _poles.double_integrator_gains(poles_x if poles_y is None else poles_y)
    return FeedbackLinearizationGains(k1, k2, k3, k4)


class SpeedState(NamedTuple):
    """The state of the linearised model between steps.

    Attributes:
        v: the ``v̇`` integrator: the speed applied at the last step (m/s).
        velocity: (2,) velocity states ``(ẋ, ẏ)`` carried to the next step (m/s), used where
            ``carried`` is 1; where it is 0 they are ``v (cos φ, sin φ)`` of the measured ``φ``.
        carried: 1 before the first step (the states start at the reference's), then 0.
    """

    v: Any
    velocity: Any
    carried: Any


_check_feedback_linearization = gain_check(positive=("k1", "k2", "k3", "k4"))


@register("feedback_linearization", tunable=("k1", "k2", "k3", "k4"), book_example="3.8")
def feedback_linearization(dt, v_min=1e-3, start="reference"):
    """Feedback linearisation with pole placement (book 3.24–3.34, Example 3.8).

    With ``F = [[cos φ, −v sin φ], [sin φ, v cos φ]]``, ``[ẍ; ÿ] = F [v̇; ω]``. The new inputs
    ``u1 = ẍ_r + k1 (x_r − x) + k2 (ẋ_r − ẋ)``, ``u2 = ÿ_r + k3 (y_r − y) + k4 (ẏ_r − ẏ)`` give
    ``[v̇; ω] = F⁻¹ u``: ``v̇ = cos φ u1 + sin φ u2``, ``ω = (−sin φ u1 + cos φ u2)/v``. Each
    step first updates the integrator, ``v ← v + dt v̇``, then applies ``(v, ω)``; the velocity
    states of the next step are ``(ẋ, ẏ) = v (cos φ, sin φ)`` with that ``v`` and the heading
    measured then. Every error axis then obeys ``ë + k2 ė + k1 e = 0`` (resp. ``k4, k3``).
    As the book's code (Example 3.8), the velocity states start at the reference's
    ``(ẋ_r(0), ẏ_r(0))`` and the integrator at their norm ``v_ref(0)``.

    ``F`` is singular at ``v = 0``: where ``|v| < v_min`` (m/s) the division in ``ω`` uses
    ``±v_min`` (the sign of ``v``, ``+`` at 0), so ``ω`` stays bounded, finite in value and
    gradient, while ``v̇`` is unaffected and drives the speed away from 0.

    Args:
        dt: the sampling time of the ``v`` integrator (s).
        v_min: speed below which ``F⁻¹`` is regularised (m/s), > 0.
        start: ``"reference"`` (the book's) or ``"heading"``: the first step's velocity
            states are ``v_ref(0) (cos φ0, sin φ0)`` along the robot's measured heading, as
            every later step's.
    """
    check_option_positive("dt", dt, "s")
    check_option_positive("v_min", v_min, "m/s")
    check_option_choice("start", start, ("reference", "heading"))

    def init(gains, q0, reference):
        del gains
        q0 = jnp.asarray(q0)
        ref = reference.sample(jnp.zeros((), q0.dtype))
        velocity = jnp.stack([ref.dx, ref.dy]).astype(q0.dtype)
        carried = jnp.asarray(1.0 if start == "reference" else 0.0, q0.dtype)
        return SpeedState(jnp.asarray(ref.v, q0.dtype), velocity, carried)

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        c, s = cos(q[2]), sin(q[2])
        v = state.v
        w = state.carried
        dx = w * state.velocity[0] + (1.0 - w) * v * c
        dy = w * state.velocity[1] + (1.0 - w) * v * s
        u1 = ref.ddx + gains.k1 * (ref.x - q[0]) + gains.k2 * (ref.dx - dx)
        u2 = ref.ddy + gains.k3 * (ref.y - q[1]) + gains.k4 * (ref.dy - dy)
        v_dot = c * u1 + s * u2
        slow = jnp.abs(v) < v_min
        v_div = jnp.where(slow, jnp.where(v < 0, -v_min, v_min), v)
        omega = (c * u2 - s * u1) / v_div
        v = v + dt * v_dot
        return command_like(q, v, omega), SpeedState(v, state.velocity, jnp.zeros_like(w))

    return Controller(
        init,
        step,
        FeedbackLinearizationGains(),
        dt=dt,
        check=_check_feedback_linearization,
        pose="soa",
    )
