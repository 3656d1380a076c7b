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
