"""Takagi–Sugeno fuzzy tracking (book 3.3): sector memberships, vertex laws, vertex poles,
closed-loop tracking of the figure eight."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import metrics
from diffwmr.controllers import make
from diffwmr.controllers.fuzzy import (
    FuzzyGains,
    linear_vertex_gains,
    memberships,
    vertex_model,
    vertices,
)
from diffwmr.references import Circle, FigureEight


def test_memberships_are_a_partition_of_unity_that_reproduces_the_premise():
    w_b, z_b = jnp.array([-1.2, 0.8]), jnp.array([0.0, 0.4])
    corners = vertices(FuzzyGains(w_b, z_b, None))
    rng = np.random.default_rng(1)
    for w, z in zip(rng.uniform(-1.2, 0.8, 20), rng.uniform(0.0, 0.4, 20)):
        h = memberships(w_b, z_b, w, z)
        assert np.all(h >= 0) and np.isclose(h.sum(), 1.0, atol=1e-14)
        np.testing.assert_allclose(h @ corners, [w, z], atol=1e-14)  # sector nonlinearity is exact
    h = memberships(w_b, z_b, 5.0, -1.0)  # outside the sector: clipped onto its corner
    np.testing.assert_allclose(h, [0.0, 0.0, 1.0, 0.0])


@pytest.mark.parametrize("rate", [0.4, -0.4])
def test_at_a_vertex_the_blended_law_is_that_vertexs_linear_law(rate):
    ref = Circle(radius=0.5, rate=rate)
    s = ref.sample(1.3)
    zeta, g = 0.8, 60.0
    w_b, z_b = jnp.array([-0.4, 0.4]), jnp.array([0.0, 0.2])  # (±ω_ref, v_ref) are vertices
    gains = FuzzyGains(w_b, z_b, linear_vertex_gains(w_b, z_b, zeta, g))
    q = s.pose + jnp.array([0.03, -0.02, 0.0])
    e = dw.controllers.robot_frame_error(q, s.pose)
    assert abs(e[2]) < 1e-12  # so z_2 = v_ref exactly
    h = memberships(w_b, z_b, s.omega, s.v)
    assert np.isclose(h.max(), 1.0)
    fuzzy, lin = make("fuzzy_tracking"), make("linear_tracking")
    u, _ = jax.jit(fuzzy.step)(gains, None, q, ref, 1.3)
    u_lin, _ = jax.jit(lin.step)(lin.default_gains._replace(zeta=zeta, g=g), None, q, ref, 1.3)
    np.testing.assert_allclose(u, u_lin, atol=1e-13)
    u_vertex = jnp.stack([s.v, s.omega]) - gains.K[int(np.argmax(h))] @ e
    np.testing.assert_allclose(u, u_vertex, atol=1e-13)


def test_vertex_gains_place_the_linear_law_poles():
    zeta, g = 0.9, 85.0
    w_b, z_b = jnp.array([-1.2, 1.0]), jnp.array([0.05, 0.33])
    K = linear_vertex_gains(w_b, z_b, zeta, g)
    for (w, z), Ki in zip(vertices(FuzzyGains(w_b, z_b, None)), K):
        A, B = vertex_model(w, z)
        a = np.sqrt(w**2 + g * z**2)
        root = a * np.sqrt(complex(zeta**2 - 1))
        expected = np.sort_complex([-2 * zeta * a, -zeta * a + root, -zeta * a - root])
        placed = np.sort_complex(np.linalg.eigvals(np.asarray(A - B @ Ki)))
        np.testing.assert_allclose(placed, expected, rtol=1e-9)


def run(gains=None, steps=910):
    ctrl = make("fuzzy_tracking")
    gains = ctrl.default_gains if gains is None else gains
    return dw.simulate(
        dw.DiffDrive(),
        ctrl,
        gains,
        jnp.array([1.1, 0.8, 0.0]),
        FigureEight(),
        dt=0.033,
        steps=steps,
    )


def test_closed_loop_tracks_the_figure_eight_from_the_book_start():
    r = run()
    e = metrics.errors(r, FigureEight()).position
    assert e[0] > 0.09 and float(jnp.max(e[len(e) // 2 :])) < 5e-3 and float(e[-1]) < 1e-3


def test_derivative_in_the_gains_matches_finite_differences():
    from tests.test_mpc import directional_check

    base = make("fuzzy_tracking").default_gains

    def cost(gains):
        return metrics.ise(run(gains, steps=25), FigureEight())

    directional_check(cost, jax.tree_util.tree_map(jnp.asarray, base))


def test_bad_bounds_are_refused():
    g = make("fuzzy_tracking").default_gains
    with pytest.raises(ValueError, match="gain z2_bounds must be"):
        run(g._replace(z2_bounds=np.array([0.3, 0.1])), steps=2)
