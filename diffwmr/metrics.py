"""Costs on one :class:`~diffwmr.Rollout` against its reference (vmap for batches).

Integrals are rectangle sums over the samples ``k = 0 … steps`` times ``dt``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffwmr._math import safe_norm, wrap_angle


class Errors(NamedTuple):
    """Errors at every sample: ``position`` (steps+1,) m, ``heading`` (steps+1,) rad."""

    position: jax.Array
    heading: jax.Array


def errors(rollout, reference):
    """Position distance and wrapped heading error to ``reference.sample(t)`` at every sample."""
    ref = jax.vmap(reference.sample)(rollout.t)
    q = rollout.q
    return Errors(
        position=safe_norm(ref.x - q[:, 0], ref.y - q[:, 1]),
        heading=wrap_angle(ref.phi - q[:, 2]),
    )


def _dt(rollout):
    return rollout.t[1] - rollout.t[0]


def ise(rollout, reference, heading_weight=0.0):
    """Integral of squared error ``∫ (e_pos² + w e_φ²) dt`` (m²·s)."""
    e = errors(rollout, reference)
    return jnp.sum(e.position**2 + heading_weight * e.heading**2) * _dt(rollout)


def itae(rollout, reference, heading_weight=0.0):
    """Integral of time-weighted absolute error ``∫ t (|e_pos| + w |e_φ|) dt`` (m·s²)."""
    e = errors(rollout, reference)
    return jnp.sum(rollout.t * (e.position + heading_weight * jnp.abs(e.heading))) * _dt(rollout)


def rms_error(rollout, reference):
    """Root-mean-square position error over the run (m)."""
    return jnp.sqrt(jnp.mean(errors(rollout, reference).position ** 2))


def max_error(rollout, reference):
    """Largest position error over the run (m)."""
    return jnp.max(errors(rollout, reference).position)


def final_pose_error(rollout, reference):
    """``(position error, |heading error|)`` at the last sample (m, rad)."""
    e = errors(rollout, reference)
    return e.position[-1], jnp.abs(e.heading[-1])


def effort(rollout, weights=(1.0, 1.0)):
    """Control effort ``∫ (w_0 u_0² + w_1 u_1²) dt``."""
    return jnp.sum(jnp.asarray(weights) * rollout.u**2) * _dt(rollout)


def smoothness(rollout, weights=(1.0, 1.0)):
    """Command roughness ``Σ w |Δu|² / dt`` (the integral of the squared command rate)."""
    du = jnp.diff(rollout.u, axis=0)
    return jnp.sum(jnp.asarray(weights) * du**2) / _dt(rollout)


def settling_time(rollout, reference, tolerance):
    """First time after which the position error stays ``≤ tolerance`` (s); ``inf`` if the
    last sample is outside (a non-finite error counts as outside)."""
    return _settling(errors(rollout, reference).position, tolerance, _dt(rollout))


def _settling(position, tolerance, dt):
    outside = ~(position <= tolerance)
    k = jnp.arange(outside.shape[0])
    settled_at = jnp.max(jnp.where(outside, k, -1)) + 1
    return jnp.where(outside[-1], jnp.inf, settled_at * dt)


def saturation_time(rollout, u_max, rtol=1e-9):
    """Time the applied command spends at a saturation level ``|u_i| ≥ u_max_i`` on any
    channel (s). ``u_max``: (2,), ``inf`` for a channel without a limit."""
    u_max = jnp.asarray(u_max)
    saturated = jnp.any(jnp.abs(rollout.u) >= u_max * (1.0 - rtol), axis=-1)
    return jnp.sum(saturated) * _dt(rollout)


class Criteria(NamedTuple):
    """When a scenario succeeds, and when it diverges (plain numbers, not traced).

    Attributes:
        tolerance: success needs the position error ``≤ tolerance`` (m) …
        settle_time: … at every sample from ``settle_time`` (s) to the end.
        heading_tolerance: if set, also ``|e_φ| ≤ heading_tolerance`` (rad) from then on.
        bound: a run whose position error ever exceeds ``bound`` (m), or whose poses or
            commands are ever non-finite, has diverged; a diverged run is a failure.
        u_max: (2,) saturation levels for :func:`saturation_time`, or ``None`` (not counted).
    """

    tolerance: float = 0.05
    settle_time: float = 0.0
    heading_tolerance: float | None = None
    bound: float = 10.0
    u_max: tuple | None = None


class ScenarioMetrics(NamedTuple):
    """The metrics of one run (all scalars; vmap for a batch); see :func:`scenario_metrics`."""

    rms_error: jax.Array
    max_error: jax.Array
    final_position_error: jax.Array
    final_heading_error: jax.Array
    settling_time: jax.Array
    saturation_time: jax.Array
    success: jax.Array
    diverged: jax.Array


def diverged(rollout, reference, bound):
    """Whether the run left ``bound`` (position error, m) or went non-finite anywhere."""
    return _diverged(rollout, errors(rollout, reference).position, bound)


def _diverged(rollout, position, bound):
    finite = jnp.all(jnp.isfinite(rollout.q)) & jnp.all(jnp.isfinite(rollout.u))
    return ~finite | ~jnp.all(position <= bound)


def scenario_metrics(rollout, reference, criteria=None):
    """Tracking errors, settling and saturation time, success and divergence of one run.

    Args:
        rollout: an unbatched :class:`~diffwmr.Rollout`.
        reference: the reference it tracked.
        criteria: :class:`Criteria` (default: ``Criteria()``).
    Returns:
        :class:`ScenarioMetrics`; ``success`` is False for every diverged run.
    """
    criteria = Criteria() if criteria is None else criteria
    e = errors(rollout, reference)
    late = rollout.t >= criteria.settle_time - 1e-9 * _dt(rollout)
    inside = e.position <= criteria.tolerance
    if criteria.heading_tolerance is not None:
        inside = inside & (jnp.abs(e.heading) <= criteria.heading_tolerance)
    gone = _diverged(rollout, e.position, criteria.bound)
    if criteria.u_max is None:
        sat = jnp.zeros((), rollout.u.dtype)
    else:
        sat = saturation_time(rollout, criteria.u_max)
    return ScenarioMetrics(
        rms_error=jnp.sqrt(jnp.mean(e.position**2)),
        max_error=jnp.max(e.position),
        final_position_error=e.position[-1],
        final_heading_error=jnp.abs(e.heading[-1]),
        settling_time=_settling(e.position, criteria.tolerance, _dt(rollout)),
        saturation_time=sat,
        success=~gone & jnp.all(inside | ~late),
        diverged=gone,
    )
