"""Pole placement: closed forms, the placed eigenvalues, and gradients in the pole locations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr.poles import (
    characteristic_polynomial,
    conjugate_pair,
    double_integrator_gains,
    place,
)

DOUBLE_INTEGRATOR = (np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([0.0, 1.0]))


def test_book_poles_give_k1_5_k2_4():
    k1, k2 = double_integrator_gains(conjugate_pair(-2.0, 1.0))
    assert float(k1) == pytest.approx(5.0, abs=1e-12)
    assert float(k2) == pytest.approx(4.0, abs=1e-12)


def test_real_poles_give_product_and_sum():
    k1, k2 = double_integrator_gains(jnp.array([-1.0, -3.0]))
    assert (float(k1), float(k2)) == pytest.approx((3.0, 4.0))


@pytest.mark.parametrize(
    "poles",
    [
        conjugate_pair(-2.0, 1.0),
        jnp.array([-0.5, -4.0]),
    ],
)
def test_place_on_double_integrator_equals_closed_form(poles):
    K = place(*DOUBLE_INTEGRATOR, poles)
    np.testing.assert_allclose(K, jnp.stack(double_integrator_gains(poles)), atol=1e-12)


def test_place_puts_eigenvalues_where_asked():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4))
    b = rng.normal(size=4)
    poles = jnp.concatenate([conjugate_pair(-1.0, 2.0), jnp.array([-3.0, -0.5])])
    K = np.asarray(place(A, b, poles))
    got = np.linalg.eigvals(A - np.outer(b, K))
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(np.asarray(poles)), atol=1e-8)


def test_characteristic_polynomial_is_real_for_conjugate_pairs():
    c = characteristic_polynomial(jnp.concatenate([conjugate_pair(-1.0, 1.0), jnp.array([-2.0])]))
    assert not jnp.iscomplexobj(c)
    np.testing.assert_allclose(c, np.poly([-1 + 1j, -1 - 1j, -2]).real)


def test_unpaired_complex_poles_and_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="conjugate"):
        characteristic_polynomial(jnp.array([-1.0 + 1.0j, -2.0 + 0.0j]))
    with pytest.raises(ValueError, match="1-D"):
        characteristic_polynomial(jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="2 poles"):
        double_integrator_gains(jnp.array([-1.0, -2.0, -3.0]))
    with pytest.raises(ValueError, match="controllable"):
        place(np.eye(2), np.array([1.0, 0.0]), jnp.array([-1.0, -2.0]))


def test_place_gradient_in_pole_locations_matches_finite_differences(fd):
    A, b = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, -2.0, 0.5]]), np.array([0.0, 0.0, 1.0])

    def cost(p):
        poles = jnp.concatenate([conjugate_pair(p[0], p[1]), p[2:]])
        return jnp.sum(place(A, b, poles) ** 2)

    p = jnp.array([-1.5, 0.7, -2.5])
    np.testing.assert_allclose(jax.grad(cost)(p), fd(cost, p), rtol=1e-6)


def test_double_integrator_gain_gradients_are_closed_form():
    # k1 = re² + im², k2 = -2 re
    jac = jax.jacobian(lambda p: jnp.stack(double_integrator_gains(conjugate_pair(*p))))
    np.testing.assert_allclose(jac(jnp.array([-2.0, 1.0])), [[-4.0, 2.0], [-2.0, 0.0]])


def test_place_is_jittable_and_vmappable():
    poles = jax.vmap(conjugate_pair)(jnp.array([-1.0, -2.0]), jnp.array([0.5, 1.0]))
    K = jax.jit(jax.vmap(lambda p: place(*DOUBLE_INTEGRATOR, p)))(poles)
    np.testing.assert_allclose(K, [[1.25, 2.0], [5.0, 4.0]])
