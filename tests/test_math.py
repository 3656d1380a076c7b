import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffwmr import simulate
from diffwmr._math import (
    arctan,
    arctan2,
    fold_half,
    safe_atan2,
    safe_div,
    safe_norm,
    sinc,
    sincos,
    smooth_step,
    tan,
    wrap_angle,
)
from diffwmr.controllers import make
from diffwmr.models import DiffDrive

angles = st.floats(-1e4, 1e4, allow_nan=False)


@settings(deadline=None)
@given(angles)
def test_wrap_angle_in_range_idempotent_and_congruent(a):
    w = float(wrap_angle(a))
    assert -np.pi <= w < np.pi
    assert float(wrap_angle(w)) == w
    assert abs(np.sin(w) - np.sin(a)) < 1e-9 and abs(np.cos(w) - np.cos(a)) < 1e-9


def test_safe_functions_finite_value_and_gradient_at_singular_points():
    for f, args in [
        (safe_norm, (0.0, 0.0)),
        (safe_atan2, (0.0, 0.0)),
        (safe_div, (1.0, 0.0)),
        (sinc, (0.0,)),
        (fold_half, (np.pi / 2,)),
        (fold_half, (-np.pi / 2,)),
    ]:
        args = tuple(jnp.asarray(a) for a in args)
        value = f(*args)
        grads = jax.grad(lambda *a: f(*a), argnums=tuple(range(len(args))))(*args)
        assert np.isfinite(value), f.__name__
        assert all(np.isfinite(g) for g in grads), f.__name__


def test_safe_functions_equal_plain_ones_away_from_singularities():
    x, y = 0.3, -1.2
    assert np.isclose(safe_norm(x, y), np.hypot(x, y))
    assert np.isclose(safe_atan2(y, x), np.arctan2(y, x))
    for e in (1e-5, 1e-3, 0.5, 3.0):
        assert np.isclose(sinc(e), np.sin(e) / e, rtol=1e-12)
        assert np.isclose(jax.grad(sinc)(e), (e * np.cos(e) - np.sin(e)) / e**2, atol=1e-9)
    for e in (0.3, 1.2, 2.0, -2.5, 4.0):
        assert np.isclose(fold_half(e), np.arctan(np.tan(e)))


def test_smooth_step_tends_to_hard_step():
    x = jnp.array([-0.1, -0.01, 0.01, 0.1])
    assert np.allclose(smooth_step(x, 1e-5), (x > 0).astype(float), atol=1e-6)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_vectorisable_trigonometry_is_accurate_to_a_few_ulp(dtype):
    eps = float(np.finfo(dtype).eps)
    x = np.concatenate([np.linspace(-60, 60, 100001), [0.0, np.pi / 2, np.pi, -np.pi, 1e4]])
    x = x.astype(dtype)
    exact = x.astype(np.float64)
    s, c = sincos(jnp.asarray(x))
    assert s.dtype == dtype
    assert np.abs(np.asarray(s, float) - np.sin(exact)).max() < 2 * eps
    assert np.abs(np.asarray(c, float) - np.cos(exact)).max() < 2 * eps
    t = np.linspace(-1.4, 1.4, 1001).astype(dtype)
    assert np.allclose(tan(jnp.asarray(t)), np.tan(t.astype(float)), rtol=8 * eps, atol=0)
    assert np.abs(np.asarray(arctan(jnp.asarray(x)), float) - np.arctan(exact)).max() < 3 * eps
    yy, xx = (
        a.astype(dtype) for a in np.meshgrid(np.linspace(-3, 3, 121), np.linspace(-3, 3, 121))
    )
    got = np.asarray(arctan2(jnp.asarray(yy), jnp.asarray(xx)), float)
    assert np.abs(got - np.arctan2(yy.astype(float), xx.astype(float))).max() < 4 * eps
    for y0, x0 in ((0.0, -1.0), (-0.0, -1.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0)):
        assert float(arctan2(jnp.asarray(y0, dtype), jnp.asarray(x0, dtype))) == pytest.approx(
            np.arctan2(y0, x0), abs=4 * eps
        )


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_sincos_hands_on_its_bits_materialised(dtype):
    """``_kernels.materialised`` gives the same bits for every value (±0, ±inf, NaN; XLA:CPU
    flushes subnormals in any arithmetic)."""
    from diffwmr import _kernels

    info = np.finfo(dtype)
    x = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, info.tiny, -info.max, info.max, 1.3], dtype)
    got = np.asarray(jax.jit(_kernels.materialised)(jnp.asarray(x)))
    np.testing.assert_array_equal(got.view(f"u{x.itemsize}"), x.view(f"u{x.itemsize}"))


def test_xla_keeps_the_materialising_division_in_a_compiled_rollout():
    """The division survives XLA's simplifier: it is what stops the ``sincos φ`` polynomial
    from being copied into each pose component's loop (``diffwmr._kernels``)."""
    from diffwmr.references import FigureEight

    ctrl = make("linear_tracking")

    def final(q0):
        return simulate(DiffDrive(), ctrl, ctrl.default_gains, q0, FigureEight(), dt=0.033,
                        steps=5).q[-1]  # fmt: skip

    q0 = jnp.zeros((8, 3)) + jnp.arange(8.0)[:, None] / 100
    hlo = jax.jit(jax.vmap(final)).lower(q0).compile().as_text()
    assert re.search(r"= f64\[8\]\{0\} divide", hlo)


def test_vectorisable_trigonometry_has_exact_derivatives():
    x = jnp.linspace(-7.0, 7.0, 57)
    assert np.allclose(jax.vmap(jax.grad(lambda v: sincos(v)[0]))(x), np.cos(x), atol=1e-15)
    assert np.allclose(jax.vmap(jax.grad(lambda v: sincos(v)[1]))(x), -np.sin(x), atol=1e-15)
    assert np.allclose(jax.vmap(jax.grad(arctan))(x), 1 / (1 + x**2), atol=1e-15)
    gy, gx = jax.grad(arctan2, argnums=(0, 1))(0.3, -0.8)
    assert np.isclose(gy, -0.8 / 0.73) and np.isclose(gx, -0.3 / 0.73)
    second = jax.grad(jax.grad(lambda v: sincos(v)[0]))(0.4)
    assert np.isclose(second, -np.sin(0.4))


def test_arctan2_is_finite_at_the_origin_and_unchanged_elsewhere():
    with jax.debug_nans(True):
        assert float(arctan2(0.0, 0.0)) == 0.0
        grads = jax.grad(arctan2, argnums=(0, 1))(0.0, 0.0)
        assert [float(g) for g in grads] == [0.0, 0.0]
        assert np.all(np.asarray(jax.jacfwd(arctan2, argnums=(0, 1))(0.0, 0.0)) == 0.0)
        hess = jax.hessian(arctan2, argnums=(0, 1))(0.0, 0.0)
        assert np.all(np.isfinite(np.asarray(hess)))
    yy, xx = (a.ravel() for a in np.meshgrid(np.linspace(-2, 2, 41), np.linspace(-2, 2, 41)))
    keep = np.hypot(yy, xx) > 0
    yy, xx = jnp.asarray(yy[keep]), jnp.asarray(xx[keep])
    ours = jax.vmap(jax.grad(arctan2, argnums=(0, 1)))(yy, xx)
    ref = jax.vmap(jax.grad(jnp.arctan2, argnums=(0, 1)))(yy, xx)
    for a, b in zip(ours, ref):
        assert np.allclose(a, b, rtol=1e-14, atol=1e-15)
    second = jax.vmap(jax.hessian(arctan2, argnums=(0, 1)))(yy, xx)
    second_ref = jax.vmap(jax.hessian(jnp.arctan2, argnums=(0, 1)))(yy, xx)
    assert np.allclose(np.asarray(second), np.asarray(second_ref), rtol=1e-13, atol=1e-13)


def test_the_arctan_coefficients_are_the_fits_they_claim_to_be():
    """The literals of diffwmr._kernels regenerated: Chebyshev fits of
    ``(atan √z / √z − 1)/z = Σ_k (−z)^(k−1)/(2k+1)`` on ``[0, tan²(π/8)]``, degree 10 and 5,
    the target summed from its series (no cancellation)."""
    from diffwmr import _kernels

    z = (np.sqrt(2.0) - 1.0) ** 2 * 0.5 * (1.0 - np.cos(np.linspace(0.0, np.pi, 2000)))
    k = np.arange(1, 80)
    g = ((-1.0) ** k / (2 * k + 1) * z[:, None] ** (k - 1)).sum(axis=1)
    for degree, literal in ((10, _kernels._ATAN64), (5, _kernels._ATAN32)):
        fit = np.polynomial.Chebyshev.fit(z, g, degree).convert(kind=np.polynomial.Polynomial)
        np.testing.assert_allclose(literal, fit.coef, rtol=1e-9, atol=1e-12)
