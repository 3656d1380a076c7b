"""Optimal velocity profile (book 3.4, Example 3.17): limits checked on the output by finite
differences, turn-point speeds, closed forms for a circle and a straight line."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import metrics
from diffwmr.controllers import make
from diffwmr.velocity_profile import optimal_velocity_profile


def figure_eight(u):
    return jnp.cos(u), jnp.sin(2.0 * u)


def kinematics(profile, samples=20001):
    """Speed, tangential and radial acceleration of the output by central differences."""
    ts = np.linspace(0.0, float(profile.total_time), samples)
    xy = np.asarray(jax.vmap(profile.position)(jnp.asarray(ts)))
    h = ts[1] - ts[0]
    vel = np.gradient(xy, h, axis=1)
    acc = np.gradient(vel, h, axis=1)
    v = np.hypot(*vel)
    a_t = (vel * acc).sum(0) / v
    a_r = (vel[0] * acc[1] - vel[1] * acc[0]) / v
    kappa = a_r / v**2
    inner = slice(2, -2)  # one-sided differences at the ends
    return v[inner], a_t[inner], a_r[inner], kappa[inner]


@pytest.fixture(scope="module")
def example_3_17():
    return optimal_velocity_profile(
        figure_eight, 0.0, 2 * np.pi, a_r_max=4.0, a_t_max=2.0, step=1e-3
    )


def test_example_3_17_respects_the_acceleration_ellipse(example_3_17):
    v, a_t, a_r, _ = kinematics(example_3_17)
    ellipse = (a_t / 2.0) ** 2 + (a_r / 4.0) ** 2
    assert ellipse.max() < 1.0 + 3e-3  # forward Euler in u at step 0.001
    assert ellipse.max() > 0.99  # and it is time-optimal: the ellipse is used to the full
    assert np.mean(ellipse > 0.98) > 0.5


def test_turn_points_are_the_curvature_maxima_at_the_radial_limit_speed(example_3_17):
    p = example_3_17
    k = np.abs(p.curvature)
    assert len(p.turn_index) == 4
    for i in p.turn_index:
        assert k[i] == k[max(i - 1, 0) : i + 2].max()
        assert np.isclose(p.speed[i], np.sqrt(4.0 / k[i]), rtol=1e-12)
    assert np.all(p.speed <= np.sqrt(4.0 / k) + 1e-12)  # never above the radial limit
    # the pieces: forward and backward from each turn point, each starting at the turn speed
    assert p.pieces.shape == (8, len(p.u))
    for j, i in enumerate(np.repeat(p.turn_index, 2)):
        assert np.isclose(p.pieces[j, i], p.u_dot[i])
    assert np.allclose(np.nanmin(p.pieces, axis=0), p.u_dot)


def test_speed_wheel_and_end_speed_limits_hold_on_the_output():
    L, v_wheel, v_max = 0.2, 0.8, 0.6
    p = optimal_velocity_profile(
        figure_eight,
        0.0,
        2 * np.pi,
        a_r_max=4.0,
        a_t_max=2.0,
        v_max=v_max,
        v_start=0.0,
        v_end=0.1,
        wheel_speed_max=v_wheel,
        track_width=L,
    )
    v, a_t, a_r, kappa = kinematics(p)
    assert ((a_t / 2.0) ** 2 + (a_r / 4.0) ** 2).max() < 1.0 + 3e-3
    assert v.max() < v_max * (1 + 1e-3) and v.max() > 0.99 * v_max
    assert (v * (1 + np.abs(kappa) * L / 2)).max() < v_wheel * (1 + 2e-3)
    assert p.speed[0] == 0.0 and np.isclose(p.speed[-1], 0.1)


def test_circle_has_constant_speed_and_the_exact_time():
    R, a_r = 2.0, 4.0
    p = optimal_velocity_profile(
        lambda u: (R * jnp.cos(u), R * jnp.sin(u)), 0.0, 2 * np.pi, a_r_max=a_r, a_t_max=1.0
    )
    np.testing.assert_allclose(p.speed, np.sqrt(a_r * R), rtol=1e-12)
    assert np.isclose(p.total_time, 2 * np.pi * R / np.sqrt(a_r * R), rtol=1e-12)


def test_straight_line_is_the_trapezoid():
    line = lambda u: (u, 0.5 * u)  # noqa: E731
    length = np.hypot(2.0, 1.0)
    with pytest.raises(ValueError, match="unbounded"):
        optimal_velocity_profile(line, 0.0, 2.0, a_r_max=1.0, a_t_max=1.0)
    p = optimal_velocity_profile(
        line, 0.0, 2.0, a_r_max=1.0, a_t_max=1.0, v_max=1.0, v_start=0.0, v_end=0.0
    )
    # accelerate and brake at 1 m/s² over 0.5 m each, cruise at 1 m/s in between
    assert np.isclose(p.total_time, length / 1.0 + 1.0 / 1.0, rtol=1e-6)


def test_a_tracking_controller_follows_the_profile(example_3_17):
    ctrl = make("linear_tracking")
    ref = example_3_17
    steps = int(float(ref.total_time) / 0.01)
    r = dw.simulate(
        dw.DiffDrive(),
        ctrl,
        ctrl.default_gains,
        jnp.array([1.05, -0.02, 1.5]),
        ref,
        dt=0.01,
        steps=steps,
    )
    e = metrics.errors(r, ref).position
    assert e[0] > 0.04 and float(e[-1]) < 5e-3
    sample = ref.sample(0.3)
    assert np.isclose(sample.v, np.interp(0.3, ref.t, ref.speed), rtol=1e-3)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="a_t_max must be > 0"):
        optimal_velocity_profile(figure_eight, 0.0, 1.0, a_r_max=1.0, a_t_max=0.0)
    with pytest.raises(ValueError, match="must be given together"):
        optimal_velocity_profile(
            figure_eight, 0.0, 1.0, a_r_max=1.0, a_t_max=1.0, wheel_speed_max=1.0
        )
