"""Optimal velocity profile (book 3.4, Example 3.17): limits checked on the output by finite
differences and on the returned samples, turn-point speeds, closed forms for a circle and a
straight line, and the total time against an independent forward–backward solver in arc
length on many paths and steps."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book, metrics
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
        # at the limit, a little below by the sweeps' conservative steps
        assert np.isclose(p.speed[i], np.sqrt(4.0 / k[i]), rtol=1e-4)
    assert np.all(p.speed <= np.sqrt(4.0 / k) + 1e-12)  # never above the radial limit
    # the maximum-speed curve, the forward sweep under it, the profile under that
    cap, forward = p.pieces
    assert np.allclose(cap, np.sqrt(4.0 / k) / np.sqrt(p.speed**2 / p.u_dot**2), rtol=1e-12)
    assert np.all(p.u_dot <= forward) and np.all(forward <= cap)
    assert np.allclose(p.u_dot[p.turn_index], cap[p.turn_index], rtol=1e-4)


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


def test_a_path_is_differentiated_by_one_compiled_program_reused_across_profiles():
    from diffwmr import velocity_profile

    def path(u):
        return u, 0.5 * jnp.sin(u)

    compiled = velocity_profile._geometry._cache_size()
    plan = lambda: optimal_velocity_profile(path, 0.0, 3.0, a_r_max=4.0, a_t_max=2.0, step=1e-2)
    first, again = plan(), plan()
    assert velocity_profile._geometry._cache_size() == compiled + 1
    np.testing.assert_array_equal(first.u_dot, again.u_dot)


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


# --- an independent solver: forward–backward in arc length on v², Heun's steps ----------


def _geometry(path, u):
    """r', r'' by nested jacfwd, |r'| and κ on a grid."""
    r = lambda s: jnp.stack(path(s))  # noqa: E731
    d1 = np.asarray(jax.vmap(jax.jacfwd(r))(jnp.asarray(u)))
    d2 = np.asarray(jax.vmap(jax.jacfwd(jax.jacfwd(r)))(jnp.asarray(u)))
    speed = np.hypot(d1[:, 0], d1[:, 1])
    return d1, d2, speed, (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / speed**3


def arc_length_time(path, u0, u1, a_r, a_t, n=10001, v_max=np.inf, v0=None, v1=None):
    """Minimum time on a uniform arc-length grid: ``d(v²)/ds = ±2 a_t √(1 − (v²κ/a_r)²)``
    swept forward from the start and backward from the end under ``v² ≤ a_r/|κ|, v_max²``."""
    dense = np.linspace(u0, u1, 8 * n)
    speed = _geometry(path, dense)[2]
    s_of_u = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(dense))])
    s = np.linspace(0.0, s_of_u[-1], n)
    k = _geometry(path, np.interp(s, s_of_u, dense))[3]
    with np.errstate(divide="ignore"):
        limit = np.minimum(a_r / np.abs(k), v_max**2)
    ds = s[1] - s[0]

    def slope(q, i):
        return 2.0 * a_t * math.sqrt(max(0.0, 1.0 - (q * k[i] / a_r) ** 2))

    def sweep(q0, bound, order):
        out = bound.copy()
        out[order[0]] = min(q0, bound[order[0]])
        for a, b in zip(order[:-1], order[1:]):
            q = out[a]
            if math.isfinite(q):
                guess = min(q + ds * slope(q, a), bound[b])
                out[b] = min(bound[b], q + 0.5 * ds * (slope(q, a) + slope(guess, b)))
        return out

    order = np.arange(n)
    forward = sweep(limit[0] if v0 is None else v0**2, limit, order)
    v = np.sqrt(sweep(forward[-1] if v1 is None else v1**2, forward, order[::-1]))
    return float(np.sum(2.0 * ds / (v[1:] + v[:-1])))


def sample_limits(profile, path, a_r, a_t):
    """The ellipse at both ends of every interval (constant ``ü`` between samples), the speed
    and ``|κ|`` at the returned samples."""
    u, w = np.asarray(profile.u), np.asarray(profile.u_dot) ** 2
    d1, d2, speed, k = _geometry(path, u)
    k = np.maximum(np.abs(k), 1e-300)
    udd = np.diff(w) / (2.0 * np.diff(u))
    dot = (d1 * d2).sum(1)
    ends = []
    for sl in (slice(None, -1), slice(1, None)):
        tangential = dot[sl] / speed[sl] * w[sl] + speed[sl] * udd
        ends.append((tangential / a_t) ** 2 + (speed[sl] ** 2 * k[sl] * w[sl] / a_r) ** 2)
    return np.maximum(*ends), speed * np.sqrt(w), k


def _fourier(seed):
    c = np.random.default_rng(seed).normal(scale=0.12, size=(2, 2, 2))

    def path(u):
        x, y = jnp.cos(u), 0.8 * jnp.sin(u)
        for j, m in enumerate((2, 3)):
            x = x + c[0, j, 0] * jnp.cos(m * u) + c[0, j, 1] * jnp.sin(m * u)
            y = y + c[1, j, 0] * jnp.cos(m * u) + c[1, j, 1] * jnp.sin(m * u)
        return x, y

    return path


TWO_PI = 2 * np.pi
PATHS = {  # name: (path, u_start, u_end, options)
    "book": (figure_eight, 0.0, TWO_PI, {}),
    "wide eight": (lambda u: (1.5 * jnp.cos(u), 0.7 * jnp.sin(2.0 * u)), 0.0, TWO_PI, {}),
    "fourier 0": (_fourier(0), 0.0, TWO_PI, {}),
    "fourier 1": (_fourier(1), 0.0, TWO_PI, {"v_start": 0.0}),
    "circle": (lambda u: (1.3 * jnp.cos(u), 1.3 * jnp.sin(u)), 0.0, TWO_PI, {}),
    "ellipse": (lambda u: (2.0 * jnp.cos(u), 0.5 * jnp.sin(u)), 0.0, TWO_PI, {}),
    "sine, from and to rest": (
        lambda u: (u, 0.5 * jnp.sin(2.0 * u)),
        0.0,
        TWO_PI,
        {"v_start": 0.0, "v_end": 0.0},
    ),
    "straight then cubic": (
        lambda u: (u, jnp.where(u > 2.0, (u - 2.0) ** 3 / 3.0, 0.0)),
        0.0,
        3.5,
        {"v_start": 0.2, "v_max": 2.5},
    ),
}


@pytest.fixture(scope="module")
def independent_times():
    return {
        name: arc_length_time(
            path,
            u0,
            u1,
            4.0,
            2.0,
            v_max=o.get("v_max", np.inf),
            v0=o.get("v_start"),
            v1=o.get("v_end"),
        )
        for name, (path, u0, u1, o) in PATHS.items()
    }


@pytest.mark.parametrize("step", [1e-2, 1e-3])
@pytest.mark.parametrize("name", list(PATHS))
def test_profile_is_feasible_and_agrees_with_an_independent_solver(name, step, independent_times):
    path, u0, u1, options = PATHS[name]
    p = optimal_velocity_profile(path, u0, u1, a_r_max=4.0, a_t_max=2.0, step=step, **options)
    ellipse, v, k = sample_limits(p, path, 4.0, 2.0)
    assert ellipse.max() < 1.0 + 1e-9  # at both ends of every interval, up to rounding
    assert np.all(v <= np.sqrt(4.0 / k) * (1 + 1e-12))
    assert np.all(v <= options.get("v_max", np.inf) * (1 + 1e-12))
    # first order, from above: 0.3 % at step 0.01, 0.03 % at 0.001
    excess = float(p.total_time) / independent_times[name] - 1.0
    assert -1e-5 < excess < 0.5 * step


@pytest.mark.parametrize("name", list(PATHS))
def test_no_samples_on_the_grid_are_faster(name, independent_times):
    """The sweeps' time at step 1e-2 is the least the grid allows: the minimum over all samples
    on it with constant ``ü`` between them, the ellipse at both ends of every interval (as
    ``sample_limits`` checks) and the same speed limits, a convex program, is within 1e-4 of
    it (the solver's tolerance; 5e-6 with tighter ones). So the 0–0.3 % above the optimum is
    the grid's own, and on the book's path no feasible profile on that grid comes within
    0.1 % (it is 0.26 % above)."""
    cp = pytest.importorskip("cvxpy")
    pytest.importorskip("clarabel")  # the interior-point solver of diffwmr[lmi]
    path, u0, u1, options = PATHS[name]
    p = optimal_velocity_profile(path, u0, u1, a_r_max=4.0, a_t_max=2.0, step=1e-2, **options)
    u = np.asarray(p.u)
    d1, d2, speed, k = _geometry(path, u)
    w, z = cp.Variable(len(u), nonneg=True), cp.Variable(len(u))
    limits = [z <= cp.sqrt(w)]  # the radial limit is the ellipse's at the samples
    if "v_max" in options:
        limits.append(cp.multiply(speed**2, w) <= options["v_max"] ** 2)
    for end, i in (("v_start", 0), ("v_end", -1)):
        if end in options:
            limits.append(w[i] == (options[end] / speed[i]) ** 2)
    u_ddot = cp.diff(w) / (2.0 * np.diff(u))
    for sl in (slice(None, -1), slice(1, None)):
        a_t = cp.multiply((d1 * d2).sum(1)[sl] / speed[sl], w[sl]) + cp.multiply(speed[sl], u_ddot)
        a_r = cp.multiply(speed[sl] ** 2 * k[sl], w[sl])
        limits.append(cp.norm(cp.vstack([a_t / 2.0, a_r / 4.0]), 2, axis=0) <= 1.0)
    time = cp.sum(cp.multiply(2.0 * np.diff(u), cp.inv_pos(z[:-1] + z[1:])))
    least = cp.Problem(cp.Minimize(time), limits).solve(solver="CLARABEL")
    assert -1e-6 < float(p.total_time) / least - 1.0 < 1e-4
    if name == "book":
        assert least / independent_times[name] - 1.0 > 2.5e-3


def test_small_steps_converge_on_the_book_path(independent_times):
    """Steps 1e-2 … 1e-4: feasible, within 0.5 % / 0.1 % / 0.01 % of the independent time,
    converging at first order (the old piecewise construction gave 5.177 s at 1e-4)."""
    times = []
    for step in (1e-2, 1e-3, 1e-4):
        p = book.profile_example("3.17").run(step=step)
        assert len(p.u) == round(TWO_PI / step) + 1
        ellipse, v, k = sample_limits(p, figure_eight, 4.0, 2.0)
        assert ellipse.max() < 1.0 + 1e-9
        assert np.all(v <= np.sqrt(4.0 / k) * (1 + 1e-12))
        times.append(float(p.total_time))
    errors = np.array(times) / independent_times["book"] - 1.0
    assert np.all(errors < np.array([5e-3, 1e-3, 1e-4])) and np.all(errors > -1e-5)
    assert 7.0 < errors[0] / errors[1] < 14.0 and 7.0 < errors[1] / errors[2] < 14.0


def test_infeasible_end_speeds_and_too_coarse_steps_are_refused():
    line = lambda u: (u, 0.0 * u)  # noqa: E731
    with pytest.raises(ValueError, match="v_end = 3.0 m/s is out of reach"):
        # from rest over 2 m at 1 m/s²: at most 2 m/s
        optimal_velocity_profile(line, 0.0, 2.0, a_r_max=1.0, a_t_max=1.0, v_start=0.0, v_end=3.0)
    with pytest.raises(ValueError, match="too fast to brake"):
        optimal_velocity_profile(line, 0.0, 2.0, a_r_max=1.0, a_t_max=1.0, v_start=3.0, v_end=0.0)
    with pytest.raises(ValueError, match="step = 0.1 is too coarse"):
        fast = lambda u: (jnp.exp(5.0 * u), 0.5 * jnp.exp(5.0 * u))  # noqa: E731
        optimal_velocity_profile(fast, 0.0, 1.0, a_r_max=1.0, a_t_max=1.0, step=0.1, v_max=1.0)
    with pytest.raises(ValueError, match="exceeds the speed limit at u_start"):
        optimal_velocity_profile(
            figure_eight, 0.0, 1.0, a_r_max=4.0, a_t_max=2.0, v_max=1.0, v_start=1.5
        )
