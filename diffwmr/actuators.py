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
import numpy as np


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
    """Filter memory ``u*`` and the last applied command (for the rate limit), each (2,), and
    with a delay the ``queue`` (max_steps+1, 2) of the latest commands, newest first."""

    filtered: Any
    applied: Any
    queue: Any = None


def _as_delay(delay):
    if isinstance(delay, Delay):
        steps, max_steps = delay.steps, delay.max_steps
    elif isinstance(delay, numbers.Integral) and not isinstance(delay, bool):
        steps, max_steps = delay, delay
    else:
        raise TypeError(
            "Actuator.delay must be a non-negative int or a Delay(steps, max_steps) (a traced "
            f"or batched delay needs the static max_steps), got {type(delay).__name__}"
        )
    if not isinstance(max_steps, numbers.Integral) or max_steps < 0:
        raise ValueError(f"Delay.max_steps must be a non-negative integer, got {max_steps!r}")
    if not isinstance(steps, jax.core.Tracer):
        value = np.asarray(steps)
        if np.any(value < 0) or np.any(value > max_steps) or np.any(value != np.round(value)):
            raise ValueError(f"delay must be an integer in [0, {max_steps}] steps, got {steps!r}")
    return Delay(steps, int(max_steps))


def resolve(actuator):
    """``actuator`` with an integer delay turned into a :class:`Delay` (call before ``jit``)."""
    if actuator is None or actuator.delay is None:
        return actuator
    return actuator._replace(delay=_as_delay(actuator.delay))


def init(actuator, u0):
    """Actuator state for a plant whose last command was ``u0`` (2,) — zero for a robot at rest."""
    queue = None
    if actuator is not None and actuator.delay is not None:
        length = _as_delay(actuator.delay).max_steps + 1
        queue = jnp.broadcast_to(u0, (length, *jnp.shape(u0)))
    return ActuatorState(filtered=u0, applied=u0, queue=queue)


def apply(actuator, state, u, dt):
    """Pass the command ``u`` (2,) through the actuator over one step of ``dt`` seconds.

    Returns:
        ``(u_applied, new_state)``.
    """
    if actuator is None:
        return u, state
    queue = state.queue
    if actuator.delay is not None:
        delay = _as_delay(actuator.delay)
        queue = jnp.concatenate([u[None], queue[:-1]])
        u = queue[jnp.clip(jnp.asarray(delay.steps, int), 0, delay.max_steps)]
    if actuator.tau is not None:
        tau = jnp.asarray(actuator.tau)
        active = tau > 0
        a = jnp.where(active, jnp.exp(-dt / jnp.where(active, tau, 1.0)), 0.0)
        u = a * state.filtered + (1.0 - a) * u
    filtered = u
    if actuator.rate_max is not None:
        step = jnp.asarray(actuator.rate_max) * dt
        u = state.applied + jnp.clip(u - state.applied, -step, step)
    if actuator.u_max is not None:
        u_max = jnp.asarray(actuator.u_max)
        u = jnp.clip(u, -u_max, u_max)
    return u, ActuatorState(filtered=filtered, applied=u, queue=queue)
