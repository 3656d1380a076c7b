"""Visual servoing (book Example 3.16): the camera model by hand, reaching the goal point,
stopping within 1 px, stopping when the feature is lost."""

import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr.book import book_steps
from diffwmr.controllers import make
from diffwmr.controllers.visual import Camera, VisualGains, goal_image, in_image, project
from diffwmr.references import Pose, Trajectory

CAM = Camera()
START = jnp.array([1.0, 0.0, np.deg2rad(100.0)])


@pytest.mark.parametrize(
    "q, point, pixel, depth",
    [
        # camera 0.5 m high, looking forward and 45° down: the axis meets the floor 0.5 m ahead
        ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (512.0, 384.0), np.sqrt(0.5)),
        # straight below the camera: 45° off the axis, tan 45° · 300 px below the centre
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (512.0, 384.0 + 300.0), np.sqrt(0.125)),
        # 0.5 m to the left of the axis point: x_cam = −0.5 m at depth √0.5 m
        (
            (0.0, 0.0, 0.0),
            (0.5, 0.5, 0.0),
            (512.0 - 300.0 * 0.5 / np.sqrt(0.5), 384.0),
            np.sqrt(0.5),
        ),
        # the same geometry from a turned, moved robot
        ((1.0, 2.0, np.pi / 2), (1.0, 2.5, 0.0), (512.0, 384.0), np.sqrt(0.5)),
        (
            (1.0, 2.0, np.pi / 2),
            (1.5, 2.5, 0.0),
            (512.0 + 300.0 * 0.5 / np.sqrt(0.5), 384.0),
            np.sqrt(0.5),
        ),
    ],
)
def test_projection_matches_hand_computation(q, point, pixel, depth):
    image = project(CAM, jnp.array(q), jnp.array(point))
    np.testing.assert_allclose(image.p, pixel, atol=1e-9)
    np.testing.assert_allclose(image.depth, depth, atol=1e-12)


def test_goal_image_is_the_robots_own_origin_and_the_point_behind_is_not_seen():
    np.testing.assert_allclose(goal_image(CAM, jnp.array([3.0, -1.0, 2.0])), [512.0, 684.0])
    behind = project(CAM, jnp.zeros(3), jnp.array([-1.0, 0.0, 0.0]))
    assert not in_image(CAM, behind)
    assert in_image(CAM, project(CAM, jnp.zeros(3), jnp.array([1.0, 0.3, 0.0])))


BOOK_STEPS = book_steps(15.0, 0.03)


def run(reference, q0=START, steps=BOOK_STEPS, gains=None):
    ctrl = make("visual_servoing")
    gains = ctrl.default_gains if gains is None else gains
    return dw.simulate(dw.DiffDrive(), ctrl, gains, q0, reference, dt=0.03, steps=steps)


def test_book_example_reaches_the_goal_and_stops_within_one_pixel():
    r = run(Pose(4.0, 4.0))
    q, u = np.asarray(r.q), np.asarray(r.u)
    assert np.hypot(q[-1, 0] - 4.0, q[-1, 1] - 4.0) < 2e-3
    feature = project(CAM, q[-1], jnp.array([4.0, 4.0, 0.0])).p
    assert np.linalg.norm(feature - goal_image(CAM, q[-1])) < 1.0
    stopped = np.flatnonzero(np.all(u == 0.0, axis=1))
    assert 0 < stopped[0] < len(u) - 50
    assert np.all(u[stopped[0] :] == 0.0)  # once within 1 px it stays put
    assert np.all(q[stopped[0] :] == q[stopped[0]])


def test_losing_the_feature_stops_the_robot():
    r = run(Pose(4.0, 4.0), q0=jnp.array([1.0, 0.0, -np.pi / 2]), steps=50)  # goal behind
    assert np.all(np.asarray(r.u) == 0.0) and np.all(r.q == r.q[0])

    # the goal point jumps behind the robot after 0.5 s: the robot drives, then stops
    def jumping(t):
        return jnp.where(t < 0.5, 2.0, -3.0), 0.3 + 0.0 * t

    r = run(Trajectory(jumping), q0=jnp.zeros(3), steps=40)
    lost = np.asarray(r.t[:-1]) >= 0.5
    assert np.all(np.any(r.u[~lost] != 0.0, axis=1))
    assert np.all(r.u[lost] == 0.0)
    assert np.all(r.q[lost.argmax() :] == r.q[lost.argmax()])


def test_derivative_in_gains_and_camera_matches_finite_differences():
    from tests.test_mpc import directional_check

    def cost(gains):
        r = run(Pose(4.0, 4.0), steps=40, gains=gains)
        return jnp.sum((r.q[-1, :2] - 4.0) ** 2)

    gains = VisualGains(
        k_v=0.002, k_omega=0.005, camera=Camera(alpha_f=300.0, tilt=0.8, t_LC=(0.01, 0.02, 0.5))
    )
    directional_check(cost, gains)
