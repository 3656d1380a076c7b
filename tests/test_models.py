import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr.controllers import make
from diffwmr.references import Pose


def circle_end(q0, v, w, T):
    x0, y0, p0 = q0
    return np.array(
        [
            x0 + v / w * (np.sin(p0 + w * T) - np.sin(p0)),
            y0 - v / w * (np.cos(p0 + w * T) - np.cos(p0)),
        ]
    )


def run_constant(model, gains, q0, T, dt, integrator):
    steps = int(round(T / dt))
    ctrl = make("constant")
    return dw.simulate(model, ctrl, gains, q0, Pose(), dt=dt, steps=steps, integrator=integrator)


def test_constant_command_drives_a_circle_of_radius_v_over_omega():
    gains = make("constant").default_gains._replace(v=0.3, omega=0.6)
    q = run_constant(dw.DiffDrive(), gains, jnp.array([0.5, -0.2, 0.4]), 10.0, 1e-3, "rk4").q
    centre = np.array([0.5, -0.2]) + 0.5 * np.array([-np.sin(0.4), np.cos(0.4)])
    radius = np.hypot(q[:, 0] - centre[0], q[:, 1] - centre[1])
    assert np.allclose(radius, 0.3 / 0.6, atol=1e-10)


@pytest.mark.parametrize("integrator, order", [("euler", 1.0), ("rk4", 4.0)])
def test_integrator_convergence_order(integrator, order):
    q0 = np.array([0.0, 0.0, 0.3])
    gains = make("constant").default_gains._replace(v=1.0, omega=0.8)
    dts = np.array([0.2, 0.1, 0.05, 0.025])
    errs = []
    for dt in dts:
        q = run_constant(dw.DiffDrive(), gains, jnp.asarray(q0), 4.0, dt, integrator).q[-1]
        errs.append(np.linalg.norm(np.asarray(q[:2]) - circle_end(q0, 1.0, 0.8, 4.0)))
    slope = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    assert abs(slope - order) < 0.15, (slope, errs)


def test_wheel_speeds_round_trip():
    m = dw.DiffDrive(L=0.25)
    vr, vl = m.wheel_speeds(0.4, 1.2)
    assert np.isclose(vr, 0.4 + 0.15) and np.isclose(vl, 0.4 - 0.15)
    v, w = m.from_wheel_speeds(vr, vl)
    assert np.isclose(v, 0.4) and np.isclose(w, 1.2)


def test_structural_equivalence_same_path_for_both_drives():
    gains = make("constant").default_gains._replace(v=0.3, omega=0.9)
    q0 = jnp.array([1.0, 2.0, -0.5])
    diff = run_constant(dw.DiffDrive(), gains, q0, 5.0, 0.01, "euler")
    car = run_constant(dw.Ackermann(d=0.2, alpha_max=1.4), gains, q0, 5.0, 0.01, "euler")
    assert np.allclose(diff.q, car.q, atol=1e-12)
    assert np.allclose(car.u[:, 1], np.arctan(0.2 * 0.9 / 0.3))
    assert np.allclose(dw.Ackermann(d=0.2).yaw_rate(0.3, car.u[0, 1]), 0.9)


def test_batch_of_wheelbases_in_one_vmapped_call():
    gains = make("constant").default_gains._replace(v=0.3, omega=0.3)
    wheelbases = jnp.array([0.1, 0.2, 0.3])

    def final(d):
        model = dw.Ackermann(d=d, alpha_max=1.5)
        car_steer = dw.controllers.make("constant")
        r = dw.simulate(
            model,
            car_steer,
            gains,
            jnp.zeros(3),
            Pose(),
            dt=0.01,
            steps=100,
            controller_model=dw.Ackermann(d=0.2, alpha_max=1.5),
        )
        return r.q[-1, 2]

    headings = jax.vmap(final)(wheelbases)
    # The controller assumes d = 0.2: a shorter plant turns faster, a longer one slower.
    assert headings[0] > headings[1] > headings[2]
    assert np.isclose(headings[1], 0.3)


def test_ackermann_steering_is_finite_with_finite_gradient_at_standstill():
    car = dw.Ackermann()
    g = jax.grad(lambda v, w: car.steering(v, w), argnums=(0, 1))(0.0, 1.0)
    assert np.isfinite(car.steering(0.0, 1.0)) and all(np.isfinite(x) for x in g)


def test_unequal_wheels_closed_form_and_round_trip():
    m = dw.DiffDrive(L=0.25, r=0.03, r_right=0.031, r_left=0.029)
    w_right, w_left = m.wheel_rates(0.4, 1.2)
    assert np.isclose(w_right, (0.4 + 0.15) / 0.031) and np.isclose(w_left, (0.4 - 0.15) / 0.029)
    v, w = m.from_wheel_rates(w_right, w_left)
    assert np.isclose(v, 0.4, rtol=1e-14) and np.isclose(w, 1.2, rtol=1e-14)
    v, w = m.from_wheel_rates(10.0, 10.0)  # equal rates, unequal wheels: a left curve
    assert np.isclose(v, 0.3) and np.isclose(w, 10.0 * 0.002 / 0.25)
    assert dw.DiffDrive().radii == (0.03, 0.03)
    assert len(jax.tree_util.tree_leaves(dw.DiffDrive())) == 2  # unset radii are no leaves


def test_wheel_mismatch_with_unequal_wheels():
    nominal = dw.DiffDrive(L=0.2, r=0.03)
    plant = dw.DiffDrive(L=0.21, r=0.03, r_right=0.0306, r_left=0.0297)
    u = jnp.array([0.4, 1.5])
    q = jnp.array([0.0, 0.0, 0.3])
    wr, wl = (0.4 + 1.5 * 0.1) / 0.03, (0.4 - 1.5 * 0.1) / 0.03
    v, omega = (0.0306 * wr + 0.0297 * wl) / 2, (0.0306 * wr - 0.0297 * wl) / 0.21
    expected = [v * np.cos(0.3), v * np.sin(0.3), omega]
    got = dw.models.WheelMismatch(nominal, plant).derivative(q, u)
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_ackermann_speed_scale_and_steering_gain_and_offset():
    q = jnp.array([0.0, 0.0, 0.4])
    u = jnp.array([0.5, 0.2])
    car = dw.Ackermann(d=0.3)
    np.testing.assert_array_equal(
        car._replace(speed_scale=1.0, steer_gain=1.0, steer_offset=0.0).derivative(q, u),
        car.derivative(q, u),
    )
    got = car._replace(speed_scale=0.9, steer_gain=1.1, steer_offset=0.02).derivative(q, u)
    v, alpha = 0.45, 1.1 * 0.2 + 0.02
    np.testing.assert_allclose(
        got, [v * np.cos(0.4), v * np.sin(0.4), v / 0.3 * np.tan(alpha)], rtol=1e-12
    )
    assert len(jax.tree_util.tree_leaves(car)) == 2


# --- controller_model on a differential drive: the nominal model's wheel rates drive the
# plant's wheels (issue 30, deliver 3) ------------------------------------------------------

EIGHT = dw.book.example("3.9")
NOMINAL = EIGHT.model
ROBOT = dw.DiffDrive(L=0.21, r=0.03, r_right=0.0305, r_left=0.0295)  # the README's robot


def _eight(plant, steps=8, **options):  # the README's snippet at DIFFWMR_EXAMPLE_SIZE=8
    return dw.simulate(
        plant,
        EIGHT.controller,
        EIGHT.gains,
        EIGHT.q0,
        EIGHT.reference,
        dt=EIGHT.dt,
        steps=steps,
        **options,
    )


def test_controller_model_of_a_diff_drive_is_the_wheel_mismatch():
    believed = _eight(ROBOT, controller_model=NOMINAL)
    by_hand = _eight(dw.models.WheelMismatch(NOMINAL, ROBOT))
    np.testing.assert_allclose(believed.q, by_hand.q, rtol=0, atol=1e-13)
    # the controller believing in the plant itself: the robot's own (exact) wheel rates
    assert not np.allclose(believed.q, _eight(ROBOT).q, atol=1e-4)
    np.testing.assert_array_equal(_eight(NOMINAL).q, EIGHT.run().q[:9])


def _ise(plant, **options):
    return dw.metrics.ise(_eight(plant, **options), EIGHT.reference)


def test_gradient_wrt_the_plant_under_a_nominal_controller_is_central_differences():
    """The README's model-gradient snippet: nonzero, and central differences in float64."""
    grad = jax.grad(lambda p: _ise(p, controller_model=NOMINAL))(ROBOT)
    for field in ("L", "r_right", "r_left"):
        value, h = getattr(ROBOT, field), 1e-6
        up = _ise(ROBOT._replace(**{field: value + h}), controller_model=NOMINAL)
        down = _ise(ROBOT._replace(**{field: value - h}), controller_model=NOMINAL)
        fd = (up - down) / (2 * h)
        assert abs(getattr(grad, field)) > 1e-3, (field, getattr(grad, field))
        np.testing.assert_allclose(getattr(grad, field), fd, rtol=1e-6)


def test_a_kinematic_plants_track_width_cannot_move_the_loss_without_a_controller_model():
    """Physics, not a lost gradient: a controller believing in the plant commands (v, ω),
    which the kinematic model (book 2.2) follows whatever its L."""
    assert jax.grad(_ise)(ROBOT).L == 0.0
    assert jax.grad(lambda p: _ise(p, controller_model=NOMINAL))(ROBOT).L != 0.0


def test_a_controller_model_of_another_kind_is_refused():
    with pytest.raises(ValueError, match="controller_model must be a model of the plant's kind"):
        _eight(ROBOT, controller_model=dw.Ackermann())
    with pytest.raises(TypeError, match="controller_model must be a diffwmr model"):
        _eight(ROBOT, controller_model="nominal")
