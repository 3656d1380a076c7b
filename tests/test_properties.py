"""Properties over drawn inputs (hypothesis; issue 9).

- Moving the whole scene (start and reference: goal, waypoints or trajectory) by a rigid
  motion moves the rollout with it and leaves the commands unchanged, for a representative
  set of laws (one compile per law: the motion is an argument of one jitted rollout).
- The P orientation law's step response is monotone for any ``K > 0``, step in ``(−π, π)`` and
  ``dt < 1/K``: with Euler, ``e_k = e_0 (1 − K dt)^k`` exactly.
(``wrap_angle`` properties live in tests/test_math.py.)
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import diffwmr as dw
from diffwmr._math import wrap_angle
from diffwmr.controllers import make
from diffwmr.references import FigureEight, Pose, Trajectory, Waypoints
from tests.laws import FIRST, SCENES, TS

FEW = settings(max_examples=5, deadline=None, database=None)


def rotate(theta, xy):
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]])


def _moved_eight(t, motion):
    theta, shift = motion
    return tuple(rotate(theta, jnp.stack(FigureEight().position(t))) + shift)


def moved(reference, theta, shift):
    """``reference`` after rotating the plane by ``theta`` about the origin, then shifting."""
    if isinstance(reference, Pose):
        x, y = rotate(theta, jnp.array([reference.x, reference.y])) + shift
        return Pose(x, y, reference.phi + theta)
    if isinstance(reference, Waypoints):
        return Waypoints(
            jax.vmap(lambda p: rotate(theta, p) + shift)(jnp.asarray(reference.points))
        )
    assert reference == FigureEight()
    return Trajectory(_moved_eight, (theta, shift))


EQUIVARIANT = [
    next(s for s in SCENES if s.label == label)
    for label in (
        "reference_position(upgraded=True)",
        "intermediate_direction",
        "line_circle",
        "line_segments",
        "nonlinear_tracking",
        "feedback_linearization",
        "mpc_tracking",
        "visual_servoing",
    )
]
STEPS = 60


@functools.cache
def _rollout(label):
    scene = next(s for s in SCENES if s.label == label)
    ctrl = scene.controller()

    @jax.jit
    def run(theta, shift, q0):
        q0 = jnp.concatenate([rotate(theta, q0[:2]) + shift, q0[2:] + theta])
        ref = moved(scene.reference, theta, shift)
        return dw.simulate(scene.model, ctrl, ctrl.default_gains, q0, ref, dt=TS, steps=STEPS)

    return run


@pytest.mark.parametrize("scene", EQUIVARIANT, ids=lambda s: s.label)
@FEW
@given(
    theta=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
    offset=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-math.pi, math.pi)),
)
def test_rigid_motion_of_the_scene_moves_the_rollout(scene, theta, shift, offset):
    run = _rollout(scene.label)
    q0 = jnp.asarray(scene.q0, float) + jnp.asarray(offset)
    base = run(0.0, jnp.zeros(2), q0)
    other = run(theta, jnp.asarray(shift), q0)
    expected = jax.vmap(lambda p: rotate(theta, p) + jnp.asarray(shift))(base.q[:, :2])
    np.testing.assert_allclose(other.q[:, :2], expected, atol=1e-6)
    np.testing.assert_allclose(np.cos(other.q[:, 2] - base.q[:, 2] - theta), 1.0, atol=1e-9)
    np.testing.assert_allclose(other.u, base.u, atol=1e-6)


def test_the_equivariance_laws_exist():
    assert {s.name for s in EQUIVARIANT} <= set(FIRST)


# --- the P orientation law's step response ----------------------------------------------------

ORIENTATION_STEPS = 40


@jax.jit
def _orientation_step_response(K, dt, phi0, step):
    ctrl = make("orientation")
    gains = ctrl.default_gains._replace(K=K)
    q0 = jnp.stack([0.0, 0.0, phi0])
    ref = Pose(0.0, 0.0, phi0 + step)
    r = dw.simulate(dw.DiffDrive(), ctrl, gains, q0, ref, dt=dt, steps=ORIENTATION_STEPS)
    return wrap_angle(phi0 + step - r.q[:, 2]), r.q[:, 2]


@FEW
@given(
    K=st.floats(0.01, 100.0),
    fraction=st.floats(0.01, 0.99),  # K dt
    phi0=st.floats(-math.pi, math.pi),
    step=st.floats(1e-6, math.pi - 1e-6),
    sign=st.sampled_from((-1.0, 1.0)),
)
def test_p_orientation_step_response_is_monotone(K, fraction, phi0, step, sign):
    step = sign * step
    error, heading = _orientation_step_response(K, fraction / K, phi0, step)
    error = np.asarray(error)
    k = np.arange(ORIENTATION_STEPS + 1)
    np.testing.assert_allclose(error, step * (1.0 - fraction) ** k, rtol=0, atol=1e-12)
    assert np.all(error * np.sign(step) >= -1e-12)  # never overshoots (0 to rounding at the end)
    assert np.all(np.diff(np.abs(error)) <= 1e-12)  # the error only shrinks
    progress = np.unwrap(np.asarray(heading)) - phi0  # the heading moves one way, across ±π too
    assert np.all(np.diff(progress) * np.sign(step) >= -1e-12)
