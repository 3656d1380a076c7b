"""Trajectory tracking (book 3.3) against closed forms, the book's examples and gradients."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book, metrics
from diffwmr.controllers import heading_error_cos, make, robot_frame_error
from diffwmr.controllers import tracking as tr
from diffwmr.poles import conjugate_pair
from diffwmr.references import FigureEight, Pose, RefSample

REF = FigureEight()
BOOK_START = jnp.array([1.1, 0.8, 0.0])
LYAPUNOV_LAWS = [
    "linear_tracking",
    "nonlinear_tracking",
    "periodic_tracking",
    "four_state_tracking",
]


class Frozen:
    """A reference that holds one sample: constant ``v_ref, ω_ref`` for linearisation."""

    def __init__(self, ref):
        self.ref = ref

    def sample(self, t):
        return self.ref


def frozen(v_ref, omega_ref):
    z = jnp.zeros(())
    return Frozen(RefSample(z, z, z, v_ref + z, omega_ref + z, z, z, z, z))


def error_dynamics(controller, gains, v_ref, omega_ref):
    """``ė = f(e)`` of the closed loop (book 3.3 error model), reference pose 0, frozen
    feedforward: the laws see only ``e``, ``v_ref`` and ``ω_ref``."""
    reference = frozen(v_ref, omega_ref)

    def f(e):
        # the pose whose robot-frame error to the origin is e: φ = −e_φ, p = −R(φ)ᵀ (e_x, e_y)
        phi = -e[2]
        c, s = jnp.cos(phi), jnp.sin(phi)
        q = jnp.stack([-(c * e[0] - s * e[1]), -(s * e[0] + c * e[1]), phi])
        u, _ = controller.step(gains, controller.init(gains, q, reference), q, reference, 0.0)
        v, w = u[0], u[1]
        return jnp.stack(
            [w * e[1] - v + v_ref * jnp.cos(e[2]), -w * e[0] + v_ref * jnp.sin(e[2]), omega_ref - w]
        )

    return f


def test_error_dynamics_helper_inverts_the_robot_frame_error():
    e = jnp.array([0.1, -0.2, 0.7])
    phi = -e[2]
    c, s = jnp.cos(phi), jnp.sin(phi)
    q = jnp.stack([-(c * e[0] - s * e[1]), -(s * e[0] + c * e[1]), phi])
    np.testing.assert_allclose(robot_frame_error(q, jnp.zeros(3)), e, atol=1e-15)


def test_heading_error_cos_is_the_cosine_of_the_wrapped_heading_error():
    # headings far outside [-π, π) and differences across the wrap at ±π
    rng = np.random.default_rng(3)
    phi = jnp.asarray(np.concatenate([rng.uniform(-20, 20, 500), [3.1, -3.1, 0.0]]))
    phi_ref = jnp.asarray(np.concatenate([rng.uniform(-20, 20, 500), [-3.1, 3.1, 2 * np.pi]]))
    q = jnp.stack([0.3 + 0 * phi, -0.2 + 0 * phi, phi], -1)
    q_ref = jnp.stack([1.0 + 0 * phi, 0.5 + 0 * phi, phi_ref], -1)
    got = jax.vmap(heading_error_cos)(q, q_ref)
    # the identity is exact in real arithmetic; against cos(φ_ref − φ) of the exact difference
    # (hi + lo by Knuth's two-sum) it is as accurate as the float64 sin and cos, while cos of
    # the rounded, wrapped difference loses up to |φ_ref − φ| · 2⁻⁵³ here
    a, b = np.asarray(phi_ref), -np.asarray(phi)
    hi = a + b
    lo = (a - (hi - (hi - a))) + (b - (hi - a))
    exact = np.cos(hi) - np.sin(hi) * lo
    np.testing.assert_allclose(got, exact, rtol=0, atol=1e-15)
    direct = np.cos(np.asarray(jax.vmap(robot_frame_error)(q, q_ref))[:, 2])
    np.testing.assert_allclose(got, direct, rtol=0, atol=1e-14)
    d_phi, d_ref = jax.vmap(
        jax.grad(
            lambda a, b: heading_error_cos(jnp.stack([0.0, 0.0, a]), jnp.stack([0.0, 0.0, b])),
            argnums=(0, 1),
        )
    )(phi, phi_ref)
    np.testing.assert_allclose(d_phi, np.sin(phi_ref - phi), atol=1e-14)
    np.testing.assert_allclose(d_ref, -np.sin(phi_ref - phi), atol=1e-14)


# --- linear law: closed-loop poles --------------------------------------------------------


@pytest.mark.parametrize("v_ref, omega_ref", [(0.3, 0.0), (0.2, 0.8), (0.15, -1.5)])
@pytest.mark.parametrize("zeta, g", [(0.9, 85.0), (1.5, 20.0)])
def test_linear_law_linearised_poles_match_the_book(v_ref, omega_ref, zeta, g):
    f = error_dynamics(make("linear_tracking"), tr.TrackingGains(zeta, g), v_ref, omega_ref)
    A = np.asarray(jax.jacobian(f)(jnp.zeros(3)))
    a = np.sqrt(omega_ref**2 + g * v_ref**2)
    root = a * np.sqrt(complex(zeta**2 - 1))
    expected = np.array([-2 * zeta * a, -zeta * a + root, -zeta * a - root])
    got = np.linalg.eigvals(A)
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(expected), rtol=1e-9)


@pytest.mark.parametrize("name", LYAPUNOV_LAWS)
def test_all_laws_share_the_linearisation(name):
    ctrl = make(name)
    f = error_dynamics(ctrl, ctrl.default_gains, 0.2, 0.8)
    f_lin = error_dynamics(make("linear_tracking"), tr.TrackingGains(), 0.2, 0.8)
    np.testing.assert_allclose(jax.jacobian(f)(jnp.zeros(3)), jax.jacobian(f_lin)(jnp.zeros(3)))


# --- Lyapunov functions -------------------------------------------------------------------

LYAPUNOV = [
    ("nonlinear_tracking", tr.lyapunov_nonlinear),
    ("periodic_tracking", tr.lyapunov_periodic),
    ("four_state_tracking", tr.lyapunov_four_state),
]


def v_dot(name, lyapunov, gains, e, v_ref, omega_ref):
    """``V̇ = ∇V(e) · ė`` of the continuous-time closed loop."""
    f = error_dynamics(make(name), gains, v_ref, omega_ref)
    return jnp.dot(jax.grad(lambda e: lyapunov(gains, e))(e), f(e))


def random_errors(n, seed=0):
    rng = np.random.default_rng(seed)
    e = rng.uniform([-1, -1, -3.1], [1, 1, 3.1], size=(n, 3))
    v_ref = rng.uniform(0.02, 0.6, size=n)
    omega_ref = rng.uniform(-3, 3, size=n)
    return jnp.asarray(e), jnp.asarray(v_ref), jnp.asarray(omega_ref)


@pytest.mark.parametrize("name, lyapunov", LYAPUNOV)
def test_lyapunov_derivative_is_nonpositive_and_matches_closed_form(name, lyapunov):
    gains = make(name).default_gains
    e, v_ref, omega_ref = random_errors(400)
    vd = jax.vmap(lambda e, v, w: v_dot(name, lyapunov, gains, e, v, w))(e, v_ref, omega_ref)
    K = jax.vmap(tr.gain_schedule, (None, None, 0, 0))(gains.zeta, gains.g, v_ref, omega_ref)
    position = -gains.g * K.Kx * e[:, 0] ** 2
    if name == "nonlinear_tracking":
        heading = -K.Kphi * e[:, 2] ** 2
    elif name == "periodic_tracking":
        heading = -4 * K.Kphi * jnp.tan(e[:, 2] / 2) ** 2
    else:
        heading = (
            -K.Kx
            * jnp.sin(e[:, 2]) ** 2
            * (1 + (jnp.cos(e[:, 2]) - 1) / gains.a) ** (2 * gains.n - 2)
        )
    np.testing.assert_allclose(vd, position + heading, rtol=1e-9, atol=1e-12)
    assert np.all(np.asarray(vd) <= 1e-12)


@pytest.mark.parametrize("name", ["periodic_tracking", "four_state_tracking"])
def test_the_books_quadratic_V_is_not_a_lyapunov_function_of_the_periodic_laws(name):
    # which is why lyapunov_periodic / lyapunov_four_state are derived for these laws
    gains = make(name).default_gains
    e, v_ref, omega_ref = random_errors(400)
    vd = jax.vmap(lambda e, v, w: v_dot(name, tr.lyapunov_nonlinear, gains, e, v, w))(
        e, v_ref, omega_ref
    )
    assert np.max(np.asarray(vd)) > 1e-3


@pytest.mark.parametrize("name, lyapunov", LYAPUNOV)
def test_lyapunov_function_never_increases_along_a_rollout(name, lyapunov):
    ctrl = make(name)
    dt = 1e-3
    for q0 in [BOOK_START, jnp.array([1.4, 0.5, 2.8])]:
        r = dw.simulate(dw.DiffDrive(), ctrl, ctrl.default_gains, q0, REF, dt=dt, steps=3000)
        ref = jax.vmap(REF.sample)(r.t)
        e = jax.vmap(robot_frame_error)(r.q, ref.pose.T)
        V = np.asarray(jax.vmap(lambda e: lyapunov(ctrl.default_gains, e))(e))
        dV = np.diff(V)
        assert np.all(dV[V[:-1] > 1e-3] < 0)  # strictly decreasing during the transient
        assert np.all(dV <= 1e-9)  # converged: only the Euler discretisation floor remains
        assert V[-1] < 1e-4 * V[0]


# --- feedback linearisation ---------------------------------------------------------------


def test_feedback_linearization_errors_decay_at_the_placed_poles():
    dt = 1e-3
    ctrl = make("feedback_linearization", dt=dt)
    gains = tr.feedback_linearization_gains(conjugate_pair(-2.0, 1.0), jnp.array([-1.0, -3.0]))
    assert np.allclose(gains, (5.0, 4.0, 3.0, 4.0))
    r = dw.simulate(
        dw.DiffDrive(), ctrl, gains, jnp.array([1.15, 0.8, 0.0]), REF, dt=dt, steps=2500
    )
    ref = jax.vmap(REF.sample)(r.t)
    t, q = np.asarray(r.t), np.asarray(r.q)
    # the speed the law used at sample k is the integrator state: v_ref(0), then u[k-1, 0]
    v = np.concatenate([[float(REF.sample(0.0).v)], np.asarray(r.u[:-1, 0]), [np.nan]])[: len(t)]
    axes = [
        (ref.x - q[:, 0], ref.dx - v * np.cos(q[:, 2]), gains.k1, gains.k2),
        (ref.y - q[:, 1], ref.dy - v * np.sin(q[:, 2]), gains.k3, gains.k4),
    ]
    window = (t > 0.3) & (t < 2.4)
    for e, de, k1, k2 in axes:
        lam, modes = np.linalg.eig(np.array([[0.0, 1.0], [-float(k1), -float(k2)]]))
        xi = np.linalg.solve(modes, np.stack([np.asarray(e), np.asarray(de)]))
        for i in range(2):
            slope = np.polyfit(t[window], np.log(np.abs(xi[i, window])), 1)[0]
            assert abs(slope - lam[i].real) < 0.05 * abs(lam[i].real)


def numpy_example_3_8(steps=910, Ts=0.033, k=(5.0, 4.0, 5.0, 4.0)):
    """Example 3.8 as the book's code runs it, step by step: the velocity states of the
    linearised model start at the reference's ``(ẋ_r(0), ẏ_r(0))`` and the ``v`` integrator
    at their norm; each step updates ``v`` before applying it; after the robot moved, the
    velocity states are ``(v cos φ, v sin φ)`` with that ``v`` and the new heading."""
    a, w1, w2 = 0.7, 2 * np.pi / 30, 4 * np.pi / 30

    def reference(t):  # x_r = 1.1 + 0.7 sin(2πt/30), y_r = 0.9 + 0.7 sin(4πt/30)
        return (
            np.array([1.1 + a * np.sin(w1 * t), 0.9 + a * np.sin(w2 * t)]),
            np.array([a * w1 * np.cos(w1 * t), a * w2 * np.cos(w2 * t)]),
            np.array([-a * w1**2 * np.sin(w1 * t), -a * w2**2 * np.sin(w2 * t)]),
        )

    _, vel, _ = reference(0.0)
    x, y, phi = 1.1 + 0.05, 0.9 - 0.1, 0.0
    dx, dy = vel
    v = math.hypot(dx, dy)
    qs, us = [(x, y, phi)], []
    for i in range(steps):
        r, dr, ddr = reference(i * Ts)
        u1 = ddr[0] + k[0] * (r[0] - x) + k[1] * (dr[0] - dx)
        u2 = ddr[1] + k[2] * (r[1] - y) + k[3] * (dr[1] - dy)
        F = np.array([[math.cos(phi), -v * math.sin(phi)], [math.sin(phi), v * math.cos(phi)]])
        v_dot, omega = np.linalg.solve(F, [u1, u2])
        v = v + Ts * v_dot
        us.append((v, omega))
        x, y, phi = x + Ts * v * math.cos(phi), y + Ts * v * math.sin(phi), phi + Ts * omega
        dx, dy = v * math.cos(phi), v * math.sin(phi)
        qs.append((x, y, phi))
    return np.array(qs), np.array(us)


def test_example_3_8_matches_the_books_code_step_by_step():
    setup = book.example("3.8")
    r = setup.run()
    q_ref, u_ref = numpy_example_3_8()
    assert r.q.shape == q_ref.shape
    diff = np.asarray(r.q) - q_ref
    diff[:, 2] = (diff[:, 2] + np.pi) % (2 * np.pi) - np.pi  # the simulator wraps φ
    assert np.max(np.abs(diff)) < 1e-9
    assert np.max(np.abs(np.asarray(r.u) - u_ref)) < 1e-9


def test_feedback_linearization_first_step_uses_the_references_velocity():
    setup = book.example("3.8")
    ctrl, gains = setup.controller, setup.gains
    q0 = jnp.asarray(setup.q0)
    state = ctrl.init(gains, q0, REF)
    ref = REF.sample(0.0)
    assert float(state.v) == pytest.approx(float(ref.v))
    u, state1 = ctrl.step(gains, state, q0, REF, 0.0)
    u1 = ref.ddx + 5 * (ref.x - q0[0]) + 4 * (ref.dx - ref.dx)  # velocity states = ṙ_ref(0)
    u2 = ref.ddy + 5 * (ref.y - q0[1]) + 4 * (ref.dy - ref.dy)
    assert float(u[0]) == pytest.approx(float(state.v + 0.033 * u1))  # φ = 0
    assert float(u[1]) == pytest.approx(float(u2 / state.v))
    assert float(state1.v) == float(u[0])


def test_feedback_linearization_is_finite_at_standstill():
    ctrl = make("feedback_linearization", dt=0.033)
    gains = ctrl.default_gains
    goal = Pose(1.0, 1.0, 0.0)

    def command(v, gains):
        state = tr.SpeedState(v, jnp.zeros(2), 0.0)
        u, _ = ctrl.step(gains, state, jnp.zeros(3), goal, 0.0)
        return u

    u = command(0.0, gains)
    jac_v, jac_gains = jax.jacobian(command, argnums=(0, 1))(0.0, gains)
    assert np.all(np.isfinite(u)) and np.isfinite(jac_v).all()
    assert all(np.isfinite(leaf).all() for leaf in jax.tree_util.tree_leaves(jac_gains))
    # ω divides by v_min = 1e-3 there: bounded, and v̇ = k1 (x_r − x) starts the robot
    assert float(u[1]) == pytest.approx(5.0 * 1.0 / 1e-3)
    assert float(u[0]) == pytest.approx(0.033 * 5.0)
    r = dw.simulate(dw.DiffDrive(), ctrl, gains, jnp.zeros(3), goal, dt=0.033, steps=300)
    assert np.all(np.isfinite(r.q))


# --- the book's examples ------------------------------------------------------------------


def second_half_position_error(rollout, reference=REF):
    e = np.asarray(metrics.errors(rollout, reference).position)
    return e[len(e) // 2 :].max()


@pytest.mark.parametrize("num", ["3.8", "3.9", "3.10", "3.11", "3.12"])
def test_book_examples_track_the_figure_eight(num):
    setup = book.example(num)
    assert setup.steps == 910 and setup.dt == 0.033
    assert setup.steps == book.book_steps(30, 0.033)
    r = setup.run()
    assert second_half_position_error(r) < 5e-3


def test_example_3_8_starts_off_the_reference():
    np.testing.assert_allclose(book.example("3.8").q0, (1.15, 0.8, 0.0))


@pytest.mark.parametrize("name", LYAPUNOV_LAWS)
def test_constant_gain_variants_track(name):
    ctrl = make(name, schedule="constant")
    assert ctrl.default_gains.Kx == 3.0 and ctrl.default_gains.Ky == 30.0
    r = dw.simulate(dw.DiffDrive(), ctrl, ctrl.default_gains, BOOK_START, REF, dt=0.033, steps=910)
    assert second_half_position_error(r) < 5e-3


def test_moving_point_lags_by_v_ref_over_K_v():
    setup = book.example("3.7")
    assert setup.dt == 0.03 and setup.steps == 1001
    assert setup.model == dw.Ackermann(d=0.1, alpha_max=math.pi / 4)
    r = setup.run()
    D = np.asarray(metrics.errors(r, REF).position)
    lag = np.asarray(jax.vmap(REF.sample)(r.t).v) / setup.gains.K_v
    half = slice(len(D) // 2, None)
    assert D[half].mean() > 0.03  # it does lag: no feedforward
    assert np.max(np.abs(D[half] - lag[half])) < 5e-3
    assert np.all(np.abs(r.u[:, 1]) <= math.pi / 4 + 1e-12)
    assert np.all(np.abs(r.u[:, 0]) <= 0.8 + 1e-12)


def test_moving_point_commands_the_book_law():
    ctrl = make("moving_point")
    q = jnp.array([0.0, 0.0, 0.0])
    goal = Pose(-1.0, 0.1)  # behind: e ≈ π − 0.1, so v < 0 and α = 2 arctan(tan e) ≈ −0.2
    u, _ = ctrl.step(ctrl.default_gains, None, q, goal, 0.0)
    e = math.atan2(0.1, -1.0)
    assert float(u[0]) == pytest.approx(-min(5 * math.hypot(1.0, 0.1), 0.8))
    assert float(u[1]) == pytest.approx(2 * math.atan(math.tan(e)))
    # abeam (the book's start): forward, steering toward the point, whichever way it rounds
    for phi in (0.0, 1e-15, -1e-15):
        u, _ = ctrl.step(ctrl.default_gains, None, jnp.array([0.0, 0.0, phi]), Pose(0, 1), 0.0)
        np.testing.assert_allclose(u, [0.8, math.pi], rtol=1e-12)
    diff = make("moving_point", drive="diff")
    assert diff.command == "unicycle" and ctrl.command == "ackermann"


# --- Ackermann variants -------------------------------------------------------------------

FL_GAINS = tr.FeedbackLinearizationGains()


@pytest.mark.parametrize("name", LYAPUNOV_LAWS + ["feedback_linearization"])
def test_ackermann_variants_track(name):
    ctrl = make(name, dt=0.033) if name == "feedback_linearization" else make(name)
    q0 = jnp.array([1.15, 0.8, 0.0]) if name == "feedback_linearization" else BOOK_START
    # the figure eight needs up to α_ref = 0.875 rad: with π/3 of steering it is followed
    # exactly, with the book's π/4 it saturates at the tightest turns and deviates a little
    for alpha_max, tol in [(math.pi / 3, 5e-3), (math.pi / 4, 1e-2)]:
        car = dw.Ackermann(d=0.1, alpha_max=alpha_max)
        r = dw.simulate(car, ctrl, ctrl.default_gains, q0, REF, dt=0.033, steps=910)
        assert second_half_position_error(r) < tol
        assert np.all(np.abs(r.u[:, 1]) <= alpha_max + 1e-12)


# --- gradients ----------------------------------------------------------------------------


def tracking_cost(name, q0, steps=120, **config):
    ctrl = make(name, **config)
    dt = 0.03 if name == "moving_point" else 0.033
    model = dw.Ackermann() if name == "moving_point" else dw.DiffDrive()

    def cost(gains):
        return metrics.ise(dw.simulate(model, ctrl, gains, q0, REF, dt=dt, steps=steps), REF)

    return ctrl, cost


GRADIENT_CASES = [
    ("linear_tracking", {}),
    ("nonlinear_tracking", {}),
    ("periodic_tracking", {}),
    ("four_state_tracking", {}),
    ("linear_tracking", {"schedule": "constant"}),
    ("four_state_tracking", {"schedule": "constant"}),
    ("feedback_linearization", {"dt": 0.033}),
    ("moving_point", {}),
]


@pytest.mark.parametrize("name, config", GRADIENT_CASES)
def test_gradients_match_finite_differences(name, config, fd):
    ctrl, cost = tracking_cost(name, BOOK_START, **config)
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, float), ctrl.default_gains)
    if hasattr(gains, "n"):  # the integer n is checked, not differentiated
        n, gains = gains.n, gains._replace(n=None)
        cost = (lambda c: lambda free: c(free._replace(n=n)))(cost)
    got = jax.grad(cost)(gains)
    want = fd(cost, gains)
    for g_ad, g_fd in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(g_ad, g_fd, rtol=1e-5, atol=1e-9)


def test_gradient_in_the_poles_matches_finite_differences(fd):
    _, cost = tracking_cost("feedback_linearization", BOOK_START, dt=0.033)

    def pole_cost(p):  # p = (re, im) of the x pair, then two real y poles
        return cost(tr.feedback_linearization_gains(conjugate_pair(p[0], p[1]), p[2:]))

    p = jnp.array([-2.0, 1.0, -1.5, -2.5])
    np.testing.assert_allclose(jax.grad(pole_cost)(p), fd(pole_cost, p), rtol=1e-5)


@pytest.mark.parametrize("name, config", GRADIENT_CASES)
def test_gradients_are_finite_starting_on_the_reference(name, config):
    ctrl, cost = tracking_cost(name, REF.sample(0.0).pose, **config)
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, float), ctrl.default_gains)
    value, grad = jax.value_and_grad(cost)(gains)
    assert np.isfinite(value)
    assert all(np.isfinite(leaf) for leaf in jax.tree_util.tree_leaves(grad))


# --- configuration and gain checks --------------------------------------------------------


def test_gain_checks_name_the_gain_and_range():
    ctrl = make("linear_tracking")
    with pytest.raises(ValueError, match="zeta must be > 0"):
        ctrl.check(tr.TrackingGains(zeta=-0.1))
    with pytest.raises(ValueError, match="g must be > 0"):
        dw.simulate(
            dw.DiffDrive(), ctrl, tr.TrackingGains(g=0.0), BOOK_START, REF, dt=0.03, steps=2
        )
    four = make("four_state_tracking")
    with pytest.raises(ValueError, match="a must be > 2"):
        four.check(tr.FourStateGains(a=2.0))
    for n in (0.0, 1.5, -1.0):
        with pytest.raises(ValueError, match="n must be a positive integer"):
            four.check(tr.FourStateGains(n=n))
    four.check(tr.FourStateGains(n=1))
    with pytest.raises(ValueError, match="Ky must be > 0"):
        make("nonlinear_tracking", schedule="constant").check(tr.ConstantTrackingGains(Ky=0.0))
    with pytest.raises(ValueError, match="k3 must be > 0"):
        make("feedback_linearization", dt=0.03).check(FL_GAINS._replace(k3=-1.0))
    with pytest.raises(ValueError, match="K_v must be > 0"):
        make("moving_point").check(tr.MovingPointGains(K_v=0.0))


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match="schedule"):
        make("periodic_tracking", schedule="adaptive")
    with pytest.raises(ValueError, match="drive"):
        make("moving_point", drive="tank")
    with pytest.raises(ValueError, match="dt=0.03 differs"):
        dw.simulate(
            dw.DiffDrive(),
            make("feedback_linearization", dt=0.033),
            FL_GAINS,
            BOOK_START,
            REF,
            dt=0.03,
            steps=2,
        )


def test_vmap_over_gains_equals_a_loop_and_jit_equals_eager():
    ctrl = make("nonlinear_tracking")
    zetas = jnp.array([0.5, 0.9, 1.4])

    def final(zeta):
        r = dw.simulate(
            dw.DiffDrive(), ctrl, tr.TrackingGains(zeta=zeta), BOOK_START, REF, dt=0.033, steps=100
        )
        return r.q[-1]

    batched = jax.vmap(final)(zetas)
    np.testing.assert_allclose(batched, np.stack([final(z) for z in zetas]), atol=1e-12)
    q, ref = BOOK_START + 0.1, REF
    step = lambda g: ctrl.step(g, None, q, ref, 1.0)[0]  # noqa: E731
    np.testing.assert_allclose(jax.jit(step)(ctrl.default_gains), step(ctrl.default_gains))
