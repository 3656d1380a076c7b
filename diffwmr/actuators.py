"""The plant's actuators: transport delay, first-order command filter (book 3.2.2), rate
limits, saturation.

Every stage is optional; a stage left ``None`` is absent from the pytree and costs nothing.
The stages act in this order on the command ``u`` (2,) the plant takes:
delay of ``n`` steps (the command computed at step ``k`` reaches the actuator at step
``k + n``; before that the plant holds its initial command) → filter ``τ_f u̇* + u* = u``
(exact zero-order-hold discretisation, unit DC gain) → rate limit ``|Δu*| ≤ rate_max dt`` →
saturation ``|u*| ≤ u_max``.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffwmr.layout import command_like
from diffwmr.validation import check_integers, check_option_int


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Delay:
    """A transport delay of ``steps`` control steps, at most ``max_steps``.

    ``steps`` is data (an integer array: traceable, vmappable, so a batch of scenarios can
    have different delays); ``max_steps`` is static and sizes the command buffer.
    """

    steps: Any
    max_steps: int = dataclasses.field(metadata=dict(static=True))


class Actuator(NamedTuple):
    """Actuator limits and dynamics, each (2,) per command channel or ``None`` (absent).

    Attributes:
        u_max: saturation ``|u_i| ≤ u_max_i`` (m/s; rad/s or rad).
        rate_max: rate limit ``|u̇_i| ≤ rate_max_i`` (per second).
        tau: time constants ``τ_f`` of the first-order command filter (s); 0 is a pass-through.
        delay: transport delay in control steps: a non-negative Python integer, or a
            :class:`Delay` (needed when the delay is traced, e.g. batched over scenarios).
    """

    u_max: Any = None
    rate_max: Any = None
    tau: Any = None
    delay: Any = None


class ActuatorState(NamedTuple):
    """The actuator's memory, only for the stages in use (``None`` otherwise): the filter
    output ``u*`` and the last applied command (for the rate limit), each a pair of channel
    scalars, and with a delay the ``queue`` of the ``max_steps + 1`` latest commands (pairs),
    newest first.

    Channels are kept as separate scalars rather than (2,) vectors (the layout rule of
    :mod:`diffwmr._xla`).
    """

    filtered: Any = None
    applied: Any = None
    queue: Any = None


def _as_delay(delay):
    if isinstance(delay, Delay):
        steps = delay.steps
        max_steps = check_option_int("Delay.max_steps", delay.max_steps, minimum=0)
    elif isinstance(delay, numbers.Integral) and not isinstance(delay, bool):
        steps = max_steps = check_option_int("Actuator.delay", delay, minimum=0)
    else:
        raise TypeError(
            "Actuator.delay must be a non-negative int or a Delay(steps, max_steps) (a traced "
            f"or batched delay needs the static max_steps), got {type(delay).__name__}"
        )
    check_integers("delay", steps, 0, max_steps, "steps")
    return Delay(steps, max_steps)


def resolve(actuator):
    """``actuator`` with an integer delay turned into a :class:`Delay` (call before ``jit``)."""
    if actuator is None or actuator.delay is None:
        return actuator
    return actuator._replace(delay=_as_delay(actuator.delay))


def _pair(u):
    return u[0], u[1]


def init(actuator, u0):
    """Actuator state for a plant whose last command was ``u0`` (2,) — zero for a robot at rest."""
    if actuator is None:
        return ActuatorState()
    queue = None
    if actuator.delay is not None:
        queue = (_pair(u0),) * (_as_delay(actuator.delay).max_steps + 1)
    return ActuatorState(
        filtered=None if actuator.tau is None else _pair(u0),
        applied=None if actuator.rate_max is None else _pair(u0),
        queue=queue,
    )


def apply(actuator, state, u, dt):
    """Pass the command ``u`` (2,) through the actuator over one step of ``dt`` seconds.

    Works channel by channel on scalars; ``u`` a :class:`~diffwmr.layout.Command` (the
    rollout's) gives one back, a (2,) array is stacked once at the end.

    Returns:
        ``(u_applied, new_state)``.
    """
    if actuator is None:
        return u, state
    like, u = u, _pair(u)
    queue = state.queue
    if actuator.delay is not None:
        delay = _as_delay(actuator.delay)
        queue = (u, *queue[:-1])
        steps = jnp.clip(jnp.asarray(delay.steps, int), 0, delay.max_steps)
        for j in range(1, delay.max_steps + 1):
            u = tuple(jnp.where(steps == j, new, old) for new, old in zip(queue[j], u))
    filtered = state.filtered
    if actuator.tau is not None:
        tau = _pair(jnp.broadcast_to(jnp.asarray(actuator.tau), (2,)))
        u = tuple(_lag(c, m, t, dt) for c, m, t in zip(u, filtered, tau))
        filtered = u
    applied = state.applied
    if actuator.rate_max is not None:
        rate = _pair(jnp.broadcast_to(jnp.asarray(actuator.rate_max), (2,)))
        u = tuple(p + jnp.clip(c - p, -r * dt, r * dt) for c, p, r in zip(u, applied, rate))
    if actuator.u_max is not None:
        u_max = _pair(jnp.broadcast_to(jnp.asarray(actuator.u_max), (2,)))
        u = tuple(jnp.clip(c, -m, m) for c, m in zip(u, u_max))
    if applied is not None:
        applied = u
    return command_like(like, *u), ActuatorState(filtered=filtered, applied=applied, queue=queue)


def _lag(command, memory, tau, dt):
    """One exact zero-order-hold step of ``τ u̇* + u* = u`` (``τ = 0``: pass-through)."""
    active = tau > 0
    a = jnp.where(active, jnp.exp(-dt / jnp.where(active, tau, 1.0)), 0.0)
    return a * memory + (1.0 - a) * command
