import jax
import jax.numpy as jnp
import numpy as np

from diffwmr.references import Circle, FigureEight, Pose, Trajectory, Waypoints


def figure_eight_closed_form(t):
    w = 2 * np.pi / 30
    dx, dy = 0.7 * w * np.cos(w * t), 0.7 * 2 * w * np.cos(2 * w * t)
    ddx, ddy = -0.7 * w**2 * np.sin(w * t), -0.7 * 4 * w**2 * np.sin(2 * w * t)
    v = np.hypot(dx, dy)
    return v, np.arctan2(dy, dx), (dx * ddy - dy * ddx) / v**2


def test_figure_eight_feedforward_matches_closed_form():
    t = np.linspace(0, 30, 301)
    s = jax.vmap(FigureEight().sample)(t)
    v, phi, omega = figure_eight_closed_form(t)
    assert np.allclose(s.x, 1.1 + 0.7 * np.sin(2 * np.pi * t / 30), atol=1e-14)
    assert np.allclose(s.v, v, atol=1e-13)
    assert np.allclose(s.phi, phi, atol=1e-13)
    assert np.allclose(s.omega, omega, atol=1e-12)


def test_user_trajectory_gets_exact_feedforward_and_param_gradients():
    ref = Trajectory(lambda t, p: (p[0] * jnp.cos(t), p[0] * jnp.sin(t)), params=jnp.array([2.0]))
    s = ref.sample(0.7)
    assert np.isclose(s.v, 2.0) and np.isclose(s.omega, 1.0)
    assert np.isclose(s.phi, 0.7 + np.pi / 2)
    dv = jax.grad(lambda p: Trajectory(ref.fn, p).sample(0.7).v)(jnp.array([2.0]))
    assert np.allclose(dv, [1.0])
    plain = Trajectory(lambda t: (t, t**2))
    assert np.isclose(plain.sample(1.0).omega, 2.0 / 5.0)


def test_circle_constant_speed_and_curvature():
    s = jax.vmap(Circle(radius=0.5, rate=0.4).sample)(jnp.linspace(0, 10, 11))
    assert np.allclose(s.v, 0.2) and np.allclose(s.omega, 0.4)


def test_reversing_flips_speed_and_heading_not_yaw_rate():
    fwd, back = FigureEight().sample(3.0), FigureEight(reverse=True).sample(3.0)
    assert np.isclose(back.v, -fwd.v) and np.isclose(back.omega, fwd.omega)
    assert np.isclose(np.cos(back.phi - fwd.phi), -1.0)


def test_ackermann_feedforward_steering():
    s = FigureEight().sample(4.0)
    assert np.isclose(s.alpha(0.1), np.arctan(0.1 * s.omega / s.v))


def test_goals_and_stopping_reference_are_finite_in_value_and_gradient():
    p = Pose(4.0, 4.0, 0.5).sample(2.0)
    assert np.allclose(p.pose, [4, 4, 0.5]) and p.v == 0 and p.omega == 0
    w = Waypoints(jnp.array([[0.0, 0.0], [1.0, 1.0]])).sample(0.0)
    assert np.allclose(w.pose, [1, 1, np.pi / 4])
    stopping = Trajectory(lambda t, p: (p * jnp.sin(t), 0.0 * t), params=1.0)
    for f in (
        lambda p: Trajectory(stopping.fn, p).sample(np.pi / 2).phi,
        lambda p: Trajectory(stopping.fn, p).sample(np.pi / 2).omega,
    ):
        assert np.isfinite(f(1.0)) and np.isfinite(jax.grad(f)(1.0))


def test_waypoints_with_a_repeated_last_point_are_finite_in_value_and_gradient():
    """The last segment has zero length: its heading is atan2(0, 0) = 0, gradient 0."""
    points = jnp.array([[0.0, 0.0], [1.0, 2.0], [1.0, 2.0]])
    with jax.debug_nans(True):
        phi = Waypoints(points).sample(0.0).phi
        grad = jax.grad(lambda p: Waypoints(p).sample(0.0).phi)(points)
    assert float(phi) == 0.0 and np.all(np.asarray(grad) == 0.0)
    fine = jnp.array([[0.0, 0.0], [1.0, 2.0], [3.0, 3.0]])  # elsewhere: −Δy/|Δ|², Δx/|Δ|²
    grad = jax.grad(lambda p: Waypoints(p).sample(0.0).phi)(fine)
    np.testing.assert_allclose(grad[2], [-1 / 5, 2 / 5], rtol=1e-14)
    np.testing.assert_allclose(grad[1], [1 / 5, -2 / 5], rtol=1e-14)


def test_sampled_equals_sampling_each_time_and_compiles_once_per_reference_type():
    from diffwmr.references import sampled

    t = np.linspace(0.0, 30.0, 7)
    batch = sampled(FigureEight(), t)
    for k, tk in enumerate(t):
        one = FigureEight().sample(tk)
        np.testing.assert_allclose([f[k] for f in batch], list(one), rtol=1e-13, atol=1e-15)
    compiled = sampled._cache_size()
    other = sampled(FigureEight(ax=0.5, reverse=True), t)  # other numbers: no new program
    assert sampled._cache_size() == compiled
    omega = figure_eight_closed_form(t)[2]
    assert not np.allclose(other.v, batch.v) and np.all(np.asarray(other.v) < 0)
    np.testing.assert_allclose(batch.omega, omega, atol=1e-12)
