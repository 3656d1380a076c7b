"""Orientation and forward-motion building blocks (book 3.2.1–3.2.2) against closed forms."""

import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr.controllers import make
from diffwmr.references import Pose


def first_time_reaching(t, y, level):
    return t[np.argmax(y >= level)]


def test_p_law_differential_drive_time_constant_is_one_over_K():
    ctrl = make("orientation")
    K, dt = 2.0, 1e-4
    r = dw.simulate(
        dw.DiffDrive(),
        ctrl,
        ctrl.default_gains._replace(K=K),
        jnp.zeros(3),
        Pose(phi=1.0),
        dt=dt,
        steps=int(3 / dt),
    )
    tau = first_time_reaching(np.asarray(r.t), np.asarray(r.q[:, 2]), 1 - np.exp(-1))
    assert abs(tau - 1 / K) < 1e-3
    assert np.all(np.diff(r.q[:, 2]) >= 0) and r.q[-1, 2] <= 1.0  # monotone, no overshoot
    assert abs(r.q[-1, 2] - 1.0) < 1e-2  # unit DC gain


def test_p_law_ackermann_time_constant_is_d_over_KV():
    ctrl = make("orientation", drive="ackermann")
    K, V, d, dt, step = 0.2, 0.5, 0.1, 1e-3, 0.02
    r = dw.simulate(
        dw.Ackermann(d=d),
        ctrl,
        ctrl.default_gains._replace(K=K, V=V),
        jnp.zeros(3),
        Pose(phi=step),
        dt=dt,
        steps=int(4 / dt),
    )
    tau = first_time_reaching(np.asarray(r.t), np.asarray(r.q[:, 2]) / step, 1 - np.exp(-1))
    assert abs(tau - d / (K * V)) / (d / (K * V)) < 0.01


def second_order_error(t, e0, wn, zeta):
    """e'' + 2ζω_n e' + ω_n² e = 0 with e(0)=e0, e'(0) = -2ζω_n e0 (underdamped)."""
    wd = wn * np.sqrt(1 - zeta**2)
    b = (-2 * zeta * wn * e0 + zeta * wn * e0) / wd
    return np.exp(-zeta * wn * t) * (e0 * np.cos(wd * t) + b * np.sin(wd * t))


@pytest.mark.parametrize("drive", ["diff", "ackermann"])
def test_pi_law_matches_natural_frequency_and_damping(drive):
    dt, K1, K2, V, d = 1e-4, 0.8, 1.0, 0.5, 0.1
    ctrl = make("orientation_pi", dt=dt, drive=drive)
    gains = ctrl.default_gains._replace(K1=K1, K2=K2, V=V if drive == "ackermann" else 0.0)
    model = dw.Ackermann(d=d) if drive == "ackermann" else dw.DiffDrive()
    e0 = 0.01
    r = dw.simulate(model, ctrl, gains, jnp.zeros(3), Pose(phi=e0), dt=dt, steps=int(8 / dt))
    if drive == "diff":
        wn, zeta = np.sqrt(K2), K1 / (2 * np.sqrt(K2))
    else:
        wn, zeta = np.sqrt(K2 * V / d), K1 * np.sqrt(V / d) / (2 * np.sqrt(K2))
    expected = second_order_error(np.asarray(r.t), e0, wn, zeta)
    assert np.max(np.abs((e0 - r.q[:, 2]) - expected)) < 2e-3 * e0 * max(wn, 1.0)


def test_command_filter_has_unit_dc_gain_and_time_constant_tau():
    ctrl = make("constant")
    tau, dt = 0.5, 1e-3
    act = dw.Actuator(tau=jnp.array([tau, tau]))
    r = dw.simulate(
        dw.DiffDrive(),
        ctrl,
        ctrl.default_gains._replace(v=1.0, omega=2.0),
        jnp.zeros(3),
        Pose(),
        dt=dt,
        steps=int(6 / dt),
        actuator=act,
    )
    k = int(round(tau / dt)) - 1  # u[k] is the filter output after k+1 updates: t = τ
    assert np.isclose(r.u[k, 0], 1 - np.exp(-1), atol=1e-12)
    assert np.isclose(r.u[k, 1], 2 * (1 - np.exp(-1)), atol=1e-12)
    assert np.allclose(r.u[-1], [1.0, 2.0], atol=1e-4)


def test_rate_limit_and_saturation():
    ctrl = make("constant")
    act = dw.Actuator(u_max=jnp.array([0.8, 1.0]), rate_max=jnp.array([2.0, 100.0]))
    r = dw.simulate(
        dw.DiffDrive(),
        ctrl,
        ctrl.default_gains._replace(v=5.0, omega=-3.0),
        jnp.zeros(3),
        Pose(),
        dt=0.01,
        steps=100,
        actuator=act,
    )
    assert np.allclose(np.diff(r.u[:40, 0]), 0.02)  # ramps at 2 m/s²
    assert np.allclose(r.u[-1], [0.8, -1.0])
    assert np.all(np.abs(r.u) <= np.array([0.8, 1.0]) + 1e-12)


def test_forward_motion_decays_distance_geometrically_and_saturates():
    ctrl = make("forward_motion")
    K, dt = 1.5, 0.01
    r = dw.simulate(
        dw.DiffDrive(),
        ctrl,
        ctrl.default_gains._replace(K=K),
        jnp.zeros(3),
        Pose(2.0, 0.0),
        dt=dt,
        steps=300,
    )
    D = 2.0 - np.asarray(r.q[:, 0])
    assert np.allclose(D, 2.0 * (1 - K * dt) ** np.arange(301), rtol=1e-9)
    sat = make("forward_motion", v_max=0.3)
    r = dw.simulate(
        dw.DiffDrive(),
        sat,
        sat.default_gains._replace(K=K),
        jnp.zeros(3),
        Pose(2.0, 0.0),
        dt=dt,
        steps=300,
    )
    assert np.max(r.u[:, 0]) <= 0.3 and np.isclose(r.u[0, 0], 0.3)


def test_unknown_drive_is_refused():
    with pytest.raises(ValueError, match=r"drive must be one of \('diff', 'ackermann'\)"):
        make("orientation", drive="tank")
    with pytest.raises(ValueError, match="controller must be one of"):
        make("no_such_law")
