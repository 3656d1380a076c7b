"""Model predictive tracking (book Example 3.13) against closed forms, a reference QP solver
and the book's tracking performance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

import diffwmr as dw
from diffwmr import metrics
from diffwmr.controllers import make
from diffwmr.controllers.mpc import MPCGains, box_qp
from diffwmr.references import FigureEight

TS = 0.033
START = jnp.array([1.1, 0.8, 0.0])


def run(ctrl, gains=None, q0=START, steps=910):
    return dw.simulate(
        dw.DiffDrive(),
        ctrl,
        ctrl.default_gains if gains is None else gains,
        q0,
        FigureEight(),
        dt=TS,
        steps=steps,
    )


@pytest.mark.parametrize("t", [0.0, 4.2, 17.0])
def test_horizon_one_is_the_closed_form_one_step_law(t):
    ctrl = make("mpc_tracking", dt=TS, horizon=1)
    gains = MPCGains(Q=(2.0, 30.0, 0.5), R=(1e-3, 2e-3), a_r=0.6)
    ref = FigureEight().sample(t)
    q = ref.pose + jnp.array([0.02, -0.03, 0.1])
    u, _ = jax.jit(ctrl.step)(gains, ctrl.init(gains, q, FigureEight()), q, FigureEight(), t)
    e = dw.controllers.robot_frame_error(q, ref.pose)
    (q1, _, q3), (r1, r2), a = gains.Q, gains.R, gains.a_r
    # one step: min q1 (a e_x − e_x⁺)² + q3 (a e_φ − e_φ⁺)² + r u² with e_x⁺ = e_x + Ts ω e_y − Ts v
    v_fb = TS * q1 * ((1 - a) * e[0] + TS * ref.omega * e[1]) / (TS**2 * q1 + r1)
    w_fb = TS * q3 * (1 - a) * e[2] / (TS**2 * q3 + r2)
    expected = [ref.v * np.cos(e[2]) + v_fb, ref.omega + w_fb]
    assert np.all(np.abs(np.asarray(expected)) < [1.0, 15.0])  # unsaturated
    np.testing.assert_allclose(u, expected, rtol=1e-12, atol=1e-12)


def test_book_example_tracks_within_5_mm_over_the_second_half():
    r = run(make("mpc_tracking", dt=TS))
    e = metrics.errors(r, FigureEight()).position
    assert e[0] > 0.09  # starts 10 cm off
    assert float(jnp.max(e[len(e) // 2 :])) < 5e-3
    assert np.all(np.abs(r.u) <= np.array([1.0, 15.0]))


def test_constrained_equals_unconstrained_with_loose_limits():
    loose = dict(dt=TS, v_max=50.0, omega_max=500.0)
    free = run(make("mpc_tracking", **loose), steps=200)
    boxed = run(make("mpc_tracking", constrained=True, **loose), steps=200)
    np.testing.assert_allclose(boxed.q, free.q, atol=1e-12)


def test_constrained_never_exceeds_limits_and_differs_from_clipping():
    limits = dict(dt=TS, v_max=0.3, omega_max=2.0)
    boxed = run(make("mpc_tracking", constrained=True, **limits), steps=300)
    clipped = run(make("mpc_tracking", **limits), steps=300)
    assert np.all(np.abs(boxed.u) <= np.array([0.3, 2.0]) + 1e-12)
    assert np.mean(np.isclose(np.abs(boxed.u[:, 1]), 2.0)) > 0.05  # the limits do bind
    assert np.max(np.abs(boxed.u - clipped.u)) > 1e-3  # planning with limits is not clipping


def test_box_qp_matches_a_reference_solver():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(8, 8))
    P = M @ M.T + 0.5 * np.eye(8)
    c = rng.normal(size=8) * 3
    lo, hi = -np.ones(8), np.ones(8) * 0.5
    x = box_qp(jnp.asarray(P), jnp.asarray(c), lo, hi, jnp.zeros(8), 3000)
    ref = minimize(
        lambda x: 0.5 * x @ P @ x - c @ x,
        np.zeros(8),
        jac=lambda x: P @ x - c,
        bounds=list(zip(lo, hi)),
        method="L-BFGS-B",
        options=dict(ftol=1e-15, gtol=1e-12),
    )
    assert np.any(np.isclose(np.asarray(x), hi)) and np.any(np.isclose(np.asarray(x), lo))
    np.testing.assert_allclose(x, ref.x, atol=1e-6)


def directional_check(cost, x, seed=0, h=1e-6, rtol=1e-5):
    """Forward-mode derivative of ``cost`` at ``x`` along a random direction (every leaf
    moves) against a central difference."""
    leaves, tree = jax.tree_util.tree_flatten(x)
    rng = np.random.default_rng(seed)
    d = jax.tree_util.tree_unflatten(
        tree, [jnp.asarray(rng.normal(size=np.shape(a))) * np.abs(a) for a in leaves]
    )
    _, along = jax.jvp(cost, (x,), (d,))
    shifted = [jax.tree_util.tree_map(lambda a, b, s=s: a + s * h * b, x, d) for s in (1, -1)]
    central = (cost(shifted[0]) - cost(shifted[1])) / (2 * h)
    assert abs(along) > 0
    np.testing.assert_allclose(along, central, rtol=rtol)


def test_derivative_in_the_gains_matches_finite_differences():
    ctrl = make("mpc_tracking", dt=TS)

    def cost(gains):
        return metrics.ise(run(ctrl, gains, steps=30), FigureEight())

    gains = MPCGains(Q=jnp.array([1.0, 40.0, 0.1]), R=jnp.array([1e-3, 1e-3]), a_r=0.65)
    directional_check(cost, gains)


def test_bad_configuration_and_gains_are_refused():
    with pytest.raises(ValueError, match=r"horizon must be an integer in \[1, 100\]"):
        make("mpc_tracking", dt=TS, horizon=0)
    ctrl = make("mpc_tracking", dt=TS)
    with pytest.raises(ValueError, match=r"gain a_r must be in \[0, 1\)"):
        run(ctrl, MPCGains(a_r=1.2), steps=2)
    with pytest.raises(ValueError, match="gain R must be 2 weights > 0"):
        run(ctrl, MPCGains(R=(0.0, 1e-3)), steps=2)


def test_vmap_over_starts_equals_a_loop():
    ctrl = make("mpc_tracking", dt=TS, constrained=True, v_max=0.5, omega_max=4.0)
    starts = START + 0.05 * jax.random.normal(jax.random.key(3), (4, 3))
    batch = run(ctrl, q0=starts, steps=50)
    for k in range(4):
        np.testing.assert_allclose(batch.q[k], run(ctrl, q0=starts[k], steps=50).q, atol=1e-12)
