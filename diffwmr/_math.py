"""NaN-free numerics: every function here is finite in value AND gradient everywhere.

The double-``where`` pattern is used throughout: the unsafe branch is evaluated on a
substituted, harmless input wherever it would be singular, so its (unused) gradient is
finite and ``jnp.where`` never multiplies a NaN by zero.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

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


# --- Vectorisable transcendental functions -------------------------------------------------
# XLA:CPU lowers sin, cos, tan, atan, atan2 and fmod to one scalar libm call per element:
# measured here at 5–10 ns each, 3–6x slower than the rest of a control step put together.
# The versions below use only +, ×, ÷, floor and select, which XLA vectorises (AVX-512):
# Cody–Waite range reduction and polynomials, accurate to about 1 ulp in float32 and float64
# (tests/test_math.py), with exact derivatives through custom_jvp.


def _is_f64(x):
    return x.dtype == jnp.float64


def _float(x):
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def _horner(z, coefficients):
    acc = jnp.full_like(z, coefficients[-1])
    for c in reversed(coefficients[:-1]):
        acc = acc * z + c
    return acc


# Minimax coefficients of (sin r / r − 1)/z and (cos r − 1)/z in z = r² for |r| ≤ π/4 (after
# reduction): fdlibm's __kernel_sin S1–S6 and __kernel_cos (−1/2, C1–C6) in float64, Cephes'
# sinf/cosf in float32 — as accurate as Taylor series of 8 and 8 (4 and 5) terms, 3 (2) fewer.
_SIN64 = [
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
]
_COS64 = [
    -0.5,
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
]
_SIN32 = [-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4]
_COS32 = [-0.5, 4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5]
# π/2 split so that k·C1 and k·C2 are exact (fdlibm's pio2_1, pio2_2, pio2_2t; Cephes for f32).
_PIO2_64 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624879595063154e-21)
_PIO2_32 = (1.5703125, 4.837512969970703125e-4, 7.549789954891882e-8)


@jax.custom_jvp
def sincos(x):
    """``(sin x, cos x)`` by Cody–Waite reduction to ``[-π/4, π/4]`` and minimax polynomials."""
    x = _float(x)
    f64 = _is_f64(x)
    c1, c2, c3 = _PIO2_64 if f64 else _PIO2_32
    k = jnp.round(x * (2.0 / math.pi))
    r = ((x - k * c1) - k * c2) - k * c3
    z = r * r
    s = r + r * z * _horner(z, _SIN64 if f64 else _SIN32)
    c = 1.0 + z * _horner(z, _COS64 if f64 else _COS32)
    quadrant = k - 4.0 * jnp.floor(k * 0.25)
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    sin = jnp.where(odd, c, s) * jnp.where(quadrant >= 2.0, -1.0, 1.0)
    cos = jnp.where(odd, s, c) * jnp.where((quadrant == 1.0) | (quadrant == 2.0), -1.0, 1.0)
    return sin, cos


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def sin(x):
    """``sin x``, vectorisable (see :func:`sincos`)."""
    return sincos(x)[0]


def cos(x):
    """``cos x``, vectorisable (see :func:`sincos`)."""
    return sincos(x)[1]


def tan(x):
    """``tan x = sin x / cos x``, vectorisable."""
    s, c = sincos(x)
    return s / c


def _atan_fit(degree):
    """Chebyshev fit of ``(atan √z / √z − 1)/z = Σ_k (−z)^(k−1)/(2k+1)`` on ``[0, tan²(π/8)]``.

    The target is summed from its series (no cancellation), so the fit is near-minimax.
    """
    z = (math.sqrt(2.0) - 1.0) ** 2 * 0.5 * (1.0 - np.cos(np.linspace(0.0, np.pi, 2000)))
    k = np.arange(1, 80)
    g = ((-1.0) ** k / (2 * k + 1) * z[:, None] ** (k - 1)).sum(axis=1)
    fit = np.polynomial.Chebyshev.fit(z, g, degree)
    return [float(c) for c in fit.convert(kind=np.polynomial.Polynomial).coef]


_ATAN64, _ATAN32 = _atan_fit(10), _atan_fit(5)
_TAN_PI_8 = math.sqrt(2.0) - 1.0


def _atan_unit(t):
    """``atan t`` for ``0 ≤ t ≤ 1``: reduced to ``|w| ≤ tan(π/8)`` by ``atan t = π/4 + atan w``."""
    upper = t > _TAN_PI_8
    w = jnp.where(upper, (t - 1.0) / (t + 1.0), t)
    a = w + w * (w * w) * _horner(w * w, _ATAN64 if _is_f64(t) else _ATAN32)
    return jnp.where(upper, math.pi / 4 + a, a)


@jax.custom_jvp
def arctan(x):
    """``atan x``, vectorisable; ``atan x = π/2 − atan(1/x)`` for ``|x| > 1``."""
    x = _float(x)
    a = jnp.abs(x)
    big = a > 1.0
    t = jnp.where(big, 1.0 / jnp.where(big, a, 1.0), a)
    out = _atan_unit(t)
    out = jnp.where(big, math.pi / 2 - out, out)
    return jnp.where(x < 0, -out, out)


@arctan.defjvp
def _arctan_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return arctan(x), dx / (1.0 + x * x)


@jax.custom_jvp
def arctan2(y, x):
    """``atan2(y, x)`` in ``[-π, π]``, vectorisable; ``atan2(±0, −1) = ±π`` as in NumPy;
    ``atan2(0, 0) = 0`` with gradient 0 (finite in every derivative)."""
    y, x = _float(y), _float(x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax
    num, den = jnp.where(swap, ax, ay), jnp.where(swap, ay, ax)
    t = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)
    out = _atan_unit(t)
    out = jnp.where(swap, math.pi / 2 - out, out)
    out = jnp.where(jnp.signbit(x), math.pi - out, out)
    return jnp.where(jnp.signbit(y), -out, out)


@arctan2.defjvp
def _arctan2_jvp(primals, tangents):
    """``(x dy − y dx)/(x² + y²)``, and 0 at the origin (where the angle has no derivative;
    0 keeps e.g. a weighted circular mean of cancelling vectors finite)."""
    (y, x), (dy, dx) = primals, tangents
    r2 = x * x + y * y
    off = r2 > 0
    return arctan2(y, x), jnp.where(off, (x * dy - y * dx) / jnp.where(off, r2, 1.0), 0.0)
