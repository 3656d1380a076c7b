"""Particle-swarm tracking (book Examples 3.14–3.15): reproducible for a seed, within the
limits, converging on the figure eight. Kept cheap: 25 × 21 cost evaluations per step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import metrics
from diffwmr.controllers import make
from diffwmr.controllers.pso_control import PSOState, scale_onto_limits
from diffwmr.references import FigureEight

TS = 0.033
START = jnp.array([1.1, 0.8, 0.0])


def run(steps, **config):
    ctrl = make("pso_tracking", dt=TS, **config)
    return dw.simulate(
        dw.DiffDrive(), ctrl, ctrl.default_gains, START, FigureEight(), dt=TS, steps=steps
    )


def converged(r):
    e = metrics.errors(r, FigureEight()).position
    return e[0] > 0.09 and float(jnp.max(e[-100:])) < 1e-2


def test_book_example_3_15_same_seed_same_trajectory_and_it_converges():
    a, b = run(910, horizon=3, seed=7), run(910, horizon=3, seed=7)
    np.testing.assert_array_equal(a.q, b.q)
    assert converged(a)


def test_book_example_3_14_converges_within_the_limits():
    r = run(910)
    assert converged(r)
    assert np.all(np.abs(r.u) <= np.array([1.0, 15.0]) + 1e-12)
    assert np.any(np.isclose(np.abs(r.u[:, 1]), 15.0))  # the limit binds at the start


def test_scaling_keeps_the_curvature():
    u = scale_onto_limits(jnp.array([2.0, 10.0]), jnp.array([1.0, 15.0]))
    np.testing.assert_allclose(u, [1.0, 5.0])
    u = scale_onto_limits(jnp.array([0.5, -30.0]), jnp.array([1.0, 15.0]))
    np.testing.assert_allclose(u, [0.25, -15.0])
    np.testing.assert_allclose(scale_onto_limits(jnp.array([0.3, 1.0]), jnp.ones(2)), [0.3, 1.0])


def test_warm_started_one_step_search_finds_the_one_step_optimum():
    """With one prediction step the cost is a smooth function of p. The swarm starts about the
    last solution, so repeating the step at the same instant must walk to the minimiser
    (found here by brute force on a grid); the state carries that solution."""
    ctrl = make("pso_tracking", dt=TS)
    gains = ctrl.default_gains
    t = 2.0
    ref, nxt = FigureEight().sample(t), FigureEight().sample(t + TS)
    q = ref.pose + jnp.array([0.01, -0.01, 0.1])

    def J(p):
        v, w = ref.v + p[0], ref.omega + p[1]
        q1 = q + TS * jnp.stack([v * jnp.cos(q[2]), v * jnp.sin(q[2]), w])
        e = dw.controllers.robot_frame_error(q1, nxt.pose)
        return e @ (jnp.array(gains.Q) * e) + p @ (jnp.array(gains.R) * p)

    J = jax.jit(J)
    step = jax.jit(ctrl.step)
    state = ctrl.init(gains, q, FigureEight())
    values = []
    for _ in range(10):
        u, state = step(gains, state, q, FigureEight(), t)
        values.append(float(J(state.p)))
    np.testing.assert_allclose(u - jnp.stack([ref.v, ref.omega]), state.p)
    # the swarm draws from the key in the state: same key, same answer; other key, other answer
    cold = ctrl.init(gains, q, FigureEight())
    again = step(gains, cold, q, FigureEight(), t)[0]
    np.testing.assert_array_equal(again, step(gains, cold, q, FigureEight(), t)[0])
    other = step(gains, PSOState(jax.random.key(1), cold.p), q, FigureEight(), t)[0]
    assert np.max(np.abs(other - again)) > 1e-8
    grid = jnp.stack(jnp.meshgrid(jnp.linspace(-0.5, 0.8, 261), jnp.linspace(-8, 2, 501)), -1)
    best = float(jnp.min(jax.vmap(jax.vmap(J))(grid)))
    assert values[-1] <= best * (1 + 1e-2)
    assert values[0] <= 1.25 * best  # one book search from a cold start: within 25 %


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError, match=r"particles must be an integer in \[1, 1024\]"):
        make("pso_tracking", dt=TS, particles=0)
