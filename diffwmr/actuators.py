"""The plant's actuators: first-order command filter (book 3.2.2), rate limits, saturation.

Every stage is optional; a stage left ``None`` is absent from the pytree and costs nothing.
The stages act in this order on the command ``u`` (2,) the plant takes:
filter ``τ_f u̇* + u* = u`` (exact zero-order-hold discretisation, unit DC gain) → rate limit
``|Δu*| ≤ rate_max dt`` → saturation ``|u*| ≤ u_max``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp


class Actuator(NamedTuple):
    """Actuator limits and dynamics, each (2,) per command channel or ``None`` (absent).

    Attributes:
        u_max: saturation ``|u_i| ≤ u_max_i`` (m/s; rad/s or rad).
        rate_max: rate limit ``|u̇_i| ≤ rate_max_i`` (per second).
        tau: time constants ``τ_f`` of the first-order command filter (s); 0 is a pass-through.
    """

    u_max: Any = None
    rate_max: Any = None
    tau: Any = None


class ActuatorState(NamedTuple):
    """Filter memory ``u*`` and the last applied command (for the rate limit), each (2,)."""

    filtered: Any
    applied: Any


def init(actuator, u0):
    """Actuator state for a plant whose last command was ``u0`` (2,) — zero for a robot at rest."""
    del actuator
    return ActuatorState(filtered=u0, applied=u0)


def apply(actuator, state, u, dt):
    """Pass the command ``u`` (2,) through the actuator over one step of ``dt`` seconds.

    Returns:
        ``(u_applied, new_state)``.
    """
    if actuator is None:
        return u, state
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
    return u, ActuatorState(filtered=filtered, applied=u)
