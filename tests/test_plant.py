"""The faithful plant (issue 39): ``simulate(..., integrator="exact")`` against an independent
fine integration, its convergence order, fractional delays, and the wheel and steering limits
of :class:`diffwmr.Actuator`."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import diffwmr as dw
from diffwmr import actuators, book, plant
from diffwmr import config as cfg
from diffwmr.layout import Posture
from diffwmr.models import WheelMismatch
from diffwmr.scenarios import sample

SETUP = book.example("3.9")  # linear tracking law (book 3.9), figure eight, Ts = 0.033 s
NOMINAL = dw.DiffDrive(L=0.2, r=0.03)
ROBOT = dw.DiffDrive(L=0.21, r=0.03, r_right=0.0306, r_left=0.0297)
TAU = (0.05, 0.08)


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def _simulate(dt, steps, delay, integrator="exact", tau=TAU, model=ROBOT, **options):
    actuator = dw.Actuator(tau=None if tau is None else jnp.asarray(tau), delay=delay)
    return dw.simulate(
        model, SETUP.controller, SETUP.gains, jnp.asarray(SETUP.q0), SETUP.reference, dt=dt,
        steps=steps, integrator=integrator, actuator=actuator, controller_model=NOMINAL,
        **options,
    )  # fmt: skip


def _reference_run(dt, steps, delay, tau=TAU):
    """The same closed loop integrated independently: the law evaluated every ``dt`` (through
    JAX, on the sampled pose), the plant in continuous time — the pose and the lag
    ``τ u̇* = u − u*`` as one ODE solved by ``solve_ivp`` (rtol 1e-11) over each piece of
    constant input (no lag: the pose alone); the delayed command switches ``delay − ⌊delay⌋``
    into each hold; the robot's motion from the wheel rates the nominal model asks for."""
    controller, gains, reference = SETUP.controller, SETUP.gains, SETUP.reference
    law = jax.jit(lambda state, q, t: controller.step(gains, state, q, reference, t))
    lag = tau is not None

    def motion(u):  # the robot's (v, ω) for the command u = (v, ω): book eq. 2.2 by wheels
        w_right = (u[0] + 0.5 * u[1] * NOMINAL.L) / NOMINAL.r
        w_left = (u[0] - 0.5 * u[1] * NOMINAL.L) / NOMINAL.r
        rim_right, rim_left = ROBOT.r_right * w_right, ROBOT.r_left * w_left
        return 0.5 * (rim_right + rim_left), (rim_right - rim_left) / ROBOT.L

    def ode(t, z, u):
        v, omega = motion(z[3:] if lag else u)
        lagging = (u - z[3:]) / np.asarray(tau) if lag else np.zeros(2)
        return [v * math.cos(z[2]), v * math.sin(z[2]), omega, *lagging]

    whole, fraction = int(math.floor(delay)), delay - math.floor(delay)
    q = np.asarray(SETUP.q0, float)
    state = controller.init(gains, jnp.asarray(q), reference)
    lagged, commands, poses = np.zeros(2), [], [q]
    arrived = lambda j: commands[j] if j >= 0 else np.zeros(2)  # at rest before the first
    for k in range(steps):
        u, state = law(state, jnp.asarray(q), k * dt)
        commands.append(np.asarray(u, float))
        earlier, later = arrived(k - whole - 1), arrived(k - whole)
        pieces = [(earlier, fraction * dt), (later, (1 - fraction) * dt)]
        z = np.concatenate([q, lagged])
        for u_held, h in pieces:
            if h > 0:
                z = solve_ivp(ode, (0.0, h), z, args=(u_held,), rtol=1e-11, atol=1e-13).y[:, -1]
        q, lagged = z[:3].copy(), z[3:]
        q[2] = (q[2] + math.pi) % (2 * math.pi) - math.pi  # the rollout wraps the heading
        poses.append(q)
    return np.array(poses)


@pytest.mark.parametrize("dt, tau", [(0.01, TAU), (0.02, TAU), (0.033, TAU), (0.033, None)])
def test_exact_plant_equals_an_independent_fine_integration_at_each_control_period(dt, tau):
    steps, delay = int(round(0.66 / dt)), 1.4
    expected = _reference_run(dt, steps, delay, tau)
    exact = np.asarray(_simulate(dt, steps, delay, tau=tau).q)
    error = np.abs(exact[:, :2] - expected[:, :2]).max()
    assert error < 1e-6, error  # measured 2e-10 … 3e-8 m with a lag; the issue asks 0.1 mm
    # the book's Euler at the same period is millimetres off: the test tells them apart
    euler = np.asarray(_simulate(dt, steps, round(delay), "euler", tau).q)
    rounded = _reference_run(dt, steps, round(delay), tau)
    assert np.abs(euler[:, :2] - rounded[:, :2]).max() > 1e-3


def test_end_pose_converges_at_the_fourth_order_as_the_substeps_shrink():
    # the standard run (3.9's law, figure eight) with a lag and a fractional delay, against
    # the independent fine integration
    steps = 20
    finest = _reference_run(0.033, steps, 1.4)[-1]
    substeps = np.array([1, 2, 4])
    end = lambda m: np.asarray(_simulate(0.033, steps, 1.4, substeps=m).q[-1])
    errors = [np.abs(end(m) - finest).max() for m in substeps]
    slope = np.polyfit(np.log(1.0 / substeps), np.log(errors), 1)[0]
    assert 3.7 < slope < 4.3, (slope, errors)
    assert errors[list(substeps).index(plant.SUBSTEPS)] < 1e-6  # the default meets 1e-6 m


def test_arc_is_the_closed_form_and_finite_in_value_and_gradient_at_zero_turn_rate():
    pose, v, h = Posture(0.3, -0.2, 0.7), 0.4, 0.033
    for omega in (1.3, -0.02):
        x, y, phi = plant.arc(pose, v, omega, h)
        np.testing.assert_allclose(
            [x, y, phi],
            [0.3 + v / omega * (math.sin(0.7 + omega * h) - math.sin(0.7)),
             -0.2 - v / omega * (math.cos(0.7 + omega * h) - math.cos(0.7)), 0.7 + omega * h],
            rtol=0, atol=1e-12,
        )  # fmt: skip
    end = lambda p: jnp.stack(plant.arc(Posture(p[0], p[1], p[2]), p[3], p[4], h))
    at_zero = jnp.array([0.3, -0.2, 0.7, 0.4, 0.0])
    with jax.debug_nans(True):
        jacobian = np.asarray(jax.jit(jax.jacobian(end))(at_zero))
    eps = 1e-6
    central = [(end(at_zero.at[i].add(eps)) - end(at_zero.at[i].add(-eps))) / (2 * eps)
               for i in range(5)]  # fmt: skip
    np.testing.assert_allclose(jacobian, np.stack(central, axis=1), rtol=1e-7, atol=1e-9)
    # ∂x/∂ω = −v h² sin φ / 2 at ω = 0
    assert jacobian[0, 4] == pytest.approx(-0.4 * h * h * math.sin(0.7) / 2, rel=1e-12)


def test_a_car_moves_on_its_arc_with_speed_scale_steer_gain_and_offset():
    car = dw.Ackermann(d=0.12, speed_scale=0.95, steer_gain=1.1, steer_offset=0.02)
    u, dt = dw.layout.Command(0.5, 0.3), 0.2
    pose, _, _ = plant.advance("exact", car, car, None, None, Posture(0.1, 0.2, 0.3), u, None,
                               dt, None)  # fmt: skip
    v, alpha = 0.95 * 0.5, 1.1 * 0.3 + 0.02

    def bicycle(t, q):
        return [v * math.cos(q[2]), v * math.sin(q[2]), v / 0.12 * math.tan(alpha)]

    expected = solve_ivp(bicycle, (0, dt), [0.1, 0.2, 0.3], rtol=1e-12, atol=1e-14).y[:, -1]
    np.testing.assert_allclose(np.asarray(pose), expected, rtol=0, atol=1e-11)


def test_a_whole_delay_given_as_a_float_is_the_integer_delay_and_a_fraction_lies_between():
    # a Delay's steps are data: each dtype compiles once
    delayed = lambda steps: np.asarray(_simulate(0.033, 20, dw.actuators.Delay(steps, 3)).q)
    whole = [delayed(jnp.array(n)) for n in (2, 3)]  # integer delays: one hold
    floats = [delayed(jnp.array(d)) for d in (2.0, 3.0, 2.5)]  # split holds
    np.testing.assert_allclose(floats[:2], whole, rtol=0, atol=1e-13)
    off_two, off_three = (np.abs(floats[2] - w).max() for w in whole)
    assert 1e-4 < off_two < np.abs(whole[1] - whole[0]).max() and off_three > 1e-4


def test_the_end_pose_is_differentiable_in_a_fractional_delay():
    end_x = lambda d: _simulate(0.033, 20, dw.actuators.Delay(d, 3)).q[-1, 0]
    with jax.debug_nans(True):
        slope = float(jax.jit(jax.grad(end_x))(jnp.array(1.4)))
    eps = 1e-6
    central = (end_x(jnp.array(1.4 + eps)) - end_x(jnp.array(1.4 - eps))) / (2 * eps)
    assert slope == pytest.approx(float(central), rel=1e-6) and abs(slope) > 1e-5


def test_a_fractional_delay_under_euler_or_rk4_is_refused_naming_the_actuator_delay():
    for integrator in ("euler", "rk4"):
        with pytest.raises(ValueError, match=r"Actuator.delay=1.4 \(a fraction of a control step\) "
                                             r'needs integrator="exact"'):  # fmt: skip
            _simulate(0.033, 10, 1.4, integrator)
    with pytest.raises(ValueError, match=r"Actuator.delay=.*needs integrator=\"exact\""):
        _simulate(0.033, 10, dw.actuators.Delay(jnp.array(1.0), 2), "euler")
    with pytest.raises(ValueError, match=r"an actuator delay of 10.5 steps is longer than the 10"):
        _simulate(0.033, 10, 10.5)
    with pytest.raises(ValueError, match=r"delay must be in \[0, 2\] \(steps\)"):
        _simulate(0.033, 10, dw.actuators.Delay(jnp.array(2.5), 2))


# --- wheel and steering limits ----------------------------------------------------------------


def _stack(actuator, commands, nominal=NOMINAL, dt=0.033):
    """The actuator's outputs for a sequence of commands, from rest."""
    state, out = actuators.init(actuator, jnp.zeros(2)), []
    for u in commands:
        u, state = actuators.apply(actuator, state, jnp.asarray(u, float), dt, nominal)
        out.append(u)
    return jnp.stack(out)


def test_a_command_beyond_the_wheel_speed_limit_is_clipped_wheel_by_wheel():
    act = dw.Actuator(wheel_speed_max=jnp.array([10.0, 20.0]))
    # both wheels asked 1/0.03 = 33.3 rad/s: clipped to (10, 20) rad/s, back to (v, ω)
    # v = 0.03 (10 + 20)/2 = 0.45 m/s, ω = 0.03 (10 − 20)/0.2 = −1.5 rad/s
    clipped, inside = np.asarray(_stack(act, [[1.0, 0.0], [0.1, 0.5]]))
    np.testing.assert_allclose(clipped, [0.45, -1.5], rtol=1e-12)
    np.testing.assert_allclose(inside, [0.1, 0.5], rtol=1e-12)  # (5 and 1.7 rad/s): untouched
    # a WheelMismatch controller model converts with its nominal
    mismatch = WheelMismatch(NOMINAL, ROBOT)
    np.testing.assert_allclose(_stack(act, [[1.0, 0.0]], mismatch)[0], [0.45, -1.5], rtol=1e-12)


def test_the_wheel_acceleration_and_steering_rate_limits_hold_between_control_steps():
    dt, accel = 0.033, 40.0
    short = SETUP._replace(steps=30)
    run = short.run(integrator="exact", actuator=dw.Actuator(wheel_accel_max=accel))
    rates = np.stack(NOMINAL.wheel_rates(*np.asarray(run.u).T), axis=-1)
    steps = np.abs(np.diff(np.concatenate([np.zeros((1, 2)), rates]), axis=0))
    assert steps.max() <= accel * dt * (1 + 1e-12)
    assert steps.max() > accel * dt * (1 - 1e-9)  # the limit acts
    free = np.stack(NOMINAL.wheel_rates(*np.asarray(short.run(integrator="exact").u).T), -1)
    assert np.abs(np.diff(free, axis=0)).max() > 3 * accel * dt  # (without the limit)

    car, rate = book.example("3.7"), 1.5
    run = car._replace(steps=30).run(integrator="exact", actuator=dw.Actuator(steer_rate_max=rate))
    alpha = np.concatenate([[0.0], np.asarray(run.u)[:, 1]])
    assert np.abs(np.diff(alpha)).max() <= rate * car.dt * (1 + 1e-12)
    assert np.abs(np.diff(alpha)).max() > rate * car.dt * (1 - 1e-9)
    assert np.abs(alpha).max() <= car.model.alpha_max


def test_the_limits_jitted_equal_eager_and_vmapped_equal_a_loop():
    commands = [[1.0, 2.0], [-0.8, 5.0], [0.2, -6.0], [0.0, 0.0]]

    def limited(speed, accel):
        act = dw.Actuator(wheel_speed_max=speed, wheel_accel_max=accel, u_max=jnp.array([0.6, 6.0]))
        return _stack(act, commands)

    limits = [(jnp.array([20.0, 15.0]), jnp.array(200.0)), (jnp.array([8.0, 30.0]), jnp.array(90))]
    eager = [limited(*lim) for lim in limits]
    np.testing.assert_allclose(jax.jit(limited)(*limits[0]), eager[0], rtol=0, atol=1e-15)
    batched = jax.vmap(limited)(*(jnp.stack(x) for x in zip(*limits)))
    np.testing.assert_allclose(batched, np.stack(eager), rtol=0, atol=1e-15)
    assert np.abs(eager[0] - eager[1]).max() > 0.05

    car = dw.Ackermann()
    steer = lambda r: _stack(dw.Actuator(steer_rate_max=r), [[0.5, 0.7], [0.5, -0.7]], car)
    rates = jnp.array([2.0, 9.0])
    np.testing.assert_allclose(jax.vmap(steer)(rates), np.stack([steer(r) for r in rates]),
                               rtol=0, atol=1e-15)  # fmt: skip
    np.testing.assert_allclose(jax.jit(steer)(rates[0]), steer(rates[0]), rtol=0, atol=1e-15)


def test_gradients_through_the_wheel_limits_are_finite_and_match_central_differences():
    def end_x(speed, zeta):
        tau, accel = jnp.asarray(TAU), jnp.array(60.0)
        act = dw.Actuator(wheel_speed_max=speed, wheel_accel_max=accel, tau=tau)
        short = SETUP._replace(steps=20)
        return short.run(SETUP.gains._replace(zeta=zeta), integrator="exact", actuator=act).q[-1, 0]

    speed, zeta = jnp.array(12.0), jnp.array(0.9)
    with jax.debug_nans(True):
        grads = jax.jit(jax.grad(end_x, argnums=(0, 1)))(speed, zeta)
    eps = 1e-6
    central = [(end_x(speed + eps, zeta) - end_x(speed - eps, zeta)) / (2 * eps),
               (end_x(speed, zeta + eps) - end_x(speed, zeta - eps)) / (2 * eps)]  # fmt: skip
    np.testing.assert_allclose(np.asarray(grads), np.asarray(central), rtol=1e-5, atol=1e-9)
    assert abs(float(grads[0])) > 1e-4  # the clip is active: the limit moves the robot


# --- the config keys --------------------------------------------------------------------------


def _spec(table, setup=SETUP):
    return cfg.scenario_spec(cfg.resolve(table, cfg.SCENARIOS, "scenarios."), setup)


def test_a_delay_in_seconds_is_drawn_on_the_interval_as_fractional_steps_under_exact():
    exact = SETUP._replace(options={"integrator": "exact"}, steps=20)
    spec = _spec({"delay_time": [0.02, 0.05]}, exact)
    batch = sample(spec, exact, seed=3, n=64)
    steps = np.asarray(batch.actuator.delay.steps)
    assert batch.actuator.delay.max_steps == 2 and steps.dtype.kind == "f"
    assert steps.min() >= 0.02 / 0.033 and steps.max() <= 0.05 / 0.033
    assert len(np.unique(np.round(steps, 6))) == 64  # continuous, not whole steps
    from diffwmr.scenarios import simulate_scenario

    one = jax.tree_util.tree_map(lambda x: x[0], batch)
    run = simulate_scenario(exact, exact.gains, one)
    assert np.isfinite(np.asarray(run.q)).all()
    with pytest.raises(ValueError, match=r'\[scenarios\] delay_time .* needs the set-up\'s '
                                         r'integrator = "exact"'):  # fmt: skip
        sample(_spec({"delay_time": [0.02, 0.05]}), SETUP, seed=0, n=2)
    with pytest.raises(ValueError, match=r"\[scenarios\] delay_time needs no \[scenarios\] "
                                         r"delay range other than the standard \[0, 6\] or "
                                         r"\[0, 0\] \(it replaces it\), got delay = \[1, 2\]"):
        sample(_spec({"delay_time": [0.02, 0.05], "delay": [1, 2]}, exact), exact, seed=0, n=2)
    with pytest.raises(ValueError, match=r"delay_time must be >= its low end 0.05 s"):
        sample(_spec({"delay_time": [0.05, 0.02]}, exact), exact, seed=0, n=2)
    with pytest.raises(ValueError, match=r"scenarios.delay_time must be 2 finite numbers >= 0"):
        _spec({"delay_time": [-0.01, 0.02]}, exact)


def test_a_limit_of_the_other_drive_is_refused_in_the_config_and_in_simulate():
    with pytest.raises(ValueError, match=r"\[scenarios.actuator\] steer_rate_max needs an "
                                         r"Ackermann set-up, got DiffDrive"):  # fmt: skip
        sample(_spec({"actuator": {"steer_rate_max": 2.0}}), SETUP, seed=0, n=2)
    car = book.example("3.7")
    with pytest.raises(ValueError, match=r"\[scenarios.actuator\] wheel_speed_max needs a "
                                         r"DiffDrive set-up, got Ackermann"):  # fmt: skip
        sample(_spec({"actuator": {"wheel_speed_max": [9.0, 9.0]}}, car), car, seed=0, n=2)
    with pytest.raises(ValueError, match=r"Actuator.steer_rate_max needs an Ackermann plant"):
        SETUP.run(actuator=dw.Actuator(steer_rate_max=1.0))
    with pytest.raises(ValueError, match=r"Actuator.wheel_accel_max needs a DiffDrive plant"):
        car.run(actuator=dw.Actuator(wheel_accel_max=1.0))
    with pytest.raises(ValueError, match=r"Actuator.wheel_speed_max must be > 0 \(rad/s\), got"):
        SETUP.run(actuator=dw.Actuator(wheel_speed_max=jnp.array([10.0, -1.0])))
    with pytest.raises(ValueError, match=r"substeps must be None or a positive integer, got 0"):
        SETUP.run(integrator="exact", actuator=dw.Actuator(tau=0.1), substeps=0)
    # the drive's own keys reach the scenario's actuator
    spec = _spec({"actuator": {"wheel_speed_max": [9.0, 8.0], "wheel_accel_max": [50.0, 40.0]}})
    drawn = sample(spec, SETUP, seed=0, n=2).actuator
    np.testing.assert_array_equal(drawn.wheel_speed_max, [[9.0, 8.0]] * 2)
    np.testing.assert_array_equal(drawn.wheel_accel_max, [[50.0, 40.0]] * 2)
    drawn = sample(_spec({"actuator": {"steer_rate_max": 2.0}}, car), car, seed=0, n=2).actuator
    np.testing.assert_array_equal(drawn.steer_rate_max, [2.0, 2.0])
