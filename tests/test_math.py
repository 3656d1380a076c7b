import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from diffwmr._math import fold_half, safe_atan2, safe_div, safe_norm, sinc, smooth_step, wrap_angle

angles = st.floats(-1e4, 1e4, allow_nan=False)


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
