"""NaN-free numerics: every function here is finite in value AND gradient everywhere.

The double-``where`` pattern is used throughout: the unsafe branch is evaluated on a
substituted, harmless input wherever it would be singular, so its (unused) gradient is
finite and ``jnp.where`` never multiplies a NaN by zero.
"""

from __future__ import annotations

import jax.numpy as jnp

# the vectorised kernels, re-exported: the laws import all their numerics from here
from diffwmr._kernels import arctan, arctan2, cos, sin, sincos, tan  # noqa: F401

_TINY = 1e-12


def wrap_angle(a):
    """Map an angle (rad) to ``[-π, π)``; the book's heading wrap.

    ``a − 2π ⌊(a + π)/2π⌋`` with a final fix-up of rounding at the ends; ``floor`` vectorises
    where ``fmod`` is a scalar libm call on XLA:CPU.
    """
    w = a - 2.0 * jnp.pi * jnp.floor((a + jnp.pi) * (0.5 / jnp.pi))
    w = jnp.where(w < -jnp.pi, w + 2.0 * jnp.pi, w)
    return jnp.where(w >= jnp.pi, w - 2.0 * jnp.pi, w)


def safe_sqrt(r2, eps=_TINY):
    """``√r2`` of a squared length ``r2 ≥ 0``, with gradient 0 (not inf or NaN) at 0."""
    small = r2 < eps * eps
    return jnp.where(small, 0.0, jnp.sqrt(jnp.where(small, 1.0, r2)))


def safe_norm(x, y, eps=_TINY):
    """``√(x² + y²)`` with gradient 0 (not NaN) at the origin."""
    return safe_sqrt(x * x + y * y, eps)


def safe_atan2(y, x, eps=_TINY):
    """``atan2(y, x)`` that returns 0 with zero gradient at ``(0, 0)``."""
    small = x * x + y * y < eps * eps
    return jnp.where(small, 0.0, arctan2(jnp.where(small, 0.0, y), jnp.where(small, 1.0, x)))


def safe_div(num, den, eps=_TINY):
    """``num / den``, returning 0 (gradient 0) where ``|den| < eps``."""
    small = jnp.abs(den) < eps
    return jnp.where(small, 0.0, num / jnp.where(small, 1.0, den))


def sinc(x):
    """``sin(x)/x`` with its Taylor series near 0 (value 1, gradient 0 at 0)."""
    small = jnp.abs(x) < 1e-4
    xs = jnp.where(small, 1.0, x)
    return jnp.where(small, 1.0 - x * x / 6.0, sin(xs) / xs)


def fold_half(e):
    """``arctan(tan e)``: fold an angle into ``[-π/2, π/2]`` (book 3.13).

    Computed without ``tan`` so it is finite at ``e = ±π/2``.
    """
    return e - jnp.pi * jnp.round(e / jnp.pi)


def smooth_clip(x, lo, hi, sharpness=50.0):
    """Softplus-smoothed ``clip(x, lo, hi)`` for gradient tuning (→ clip as sharpness → ∞)."""
    x = hi - jnp.logaddexp(0.0, sharpness * (hi - x)) / sharpness
    return lo + jnp.logaddexp(0.0, sharpness * (x - lo)) / sharpness


def smooth_step(x, temperature):
    """Sigmoid ``σ(x / temperature)``: the smooth stand-in for ``x > 0`` used by switching laws."""
    return 0.5 * (1.0 + jnp.tanh(0.5 * x / temperature))


def switch(x, temperature=None):
    """The weight of a switching law: ``[x > 0]`` (0. or 1.) when ``temperature`` is None,
    else :func:`smooth_step` — the hard law is the limit ``temperature → 0``.
    """
    if temperature is None:
        x = jnp.asarray(x)
        return (x > 0).astype(jnp.result_type(x.dtype, float))
    return smooth_step(x, temperature)
