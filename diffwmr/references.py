"""References: trajectories and goals as pytrees, sampled at a time ``t``.

A trajectory is given by its position ``t ↦ (x_r, y_r)`` alone; the pose and the feedforward
``v_ref, ω_ref`` follow from flatness (book 3.16–3.23) with the time derivatives computed by
``jax.jvp``, so any smooth user-written trajectory gets exact feedforward. A goal pose is a
constant reference with zero feedforward.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffwmr._math import arctan2, cos, safe_atan2, safe_div, safe_norm, sin, wrap_angle


class RefSample(NamedTuple):
    """The reference at one instant; all fields are scalars.

    ``(x, y, phi)`` is the reference pose (m, m, rad), ``v`` and ``omega`` the feedforward
    (book 3.16, 3.18: m/s, rad/s), ``dx, dy, ddx, ddy`` the first and second time derivatives
    of the position.
    """

    x: Any
    y: Any
    phi: Any
    v: Any
    omega: Any
    dx: Any
    dy: Any
    ddx: Any
    ddy: Any

    @property
    def pose(self):
        """``(x, y, φ)`` as a (3,) array."""
        return jnp.stack([self.x, self.y, self.phi])

    def alpha(self, d):
        """Ackermann feedforward steering ``α_ref = arctan(d ω_ref / v_ref)`` (book 3.21–3.23)."""
        from diffwmr.models import Ackermann

        return Ackermann(d=d).steering(self.v, self.omega)


def flat_sample(position, t, reverse=False):
    """Sample a trajectory given by ``position(t) -> (x, y)`` by differential flatness.

    ``v_ref = ±√(ẋ² + ẏ²)``, ``φ_ref = atan2(ẏ, ẋ) (+π when reversing)``,
    ``ω_ref = (ẋ ÿ − ẏ ẍ)/(ẋ² + ẏ²)`` (book 3.16–3.18). Where the reference stands still
    (``ẋ = ẏ = 0``) ``φ_ref = 0`` and ``ω_ref = 0``, finite in value and gradient.
    """
    t = jnp.asarray(t, dtype=jnp.result_type(float))

    def pos(s):
        x, y = position(s)
        return jnp.stack([jnp.asarray(x, t.dtype), jnp.asarray(y, t.dtype)])

    def pos_and_vel(s):
        return jax.jvp(pos, (s,), (jnp.ones_like(s),))

    (p, dp), (_, ddp) = jax.jvp(pos_and_vel, (t,), (jnp.ones_like(t),))
    dx, dy, ddx, ddy = dp[0], dp[1], ddp[0], ddp[1]
    speed = safe_norm(dx, dy)
    heading = safe_atan2(dy, dx)
    omega = safe_div(dx * ddy - dy * ddx, dx * dx + dy * dy)
    reverse = jnp.asarray(reverse)
    v = jnp.where(reverse, -speed, speed)
    phi = jnp.where(reverse, wrap_angle(heading + jnp.pi), heading)
    return RefSample(p[0], p[1], phi, v, omega, dx, dy, ddx, ddy)


class FigureEight(NamedTuple):
    """The book's figure eight (Examples 3.7–3.15):
    ``x_r = x0 + ax sin(2πt/T)``, ``y_r = y0 + ay sin(4πt/T)``.
    """

    x0: float = 1.1
    y0: float = 0.9
    ax: float = 0.7
    ay: float = 0.7
    period: float = 30.0
    reverse: bool = False

    def position(self, t):
        w = 2.0 * jnp.pi / self.period
        return self.x0 + self.ax * sin(w * t), self.y0 + self.ay * sin(2.0 * w * t)

    def sample(self, t):
        return flat_sample(self.position, t, self.reverse)


class Circle(NamedTuple):
    """A circle of ``radius`` about ``(cx, cy)`` run at angular rate ``rate`` (rad/s; > 0 CCW)."""

    cx: float = 0.0
    cy: float = 0.0
    radius: float = 1.0
    rate: float = 0.2
    phase: float = 0.0
    reverse: bool = False

    def position(self, t):
        a = self.phase + self.rate * t
        return self.cx + self.radius * cos(a), self.cy + self.radius * sin(a)

    def sample(self, t):
        return flat_sample(self.position, t, self.reverse)


@jax.tree_util.register_pytree_node_class
class Trajectory:
    """Any smooth trajectory ``fn(t) -> (x, y)`` or ``fn(t, params) -> (x, y)``.

    ``params`` is a pytree (differentiable, vmappable); ``fn`` is static.

    Example:
        >>> ref = Trajectory(lambda t, p: (p[0] * t, jnp.sin(t)), params=jnp.array([0.3]))
    """

    def __init__(self, fn: Callable, params: Any = None, reverse: Any = False):
        self.fn = fn
        self.params = params
        self.reverse = reverse

    def position(self, t):
        return self.fn(t) if self.params is None else self.fn(t, self.params)

    def sample(self, t):
        return flat_sample(self.position, t, self.reverse)

    def tree_flatten(self):
        return (self.params, self.reverse), self.fn

    @classmethod
    def tree_unflatten(cls, fn, children):
        return cls(fn, *children)

    def __repr__(self):
        return f"Trajectory({getattr(self.fn, '__name__', self.fn)}, params={self.params!r})"


class Pose(NamedTuple):
    """A constant goal pose ``(x, y, phi)``: zero feedforward."""

    x: float = 0.0
    y: float = 0.0
    phi: float = 0.0

    def sample(self, t):
        t = jnp.asarray(t, dtype=jnp.result_type(float))
        zero = jnp.zeros_like(t)
        x, y, phi = (jnp.asarray(c, t.dtype) + zero for c in (self.x, self.y, self.phi))
        return RefSample(x, y, phi, zero, zero, zero, zero, zero, zero)


class Waypoints(NamedTuple):
    """A polyline through ``points`` (n, 2), n ≥ 2 (book "following line segments").

    As a reference it samples as its last point, heading along the last segment.
    """

    points: Any

    def sample(self, t):
        p = jnp.asarray(self.points, dtype=jnp.result_type(float))
        last = p[-1] - p[-2]
        return Pose(p[-1, 0], p[-1, 1], arctan2(last[1], last[0])).sample(t)


@jax.jit
def sampled(reference, t):
    """``reference.sample`` at every time of ``t`` (n,) (s): a :class:`RefSample` of (n,)
    fields. One compiled program per reference type and shape of ``t`` (its numbers are
    arguments); outside jit, a vmap of ``sample`` would run op by op (seconds)."""
    return jax.vmap(reference.sample)(jnp.asarray(t))


REFERENCES = {"figure_eight": FigureEight, "circle": Circle, "pose": Pose, "waypoints": Waypoints}
