"""One control period of the plant: the actuator, then the motion over the hold.

``integrator="euler"`` or ``"rk4"`` (the book's simulation, Euler at the control period
``Ts``): the actuator's output is held over the period and the kinematics integrated by one
step of :mod:`diffwmr.integrators`.

``integrator="exact"``: the plant in continuous time under a zero-order-hold controller —
the controller runs every ``dt``, the robot moves continuously in between:

- with the lag's input constant over the hold (no lag, or ``τ = 0``) the kinematics are
  integrated in closed form: every model moves as a unicycle at its body velocity
  ``(v, ω)`` (``model.velocity``: a differential drive's command, a
  :class:`~diffwmr.models.WheelMismatch`'s wheel rates turned into its motion, a car's
  ``ω = v tan α / d`` with its ``speed_scale``, ``steer_gain``, ``steer_offset``), an arc
  (book eq. 2.2 integrated) in the midpoint form
  ``Δx = v h sinc(ωh/2) cos(φ + ωh/2)``, ``Δy = v h sinc(ωh/2) sin(φ + ωh/2)``,
  ``Δφ = ωh``, whose value and gradient stay finite at ``ω = 0`` (:func:`diffwmr._math.sinc`);
- the first-order lag (book 3.2.2) acts continuously inside the hold,
  ``u*(s) = u + (u*₀ − u) e^{−s/τ}``, exact; the pose under that varying input is
  integrated by classical RK4 in ``substeps`` substeps per segment (order 4);
- a delay that is not a whole number of control periods switches the held command inside
  the hold at the fractional instant: the hold is integrated in two segments.
"""

from __future__ import annotations

from diffwmr import actuators
from diffwmr._math import sinc, sincos
from diffwmr.actuators import DRIVE_KEYS
from diffwmr.integrators import INTEGRATORS, NAMES  # noqa: F401 (NAMES: simulate's choices)
from diffwmr.layout import Command, Posture, model_rates
from diffwmr.validation import check_needs, check_option_int, check_range, echo

SUBSTEPS = 2
"""RK4 substeps per segment of a hold with a lag. Against an independent fine integration
(tests/test_plant.py: 3.9's law, a WheelMismatch robot, a 1.4-step delay, 0.66 s) at the
33 ms control period: 3e-8 m with lags of 50 and 80 ms, 2e-6 m with lags of 10 and 20 ms
(4 substeps: 2e-9 and 1.4e-7 m; 1: 5e-7 and 3e-5 m): the error falls as the fourth power of
the substep. Without a lag the hold is one closed-form arc (6e-13 m)."""


UNITS = {"wheel_speed_max": "rad/s", "wheel_accel_max": "rad/s²", "steer_rate_max": "rad/s"}


def check(integrator, actuator, model, substeps):
    """The plant's options (``integrator`` checked by ``simulate``): ``substeps`` a positive
    integer, a fractional delay only under ``"exact"``, wheel limits (> 0) only on a
    differential drive, a steering-rate limit (> 0) only on a car, and under ``"exact"`` a
    model with a body velocity (``model.velocity``)."""
    check_option_int("substeps", substeps, none_ok=True)
    if integrator == "exact":
        known = "DiffDrive, WheelMismatch or Ackermann"
        has = callable(getattr(model, "velocity", None))
        check_needs('integrator="exact"', f"a model with velocity(u) ({known}), got {model!r}", has)
    if actuator is None:
        return
    delay = actuators.resolve(actuator).delay
    check_needs(f"Actuator.delay={echo(actuator.delay)} (a fraction of a control step)",
                'integrator="exact"', integrator == "exact" or not actuators.is_fractional(delay))
    kind = type(getattr(model, "plant", model)).__name__
    for key, drive in DRIVE_KEYS.items():
        given = getattr(actuator, key)
        check_needs(f"Actuator.{key}", f"{drive} plant, got {kind}", given is None or kind in drive)
        if given is not None:
            check_range(f"Actuator.{key}", given, 0.0, open_low=True, unit=UNITS[key])


def arc(pose, v, omega, h):
    """The unicycle's exact motion over ``h`` seconds at constant ``(v, ω)`` (m/s, rad/s)."""
    half = 0.5 * omega * h
    s, c = sincos(pose.phi + half)
    run = v * h * sinc(half)
    return Posture(pose.x + run * c, pose.y + run * s, pose.phi + omega * h)


def _axpy(a, x, y):
    return Posture(*(yi + a * xi for xi, yi in zip(x, y)))


def _lagged(u, start, decay):
    """The lag's output where its decay from ``start`` towards ``u`` is ``decay`` (pairs)."""
    return tuple(c + (m - c) * d for c, m, d in zip(u, start, decay))


def _rk4_lagged(rates, pose, u, start, tau, h, substeps):
    """``(pose, lag output)`` after ``h`` seconds of input ``u`` through the lag from
    ``start``: RK4 in ``substeps`` substeps, the lag's output exact at every stage (its
    decay ``e^{−s/τ}`` at the half substeps as powers of one ``exp``)."""
    step = h / substeps
    per_half = tuple(actuators.lag_decay(t, 0.5 * step) for t in tau)
    decay = tuple(actuators.lag_decay(t, 0.0) for t in tau)  # 1 (0: no lag)
    for _ in range(substeps):
        mid = tuple(d * a for d, a in zip(decay, per_half))
        end = tuple(d * a for d, a in zip(mid, per_half))
        k1 = rates(pose, _lagged(u, start, decay))
        k2 = rates(_axpy(0.5 * step, k1, pose), _lagged(u, start, mid))
        k3 = rates(_axpy(0.5 * step, k2, pose), _lagged(u, start, mid))
        k4 = rates(_axpy(step, k3, pose), _lagged(u, start, end))
        slope = (a + 2.0 * b + 2.0 * c + d for a, b, c, d in zip(k1, k2, k3, k4))
        pose, decay = _axpy(step / 6.0, Posture(*slope), pose), end
    return pose, _lagged(u, start, decay)


def advance(integrator, model, nominal, actuator, state, pose, u, slip, dt, substeps):
    """Actuate and move the plant ``model`` over one control period ``dt`` (s) from ``pose``
    (a :class:`~diffwmr.layout.Posture`) under the command ``u`` (a
    :class:`~diffwmr.layout.Command` the plant takes); ``nominal`` the controller's model
    (for wheel limits), ``slip`` ``None`` or the pair of relative factors on the input.

    Returns:
        ``(pose, u_applied, state)``: ``u_applied`` the plant's input over the period, before
        slip (under ``"exact"`` with a lag: the lag's output at its end, as the book's
        discrete lag gives it).
    """

    def limited(u):
        u = model.limit(Command(*u))
        return Command(u[0], u[1])  # (a model of the old contract limits to a (2,) array)

    def plant_input(u):
        u = limited(u)
        return u if slip is None else Command(u[0] * slip[0], u[1] * slip[1])

    if integrator != "exact":
        u, state = actuators.apply(actuator, state, u, dt, nominal)
        moved = INTEGRATORS[integrator](model_rates(model), pose, plant_input(u), dt)
        return moved, limited(u), state
    if actuator is None:
        hold = actuators.Hold(None, u, None)
    else:
        hold, state = actuators.setpoint(actuator, state, u, dt, nominal)
    segments = [(hold.later, dt)]
    if hold.split is not None:
        segments = [(hold.earlier, hold.split * dt), (hold.later, (1.0 - hold.split) * dt)]
    if actuator is None or actuator.tau is None:
        for held, h in segments:
            pose = arc(pose, *model.velocity(plant_input(held)), h)
        return pose, limited(hold.later), state
    rates = lambda p, lag_out: model_rates(model)(p, plant_input(lag_out))
    tau, lag_out = actuators.channels(actuator.tau), state.filtered
    for held, h in segments:
        pose, lag_out = _rk4_lagged(rates, pose, held, lag_out, tau, h, substeps or SUBSTEPS)
    return pose, limited(lag_out), state._replace(filtered=lag_out)

