"""The plant's actuators: transport delay, rate limits, saturation, wheel (or steering)
limits, first-order command lag (book 3.2.2).

Every stage is optional; a stage left ``None`` is absent from the pytree and costs nothing.
The stages act in this order on the command ``u`` (2,) the plant takes, once per control
period ``dt``:

1. delay of ``d`` steps: the command computed at step ``k`` reaches the actuator at
   ``(k + d) dt``; before that the plant holds its initial command. A fractional ``d``
   (``integrator="exact"`` only) switches the held command inside the hold.
2. ``(v, ω)`` (or ``(v, α)``) rate limit ``|Δu| ≤ rate_max dt``, then saturation
   ``|u| ≤ u_max``.
3. wheel limits, as a motor driver has them (Nav2 / ros2_control): a differential drive's
   command becomes wheel-rate setpoints by the controller's model
   (:meth:`~diffwmr.DiffDrive.wheel_rates`), each wheel rate-limited by
   ``wheel_accel_max dt`` and clipped to ``wheel_speed_max``, and back to ``(v, ω)`` by the
   same model; an Ackermann drive's steering angle rate-limited by ``steer_rate_max dt``
   and clipped to the model's ``alpha_max``.
4. lag ``τ u̇* + u* = u`` (unit DC gain): under ``"euler"``/``"rk4"`` one exact
   zero-order-hold update per step, the output then held (the book's); under ``"exact"``
   it acts continuously inside the hold (:mod:`diffwmr.plant`).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffwmr.layout import command_like
from diffwmr.validation import check_delay_steps, check_option_int, check_option_nonnegative


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Delay:
    """A transport delay of ``steps`` control steps, at most ``max_steps``.

    ``steps`` is data (an array: traceable, vmappable, so a batch of scenarios can have
    different delays): integers, or floats for a delay that is not a whole number of control
    periods (``integrator="exact"``); ``max_steps`` is static and sizes the command buffer.
    """

    steps: Any
    max_steps: int = dataclasses.field(metadata=dict(static=True))


class Actuator(NamedTuple):
    """Actuator limits and dynamics, each ``None`` (absent) or per command channel (2,).

    Attributes:
        u_max: saturation ``|u_i| ≤ u_max_i`` (m/s; rad/s or rad).
        rate_max: rate limit ``|u̇_i| ≤ rate_max_i`` (per second).
        tau: time constants ``τ`` of the first-order command lag (s); 0 is a pass-through.
        delay: transport delay in control steps: a non-negative number (a fraction needs
            ``integrator="exact"``), or a :class:`Delay` (needed when the delay is traced,
            e.g. batched over scenarios).
        wheel_speed_max: a differential drive's wheel-rate limit (rad/s), both wheels or
            ``(right, left)``.
        wheel_accel_max: its wheel acceleration limit (rad/s²), both or ``(right, left)``.
        steer_rate_max: an Ackermann drive's steering-rate limit (rad/s), a scalar.
    """

    u_max: Any = None
    rate_max: Any = None
    tau: Any = None
    delay: Any = None
    wheel_speed_max: Any = None
    wheel_accel_max: Any = None
    steer_rate_max: Any = None


DRIVE_KEYS = {"wheel_speed_max": "a DiffDrive", "wheel_accel_max": "a DiffDrive",
              "steer_rate_max": "an Ackermann"}  # fmt: skip
"""The limits that only one drive has, with the plant that has them."""


class ActuatorState(NamedTuple):
    """The actuator's memory, only for the stages in use (``None`` otherwise), each a pair of
    channel scalars (the layout rule of :mod:`diffwmr._xla`): the lag's output ``u*``, the last
    command after the rate limit, the last wheel-rate setpoints, the last steering angle, the
    last limited command (``held``: a fractional delay holds it for the start of the next
    hold), and with a delay the ``queue`` of the ``max_steps + 1`` latest commands, newest
    first."""

    filtered: Any = None
    applied: Any = None
    queue: Any = None
    wheels: Any = None
    steering: Any = None
    held: Any = None


class Hold(NamedTuple):
    """What the plant receives over one control period under ``integrator="exact"``: the
    lag's input ``earlier`` over the first ``split`` of the period and ``later`` over the
    rest (``split`` ``None``: ``later`` over all of it). Pairs of scalars."""

    earlier: Any
    later: Any
    split: Any


def is_fractional(delay):
    """Whether ``delay`` (as :func:`resolve` leaves it) may be a fraction of a step: its
    steps are floats."""
    return isinstance(delay, Delay) and jnp.issubdtype(jnp.result_type(delay.steps), jnp.floating)


def _as_delay(delay):
    if isinstance(delay, Delay):
        steps = delay.steps
        max_steps = check_option_int("Delay.max_steps", delay.max_steps, minimum=0)
    elif isinstance(delay, numbers.Integral) and not isinstance(delay, bool):
        steps = max_steps = check_option_int("Actuator.delay", delay, minimum=0)
    elif isinstance(delay, numbers.Real) and not isinstance(delay, bool):
        steps = check_option_nonnegative("Actuator.delay", delay, "control steps")
        max_steps = math.ceil(steps)
    else:
        raise TypeError(
            "Actuator.delay must be a number >= 0 or a Delay(steps, max_steps) (a traced "
            f"or batched delay needs the static max_steps), got {type(delay).__name__}"
        )
    check_delay_steps("delay", steps, max_steps)
    return Delay(steps, max_steps)


def resolve(actuator):
    """``actuator`` with a numeric delay turned into a :class:`Delay` (call before ``jit``)."""
    if actuator is None or actuator.delay is None:
        return actuator
    return actuator._replace(delay=_as_delay(actuator.delay))


def _pair(u):
    return u[0], u[1]


def channels(value):
    """A per-channel value (a scalar for both, or a pair) as a pair of scalars."""
    return _pair(jnp.broadcast_to(jnp.asarray(value), (2,)))


def init(actuator, u0):
    """Actuator state for a plant whose last command was ``u0`` (2,) — zero for a robot at rest."""
    if actuator is None:
        return ActuatorState()
    queue = None
    if actuator.delay is not None:
        queue = (_pair(u0),) * (_as_delay(actuator.delay).max_steps + 1)
    wheels = None
    if actuator.wheel_accel_max is not None:
        wheels = (jnp.zeros_like(u0[0]),) * 2  # wheel rates at rest (u0 is a robot at rest)
    used = lambda stage: None if stage is None else _pair(u0)
    return ActuatorState(
        filtered=used(actuator.tau),
        applied=used(actuator.rate_max),
        queue=queue,
        wheels=wheels,
        steering=None if actuator.steer_rate_max is None else u0[1],
        held=_pair(u0) if is_fractional(actuator.delay) else None,
    )


def _delayed(delay, queue, u):
    """The queue with ``u`` pushed, and the command that reaches the actuator now: the one
    ``⌊steps⌋`` steps old, with the fraction of a step it arrives after the hold began
    (``None`` for an integer delay)."""
    queue = (u, *queue[:-1])
    steps = jnp.clip(jnp.asarray(delay.steps), 0, delay.max_steps)
    whole, split = steps, None
    if is_fractional(delay):
        whole = jnp.floor(steps)
        split = steps - whole
    whole = whole.astype(int)
    for j in range(1, delay.max_steps + 1):
        u = tuple(jnp.where(whole == j, new, old) for new, old in zip(queue[j], u))
    return queue, u, split


def _rate_limited(u, previous, rate, dt):
    return tuple(p + jnp.clip(c - p, -r * dt, r * dt) for c, p, r in zip(u, previous, rate))


def _wheel_limited(actuator, state, u, dt, nominal):
    """Stage 3 on ``u`` (a pair): ``(u, wheels, steering)``."""
    wheels, steering = state.wheels, state.steering
    if actuator.wheel_speed_max is not None or actuator.wheel_accel_max is not None:
        nominal = getattr(nominal, "nominal", nominal)  # a WheelMismatch's controller model
        rates = nominal.wheel_rates(*u)
        if actuator.wheel_accel_max is not None:
            rates = _rate_limited(rates, wheels, channels(actuator.wheel_accel_max), dt)
        if actuator.wheel_speed_max is not None:
            top = channels(actuator.wheel_speed_max)
            rates = tuple(jnp.clip(w, -m, m) for w, m in zip(rates, top))
        wheels = None if wheels is None else rates
        u = nominal.from_wheel_rates(*rates)
    if actuator.steer_rate_max is not None:
        alpha = _rate_limited(u[1:], (steering,), (actuator.steer_rate_max,), dt)[0]
        steering = jnp.clip(alpha, -nominal.alpha_max, nominal.alpha_max)
        u = (u[0], steering)
    return u, wheels, steering


def setpoint(actuator, state, u, dt, nominal=None):
    """Stages 1–3 on the command ``u`` (a pair, or (2,)) over one step of ``dt`` seconds,
    ``nominal`` the controller's model (for the wheel limits).

    Returns:
        ``(hold, new_state)``: the lag's input over this control period (:class:`Hold`) and
        the state (its ``filtered`` unchanged: the lag is the caller's).
    """
    queue, split, u = state.queue, None, _pair(u)
    if actuator.delay is not None:
        queue, u, split = _delayed(_as_delay(actuator.delay), queue, u)
    applied = state.applied
    if actuator.rate_max is not None:
        u = applied = _rate_limited(u, applied, channels(actuator.rate_max), dt)
    if actuator.u_max is not None:
        u = tuple(jnp.clip(c, -m, m) for c, m in zip(u, channels(actuator.u_max)))
        applied = applied if applied is None else u
    u, wheels, steering = _wheel_limited(actuator, state, u, dt, nominal)
    held = state.held
    hold = Hold(u if held is None else held, u, split)
    held = held if held is None else u
    new = state._replace(applied=applied, queue=queue, wheels=wheels, steering=steering, held=held)
    return hold, new


def apply(actuator, state, u, dt, nominal=None):
    """Pass the command ``u`` (2,) through the actuator over one step of ``dt`` seconds, the
    lag updated once and held (``integrator="euler"``/``"rk4"``); ``nominal``: the
    controller's model, for the wheel limits.

    Works channel by channel on scalars; ``u`` a :class:`~diffwmr.layout.Command` (the
    rollout's) gives one back, a (2,) array is stacked once at the end.

    Returns:
        ``(u_applied, new_state)``.
    """
    if actuator is None:
        return u, state
    hold, state = setpoint(actuator, state, u, dt, nominal)
    out = hold.later
    if actuator.tau is not None:
        tau = channels(actuator.tau)
        out = tuple(_lag(c, m, t, dt) for c, m, t in zip(out, state.filtered, tau))
        state = state._replace(filtered=out)
    return command_like(u, *out), state


def lag_decay(tau, h):
    """``e^{−h/τ}`` of the lag over ``h`` seconds (0 for ``τ = 0``, a pass-through), finite
    in value and gradient."""
    active = tau > 0
    return jnp.where(active, jnp.exp(-h / jnp.where(active, tau, 1.0)), 0.0)


def _lag(command, memory, tau, dt):
    """One exact zero-order-hold step of ``τ u̇* + u* = u`` (``τ = 0``: pass-through)."""
    a = lag_decay(tau, dt)
    return a * memory + (1.0 - a) * command
