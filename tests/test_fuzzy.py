"""Takagi–Sugeno fuzzy tracking (book 3.3): sector memberships, vertex laws, vertex poles,
closed-loop tracking of the figure eight, exact premise bounds, and the common quadratic
Lyapunov function of parallel distributed compensation (Tanaka–Wang LMIs)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import metrics
from diffwmr.controllers import make
from diffwmr.controllers.fuzzy import (
    FuzzyGains,
    common_lyapunov,
    linear_vertex_gains,
    memberships,
    pdc_conditions,
    pdc_design,
    premise_bounds,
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


# --- premise bounds and the PDC certificate -----------------------------------------------

A_FIG, W1, W2 = 0.7, 2 * np.pi / 30, 4 * np.pi / 30


def figure_eight_omega(t):
    """``ω_ref`` of x_r = 1.1 + 0.7 sin(2πt/30), y_r = 0.9 + 0.7 sin(4πt/30), in closed form."""
    dx, dy = A_FIG * W1 * np.cos(W1 * t), A_FIG * W2 * np.cos(W2 * t)
    ddx, ddy = -A_FIG * W1**2 * np.sin(W1 * t), -A_FIG * W2**2 * np.sin(W2 * t)
    return (dx * ddy - dy * ddx) / (dx * dx + dy * dy)


def test_premise_bounds_are_the_exact_extrema_of_the_figure_eight():
    from scipy.optimize import minimize_scalar

    omega_bounds, z2_bounds = premise_bounds(FigureEight(), 30.0)
    dense = figure_eight_omega(np.linspace(0.0, 30.0, 300001))
    k = int(np.argmax(dense))
    best = minimize_scalar(
        lambda t: -figure_eight_omega(t),
        bounds=(k * 1e-4 - 1e-4, k * 1e-4 + 1e-4),
        method="bounded",
        options={"xatol": 1e-12},
    )
    omega_max = -best.fun
    assert omega_max >= dense.max()
    # the sampled extremum (2001 samples) was 7e-5 too narrow
    np.testing.assert_allclose(omega_bounds, [-omega_max, omega_max], rtol=1e-12)
    v_max = A_FIG * np.hypot(W1, W2)  # at t = 0 (and 15, 30)
    np.testing.assert_allclose(z2_bounds, [0.0, v_max], rtol=1e-13)
    _, narrow = premise_bounds(FigureEight(), 30.0, heading_error_max=np.pi / 2)
    # v² = a²W1² (c² + 4(2c² − 1)²), c = cos(W1 t): least at c² = 15/32, v² = a²W1² 31/64
    v_min = A_FIG * W1 * np.sqrt(31.0) / 8.0
    np.testing.assert_allclose(narrow, [v_min * 2 / np.pi, v_max], rtol=1e-12)
    with pytest.raises(ValueError, match="heading_error_max must be in"):
        premise_bounds(FigureEight(), 30.0, heading_error_max=4.0)


def test_premise_bounds_of_another_figure_eight_compile_nothing():
    """The samples and the Newton refinement are one program per reference type (their
    numbers are arguments), so another figure eight or period reuses them."""
    from diffwmr.controllers.fuzzy import _newton_extrema
    from diffwmr.references import sampled

    first = premise_bounds(FigureEight(), 30.0)
    sizes = (sampled._cache_size(), _newton_extrema._cache_size())
    other = premise_bounds(FigureEight(ax=0.5, period=20.0), 20.0)
    assert (sampled._cache_size(), _newton_extrema._cache_size()) == sizes
    assert not np.allclose(other[0], first[0])  # its own numbers


def test_pdc_conditions_match_generalised_eigenvalues_and_certify_a_lyapunov_solution():
    from scipy.linalg import eigh, solve_continuous_lyapunov

    # four equal vertices: P from the Lyapunov equation is a certificate, λ from (G, P)
    w_b, z_b = np.array([0.4, 0.4]), np.array([0.2, 0.2])
    K = np.asarray(linear_vertex_gains(jnp.array([0.4, 0.5]), jnp.array([0.2, 0.3])))[[0] * 4]
    A, B = (np.asarray(m) for m in vertex_model(jnp.asarray(0.4), jnp.asarray(0.2)))
    closed = A - B @ K[0]
    P = solve_continuous_lyapunov(closed.T, -np.eye(3))
    lam = pdc_conditions(w_b, z_b, K, P)
    expected = eigh(closed.T @ P + P @ closed, P, eigvals_only=True).max()
    np.testing.assert_allclose(lam, expected, rtol=1e-10)
    assert expected < 0
    # a P that is no certificate: the identity for the book's gains
    w_b, z_b = premise_bounds(FigureEight(), 30.0, heading_error_max=np.pi / 2)
    assert pdc_conditions(w_b, z_b, linear_vertex_gains(w_b, z_b), np.eye(3)).max() > 0
    with pytest.raises(np.linalg.LinAlgError):
        pdc_conditions(w_b, z_b, linear_vertex_gains(w_b, z_b), -np.eye(3))


def test_no_gains_have_a_common_lyapunov_function_on_the_full_premise_range():
    """With ``z_2 ∈ [0, v_max]`` (``|e_φ| ≤ π``) the blend at ``ω_ref = 0, z_2 = 0`` leaves
    ``ė_y = 0`` whatever the gains: the closed loop has the eigenvalue 0, so no ``P`` gives
    ``V̇ < 0`` (a solver-free proof)."""
    w_b, z_b = premise_bounds(FigureEight(), 30.0)
    assert z_b[0] == 0.0 and np.isclose(w_b[0], -w_b[1])
    h = np.asarray(memberships(w_b, z_b, 0.0, 0.0))
    A = sum(
        hi * np.asarray(vertex_model(*map(jnp.asarray, zi))[0])
        for hi, zi in zip(h, np.asarray(vertices(FuzzyGains(w_b, z_b, None))))
    )
    B = np.asarray(vertex_model(jnp.asarray(0.0), jnp.asarray(0.0))[1])
    rng = np.random.default_rng(0)
    for K in [np.asarray(linear_vertex_gains(w_b, z_b))] + [rng.normal(size=(4, 2, 3))] * 3:
        closed = A - B @ np.einsum("i,ijk->jk", h, K)
        assert np.min(np.abs(np.linalg.eigvals(closed))) < 1e-12


def test_common_lyapunov_for_the_books_gains():
    pytest.importorskip("cvxpy")
    w_b, z_b = premise_bounds(FigureEight(), 30.0)
    assert common_lyapunov(w_b, z_b, linear_vertex_gains(w_b, z_b)) is None
    w_b, z_b = premise_bounds(FigureEight(), 30.0, heading_error_max=np.pi / 2)
    P = common_lyapunov(w_b, z_b, linear_vertex_gains(w_b, z_b))
    assert P is not None and np.linalg.eigvalsh(P).min() > 0.999
    assert pdc_conditions(w_b, z_b, linear_vertex_gains(w_b, z_b), P).max() < -2e-3 * 0.999


@pytest.mark.parametrize("decay_rate", [0.05, 0.2])
def test_pdc_design_has_a_certificate_checked_by_eigenvalues(decay_rate):
    pytest.importorskip("cvxpy")
    w_b, z_b = premise_bounds(FigureEight(), 30.0, heading_error_max=np.pi / 2)
    K, P = pdc_design(w_b, z_b, decay_rate=decay_rate)
    assert K.shape == (4, 2, 3) and np.linalg.eigvalsh(P).min() > 0
    lam = pdc_conditions(w_b, z_b, K, P)
    assert lam.max() < -2 * decay_rate * (1 - 1e-6)
    for (w, z), Ki in zip(np.asarray(vertices(FuzzyGains(w_b, z_b, None))), K):  # vertex loops
        A, B = vertex_model(jnp.asarray(w), jnp.asarray(z))
        assert np.linalg.eigvals(np.asarray(A) - np.asarray(B) @ Ki).real.max() < -decay_rate
    r = run(FuzzyGains(w_b, z_b, K))  # and the designed law tracks the figure eight
    e = np.asarray(metrics.errors(r, FigureEight()).position)
    assert np.all(np.isfinite(e)) and e[len(e) // 2 :].max() < 0.05
    with pytest.raises(ValueError, match="no PDC gains"):
        pdc_design(*premise_bounds(FigureEight(), 30.0), decay_rate=0.05)
