"""Image-based visual servoing to a point on the floor (book 3.3, Example 3.16).

A pinhole camera rides on the robot. A world point ``P_w`` images at

    ``p = S R_LCᵀ (R_z(−φ)ᵀ (P_w − (x, y, 0)) − t_LC)``, divided by ``p_3``,

with intrinsics ``S = [[αf, 0, c_x], [0, αf, c_y], [0, 0, 1]]`` (``c`` the image centre), the
camera's rotation ``R_LC = R_x(π/2) R_y(−π/2) R_x(tilt)`` (book: ``tilt = π/4``) and offset
``t_LC`` in the robot frame. The goal image point ``p0`` is the image of the robot's own origin
(``P_w = (x, y, 0)``): the feature sits there once the robot stands on the goal. The law

    ``v = k_v (p0_y − p_y)``,   ``ω = k_ω (p0_x − p_x)``

is zero once ``‖p0 − p‖ < 1 px``, or when the feature is not in the image (outside
``[0, width] × [0, height]`` or behind the camera).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp

from diffwmr._math import cos, safe_div, sin
from diffwmr.controllers.base import (
    Controller,
    check_option_positive,
    check_positive,
    register,
    stateless_init,
)
from diffwmr.layout import command_like
from diffwmr.validation import gain_check


def rotation_x(a):
    """``R_x(a) = [[1, 0, 0], [0, cos a, sin a], [0, −sin a, cos a]]`` (book 3.16)."""
    c, s = cos(a), sin(a)
    one, zero = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack(
        [jnp.stack([one, zero, zero]), jnp.stack([zero, c, s]), jnp.stack([zero, -s, c])]
    )


def rotation_y(a):
    """``R_y(a) = [[cos a, 0, −sin a], [0, 1, 0], [sin a, 0, cos a]]`` (book 3.16)."""
    c, s = cos(a), sin(a)
    one, zero = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack(
        [jnp.stack([c, zero, -s]), jnp.stack([zero, one, zero]), jnp.stack([s, zero, c])]
    )


def rotation_z(a):
    """``R_z(a) = [[cos a, sin a, 0], [−sin a, cos a, 0], [0, 0, 1]]`` (book 3.16)."""
    c, s = cos(a), sin(a)
    one, zero = jnp.ones_like(c), jnp.zeros_like(c)
    return jnp.stack(
        [jnp.stack([c, s, zero]), jnp.stack([-s, c, zero]), jnp.stack([zero, zero, one])]
    )


class Camera(NamedTuple):
    """A pinhole camera on the robot (Example 3.16), all fields differentiable.

    Attributes:
        alpha_f: focal length in pixels ``αf`` (px per unit of normalised image coordinate).
        width, height: image size (px); the principal point ``c`` is its centre.
        tilt: the last rotation of the mounting ``R_LC = R_x(π/2) R_y(−π/2) R_x(tilt)`` (rad):
            the camera looks forward and ``tilt`` down.
        t_LC: (3,) the camera's position in the robot frame (m).
    """

    alpha_f: Any = 300.0
    width: Any = 1024.0
    height: Any = 768.0
    tilt: Any = math.pi / 4
    t_LC: Any = (0.0, 0.0, 0.5)

    def intrinsics(self):
        """``S`` (3, 3)."""
        a, zero = jnp.asarray(self.alpha_f, float), jnp.zeros(())
        row0 = jnp.stack([a, zero, 0.5 * jnp.asarray(self.width, float)])
        row1 = jnp.stack([zero, a, 0.5 * jnp.asarray(self.height, float)])
        return jnp.stack([row0, row1, jnp.array([0.0, 0.0, 1.0])])

    def rotation(self):
        """``R_LC = R_x(π/2) R_y(−π/2) R_x(tilt)`` (3, 3)."""
        return rotation_x(jnp.pi / 2) @ rotation_y(-jnp.pi / 2) @ rotation_x(self.tilt)


class Image(NamedTuple):
    """An image point: ``p`` (2,) pixel coordinates and ``depth`` (m) along the optical axis."""

    p: Any
    depth: Any


def project(camera, q, point):
    """Image of the world point ``point`` (3,) seen from the robot pose ``q`` (3,) (Ex. 3.16).

    Returns:
        :class:`Image`; ``p`` is finite (0) for a point in the camera's plane (``depth = 0``).
    """
    q, point = jnp.asarray(q), jnp.asarray(point)
    robot = rotation_z(-q[2]).T @ (point - jnp.stack([q[0], q[1], jnp.zeros_like(q[0])]))
    homogeneous = camera.intrinsics() @ camera.rotation().T @ (robot - jnp.asarray(camera.t_LC))
    depth = homogeneous[2]
    return Image(safe_div(homogeneous[:2], depth), depth)


def in_image(camera, image):
    """Whether the image point lies in the picture (and in front of the camera)."""
    px, py = image.p[0], image.p[1]
    inside = (px >= 0) & (px <= camera.width) & (py >= 0) & (py <= camera.height)
    return inside & (image.depth > 0)


def goal_image(camera, q):
    """``p0``: the image of the robot's own origin ``(x, y, 0)`` (independent of the pose)."""
    q = jnp.asarray(q)
    return project(camera, q, jnp.stack([q[0], q[1], jnp.zeros_like(q[0])])).p


class VisualGains(NamedTuple):
    """Image-based law (Example 3.16): ``k_v`` (m/s per px), ``k_omega`` (rad/s per px), and
    the :class:`Camera`."""

    k_v: Any = 0.002
    k_omega: Any = 0.005
    camera: Any = Camera()


def _check_camera(gains):
    check_positive(gains.camera, "alpha_f", "width", "height")


_check_visual = gain_check(positive=("k_v", "k_omega"), extra=_check_camera)


@register("visual_servoing")
def visual_servoing(tolerance=1.0):
    """Drive to the reference's point ``(x_ref, y_ref, 0)`` from its image (Example 3.16).

    ``v = k_v (p0_y − p_y)``, ``ω = k_ω (p0_x − p_x)``; zero once ``‖p0 − p‖ < tolerance``
    (px, the book: 1) or when the feature is not in the image. Use a
    :class:`~diffwmr.references.Pose` reference as the goal point.
    """
    check_option_positive("tolerance", tolerance, "px")

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        camera = gains.camera
        feature = project(camera, q, jnp.stack([ref.x, ref.y, jnp.zeros_like(ref.x)]))
        error = goal_image(camera, q) - feature.p
        far = jnp.sum(error**2) >= tolerance**2
        act = far & in_image(camera, feature)
        u = (gains.k_v * error[1], gains.k_omega * error[0])
        return command_like(q, *(jnp.where(act, c, jnp.zeros_like(c)) for c in u)), state

    return Controller(stateless_init, step, VisualGains(), check=_check_visual, pose="soa")
