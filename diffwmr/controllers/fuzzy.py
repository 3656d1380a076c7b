"""Takagi–Sugeno fuzzy trajectory tracking (book 3.3).

With the command split ``v = v_ref cos e_φ + v_fb``, ``ω = ω_ref + ω_fb``, the robot-frame
tracking error (:func:`~diffwmr.controllers.base.robot_frame_error`) obeys the quasi-LPV model

    ``ė = A(z) e + B u_fb``,   ``A(z) = [[0, z_1, 0], [−z_1, 0, z_2], [0, 0, 0]]``,
    ``B = [[−1, 0], [0, 0], [0, −1]]``,

(up to the terms ``ω_fb e_y``, ``−ω_fb e_x``, small near zero error) with the premise
variables ``z_1 = ω_ref`` and ``z_2 = v_ref sin e_φ / e_φ``. Sector nonlinearity covers each
``z_j ∈ [z_j,min, z_j,max]`` exactly by ``z_j = M_j,min z_j,min + M_j,max z_j,max`` with
``M_j,max = (z_j − z_j,min)/(z_j,max − z_j,min)``, ``M_j,min = 1 − M_j,max``; the four vertex
models ``A_i = A(z_i)`` are blended by the normalised memberships ``h_i = M_1 M_2`` and the
parallel distributed compensation is

    ``u_fb = −Σ_i h_i(z) K_i e``.

By default each vertex gain is the linear tracking law (Example 3.9) designed for that vertex:
``−K_i e = (K_x e_x, K_y e_y + K_φ e_φ)`` with ``K_x = K_φ = 2ζ√(z_1² + g z_2²)``,
``K_y = g z_2``, which places the vertex model's poles at ``−2ζa``, ``−ζa ± a√(ζ² − 1)``,
``a = √(z_1² + g z_2²)``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr._math import sinc
from diffwmr.controllers.base import (
    Controller,
    heading_error_cos,
    register,
    robot_frame_error,
    stateless_init,
)
from diffwmr.controllers.tracking import gain_schedule
from diffwmr.references import FigureEight

#: Vertex order: ``(z_1, z_2)`` = (min, min), (min, max), (max, min), (max, max).
VERTICES = ((0, 0), (0, 1), (1, 0), (1, 1))


class FuzzyGains(NamedTuple):
    """Takagi–Sugeno law: the sector bounds and one gain per vertex (all differentiable).

    Attributes:
        omega_bounds: (2,) ``[ω_ref,min, ω_ref,max]`` (rad/s).
        z2_bounds: (2,) bounds of ``v_ref sin e_φ/e_φ`` (m/s).
        K: (4, 2, 3) vertex gains in :data:`VERTICES` order, ``u_fb = −Σ h_i K_i e``.
    """

    omega_bounds: Any
    z2_bounds: Any
    K: Any


def vertex_model(omega_ref, z2):
    """The error model's ``A(z)`` (3, 3) at the premise values ``(ω_ref, z_2)``; ``B`` (3, 2)."""
    zero = jnp.zeros_like(omega_ref)
    A = jnp.stack(
        [
            jnp.stack([zero, omega_ref, zero]),
            jnp.stack([-omega_ref, zero, z2]),
            jnp.stack([zero, zero, zero]),
        ]
    )
    return A, jnp.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]], A.dtype)


def vertices(gains):
    """The four vertex premise values ``(z_1, z_2)`` as a (4, 2) array."""
    w, z = jnp.asarray(gains.omega_bounds), jnp.asarray(gains.z2_bounds)
    return jnp.stack([jnp.stack([w[i], z[j]]) for i, j in VERTICES])


def memberships(omega_bounds, z2_bounds, omega_ref, z2):
    """Normalised memberships ``h_i`` (4,) of the premise ``(ω_ref, z_2)`` (sector
    nonlinearity; a premise outside its bounds is clipped onto them)."""

    def weights(z, bounds):
        lo, hi = bounds[0], bounds[1]
        m_hi = jnp.clip((z - lo) / (hi - lo), 0.0, 1.0)
        return jnp.stack([1.0 - m_hi, m_hi])

    m1 = weights(omega_ref, jnp.asarray(omega_bounds))
    m2 = weights(z2, jnp.asarray(z2_bounds))
    h = jnp.stack([m1[i] * m2[j] for i, j in VERTICES])
    return h / jnp.sum(h)


def linear_vertex_gains(omega_bounds, z2_bounds, zeta=0.9, g=85.0):
    """Vertex gains of the linear law (Example 3.9) designed at each vertex: (4, 2, 3).

    ``K_i = −[[K_x, 0, 0], [0, K_y, K_φ]]`` with the gain schedule of
    :func:`~diffwmr.controllers.tracking.gain_schedule` at ``(v_ref, ω_ref) = (z_2, z_1)``;
    ``eig(A_i − B K_i) = {−2ζa, −ζa ± a√(ζ² − 1)}``, ``a = √(z_1² + g z_2²)``.
    """
    z = vertices(FuzzyGains(omega_bounds, z2_bounds, None))

    def one(zi):
        Kx, Ky, Kphi = gain_schedule(zeta, g, zi[1], zi[0])
        zero = jnp.zeros_like(Kx)
        return -jnp.stack([jnp.stack([Kx, zero, zero]), jnp.stack([zero, Ky, Kphi])])

    return jax.vmap(one)(z)


def premise_bounds(reference, T, samples=2001):
    """Sector bounds of the premise variables over a reference on ``[0, T]``.

    ``ω_ref`` ranges over its sampled minimum and maximum; ``z_2 = v_ref sin e_φ/e_φ`` over
    ``[0, max v_ref]`` (``sin e_φ/e_φ ∈ [0, 1]`` for ``|e_φ| ≤ π``; forward references).

    Returns:
        ``(omega_bounds, z2_bounds)``, two (2,) NumPy arrays.
    """
    ref = jax.jit(jax.vmap(reference.sample))(jnp.linspace(0.0, T, samples))
    omega, v = np.asarray(ref.omega), np.asarray(ref.v)
    return np.array([omega.min(), omega.max()]), np.array([min(0.0, v.min()), v.max()])


def fuzzy_gains(reference=None, T=30.0, zeta=0.9, g=85.0):
    """:class:`FuzzyGains` for a reference on ``[0, T]`` (default: the book's figure eight
    over 30 s) with the linear-law vertex design of parameters ``zeta, g``."""
    reference = FigureEight() if reference is None else reference
    omega_bounds, z2_bounds = premise_bounds(reference, T)
    K = linear_vertex_gains(jnp.asarray(omega_bounds), jnp.asarray(z2_bounds), zeta, g)
    return FuzzyGains(omega_bounds, z2_bounds, np.asarray(K))


def _check_fuzzy(gains):
    for name in ("omega_bounds", "z2_bounds"):
        try:
            b = np.asarray(getattr(gains, name), dtype=float)
        except Exception:  # a tracer: checked where it is concrete
            continue
        if b.shape[-1:] != (2,) or np.any(b[..., 1] <= b[..., 0]):
            raise ValueError(f"gain {name} must be [min, max] with min < max, got {b!r}")
    try:
        shape = np.shape(gains.K)
    except Exception:
        return
    if tuple(shape[-3:]) != (4, 2, 3):
        raise ValueError(f"gain K must have shape (4, 2, 3), got {shape}")


@register("fuzzy_tracking")
def fuzzy_tracking():
    """Takagi–Sugeno fuzzy tracking with parallel distributed compensation (book 3.3).

    ``u = (v_ref cos e_φ, ω_ref) − Σ_i h_i(z) K_i e`` with ``z = (ω_ref, v_ref sin e_φ/e_φ)``;
    see the module docstring. Default gains: :func:`fuzzy_gains` for the book's figure eight
    (``ζ = 0.9``, ``g = 85``).
    """

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        e = robot_frame_error(q, ref.pose)
        h = memberships(gains.omega_bounds, gains.z2_bounds, ref.omega, ref.v * sinc(e[2]))
        u_fb = -jnp.einsum("i,ijk,k->j", h, jnp.asarray(gains.K), e)
        return jnp.stack([ref.v * heading_error_cos(q, ref.pose), ref.omega]) + u_fb, state

    return Controller(stateless_init, step, fuzzy_gains(), check=_check_fuzzy)
