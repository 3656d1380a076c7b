"""The optimal velocity profile along a path (book 3.4, Example 3.17).

A path ``u ↦ (x(u), y(u))`` is driven with ``v = √(x'² + y'²) u̇``; its curvature is
``κ = (x'y'' − y'x'')/(x'² + y'²)^{3/2}``, the radial acceleration ``a_r = v² κ`` and the
tangential ``a_t = (x'x'' + y'y'')/√(x'² + y'²) u̇² + √(x'² + y'²) ü``. The profile keeps

    ``(a_t/a_t,max)² + (a_r/a_r,max)² ≤ 1``,

and optionally ``|v| ≤ v_max``, the wheel speeds of a differential drive
``|v| (1 + |κ| L/2) ≤ v_wheel,max``, and given start/end speeds. These limits give the
maximum-speed curve ``u̇²_max(u)`` (radial limit ``√(a_r,max/|κ|)``, infinite where ``κ = 0``).
The book's construction integrates, from each turn point (a local maximum of ``|κ|``), the
largest tangential acceleration the ellipse leaves,

    ``ü = ±a_t,max √(1/(x'² + y'²) − (x'² + y'²) κ² u̇⁴/a_r,max²) − (x'x'' + y'y'')/(x'² + y'²) u̇²``,

forward (+) and backward (−), and takes the pointwise minimum. Here that minimum is computed
as two sweeps over the whole grid, so that no stretch is left bounded only by the curve: a
forward (accelerating) sweep from the start clipped to the maximum-speed curve, then a
backward (braking) sweep from the end clipped to the forward one. Every switch point of the
book's construction is where the sweeps touch the curve, and the result is the same
minimum; ``t(u)`` follows.

This is a planning tool, not a controller: it runs once, in float64 (a ``lax.scan`` per sweep),
in ``u`` on ``w = u̇²`` (``dw/du = 2ü``) with the step of the book's example. Each step takes
the largest constant ``ü`` the ellipse allows at both of its ends (the far end in closed
form), and the two sweeps repeat under their result until nothing changes (a braking sweep
can lower a point beside an accelerating step). So the returned samples, with constant ``ü``
between them, keep the ellipse (to rounding) and the speed and wheel limits; the total time
is first order in ``step``, a little above the optimum (Example 3.17: +0.26 % at 0.01,
+0.027 % at 0.001, +0.003 % at 0.0001). The excess is the grid's, not the sweeps': no
samples on the same grid that keep these limits with constant ``ü`` between them are faster
by more than 1e-4 (a convex program, solved in the tests), so no feasible profile at step
0.01 comes within 0.1 % of the optimum on this path. The result is a :class:`VelocityProfile`,
a time-parametrised reference (a pytree with ``sample(t)`` like :mod:`diffwmr.references`),
so every tracking controller can follow it.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr.references import flat_sample, sampled
from diffwmr.validation import check_range


@jax.tree_util.register_pytree_node_class
class VelocityProfile:
    """A path driven along its optimal velocity profile; a reference (``sample(t)``).

    Between grid points ``u_k`` the path parameter has the constant ``ü_k`` that joins
    ``u̇_k`` to ``u̇_{k+1}`` (``u(t)`` is C¹, ``v(t)`` continuous); before ``t = 0`` and after
    ``total_time`` it moves on with the end values of ``u̇``.

    Attributes:
        path: the path function ``u -> (x, y)`` or ``(u, params) -> (x, y)`` (static).
        params: its parameters (a pytree or ``None``).
        u: (n,) the grid of the path parameter. u_dot: (n,) ``u̇`` on it (1/s).
        t: (n,) the time at each grid point (s), ``t[0] = 0``.
        curvature: (n,) ``κ(u)`` (1/m). speed: (n,) ``v(u)`` (m/s).
        turn_index: (m,) grid indices of the turn points (the local maxima of ``|κ|``).
        pieces: (2, n) ``u̇(u)`` of the maximum-speed curve (``inf`` where unbounded) and of
            the forward sweep under it; ``u_dot`` is the backward sweep under the forward one.
    """

    def __init__(self, path, params, u, u_dot, t, curvature, speed, turn_index, pieces):
        self.path = path
        self.params = params
        self.u, self.u_dot, self.t = u, u_dot, t
        self.curvature, self.speed = curvature, speed
        self.turn_index, self.pieces = turn_index, pieces

    @property
    def total_time(self):
        """The time to drive the whole path (s)."""
        return self.t[-1]

    def _point(self, u):
        return self.path(u) if self.params is None else self.path(u, self.params)

    def parameter(self, t):
        """The path parameter ``u(t)`` (scalar ``t`` in s); differentiable in ``t``."""
        u, ud, tk = (jnp.asarray(a) for a in (self.u, self.u_dot, self.t))
        k = jnp.clip(jnp.searchsorted(tk, t, side="right") - 1, 0, u.shape[0] - 2)
        tau = t - tk[k]
        udd = (ud[k + 1] ** 2 - ud[k] ** 2) / (2.0 * (u[k + 1] - u[k]))
        inside = u[k] + ud[k] * tau + 0.5 * udd * tau**2
        before = u[0] + ud[0] * t
        after = u[-1] + ud[-1] * (t - tk[-1])
        return jnp.where(t < 0, before, jnp.where(t > tk[-1], after, inside))

    def position(self, t):
        """``(x, y)`` at time ``t`` (s)."""
        return self._point(self.parameter(t))

    def sample(self, t):
        """The reference at ``t``: pose, ``v_ref``, ``ω_ref`` by flatness (book 3.16–3.23)."""
        return flat_sample(self.position, t)

    def tree_flatten(self):
        children = (self.params, self.u, self.u_dot, self.t, self.curvature, self.speed)
        return children + (self.turn_index, self.pieces), self.path

    @classmethod
    def tree_unflatten(cls, path, children):
        return cls(path, *children)

    def __repr__(self):
        return (
            f"VelocityProfile({getattr(self.path, '__name__', self.path)}, "
            f"{len(self.u)} points, total_time={float(self.total_time):.4f} s)"
        )


def path_geometry(path, u, params=None):
    """``x', y', x'', y''`` of a path on a grid by automatic differentiation.

    Args:
        path: ``u -> (x, y)`` or ``(u, params) -> (x, y)``, written with ``jax.numpy``.
        u: (n,) grid of the path parameter.
    Returns:
        Four (n,) float64 NumPy arrays ``(x', y', x'', y'')`` (computed in float64 even when
        JAX runs in float32).
    """
    with jax.enable_x64(True):  # planning is float64 whatever the global setting
        ref = _geometry(path, jnp.asarray(u, dtype=jnp.float64), params)
        return tuple(np.asarray(a, dtype=float) for a in (ref.dx, ref.dy, ref.ddx, ref.ddy))


@partial(jax.jit, static_argnums=0)
def _geometry(path, u, params):
    """The path's samples on the grid ``u``, one compiled program per path: vmapped op by op,
    every primitive of the derivatives was compiled alone, for each grid size (a sine path's
    profile: 2.4 s, now 0.5 s)."""
    position = path if params is None else (lambda s: path(s, params))
    return jax.vmap(lambda s: flat_sample(position, s))(u)


def _turn_points(abs_kappa, rtol=1e-9):
    """Indices of the local maxima of ``|κ|`` (ends included when not below their neighbour).

    A plateau (equal within ``rtol``, e.g. a circular arc) counts by its two ends, so a circle
    gives two turn points, not thousands.
    """
    k = abs_kappa
    tol = rtol * k.max()
    left = np.concatenate([[True], k[1:] >= k[:-1] - tol])
    right = np.concatenate([k[:-1] >= k[1:] - tol, [True]])
    peak = left & right & (k > 0)
    inner = peak.copy()
    inner[1:-1] = peak[:-2] & peak[1:-1] & peak[2:]
    inner[[0, -1]] = False
    return np.flatnonzero(peak & ~inner)


_ROUNDS = 40  # at most this many further forward–backward rounds


@jax.jit
def _scan_pass(w0, w_cap, s2, dot, kappa, du, a_r_max, a_t_max):
    def slope(w, s2_k, dot_k, kappa_k):  # dw/du = 2ü at the ellipse's largest a_t
        radial = s2_k * kappa_k * w / a_r_max
        a_t = a_t_max * jnp.sqrt(jnp.maximum(0.0, 1.0 - radial * radial) / s2_k)
        return 2.0 * (a_t - dot_k / s2_k * w)

    def advance(w, point):
        here, there, cap_next = point[:3], point[3:6], point[6]
        finite = jnp.isfinite(w)
        w = jnp.where(finite, w, 0.0)
        start = slope(w, *here)
        # the far end: the largest x with x ≤ w + du slope(x), i.e. αx − w ≤ β √(1 − c²x²)
        # (α = 1 + 2 du d, d = (x'x'' + y'y'')/(x'² + y'²), β = 2 du a_t,max/√(x'² + y'²),
        # c = (x'² + y'²) κ/a_r,max, α > 0 checked): the larger root of the squared equation
        s2_n, dot_n, kappa_n = there
        alpha = 1.0 + 2.0 * du * dot_n / s2_n
        beta = 2.0 * du * a_t_max / jnp.sqrt(s2_n)
        c = s2_n * kappa_n / a_r_max
        quad = alpha * alpha + beta * beta * c * c
        disc = jnp.maximum(quad - c * c * w * w, 0.0)
        far = (alpha * w + beta * jnp.sqrt(disc)) / quad
        nxt = jnp.clip(jnp.minimum(w + du * start, far), 0.0, cap_next)
        nxt = jnp.where(finite, nxt, cap_next)
        return nxt, nxt

    points = (s2[:-1], dot[:-1], kappa[:-1], s2[1:], dot[1:], kappa[1:], w_cap[1:])
    _, rest = jax.lax.scan(advance, w0, jnp.stack(points, axis=1))
    return jnp.concatenate([w0[None], rest])


def _pass(w_first, w_cap, s2, dot, kappa, du, a_r_max, a_t_max):
    """One sweep of ``w = u̇²`` along the arrays, each step with the largest constant ``ü``
    the ellipse leaves at both of its ends, clipped to ``w_cap``.

    Forward in ``u`` this is the accelerating pass; the braking pass is the same on the
    reversed arrays with ``dot`` negated (a decelerating piece seen backward in ``u``).
    Returns the (n,) pass (``inf`` where nothing bounds it).
    """
    with jax.enable_x64(True):  # planning is float64 whatever the global setting
        args = (min(w_first, w_cap[0]), w_cap, s2, dot, kappa, du, a_r_max, a_t_max)
        return np.asarray(_scan_pass(*(jnp.asarray(a, dtype=jnp.float64) for a in args)))


def optimal_velocity_profile(
    path: Callable,
    u_start: float,
    u_end: float,
    *,
    a_r_max: float,
    a_t_max: float,
    step: float = 1e-3,
    v_max: float | None = None,
    v_start: float | None = None,
    v_end: float | None = None,
    wheel_speed_max: float | None = None,
    track_width: float | None = None,
    params: Any = None,
    omega_max: float | None = None,
) -> VelocityProfile:
    """The fastest speed profile along a path within the acceleration ellipse (book 3.4).

    Args:
        path: ``u -> (x, y)`` (or ``(u, params) -> (x, y)``) in ``jax.numpy``, smooth, regular
            (``x'² + y'² > 0``) on ``[u_start, u_end]``.
        u_start, u_end: the path parameter's range.
        a_r_max, a_t_max: radial and tangential acceleration limits (m/s²), > 0.
        step: the integration step in ``u`` (Example 3.17: 0.001); the grid is
            ``linspace(u_start, u_end, round((u_end − u_start)/step) + 1)``.
        v_max: optional speed limit (m/s).
        v_start, v_end: optional speeds at the ends (m/s); otherwise the ends are free.
        wheel_speed_max: optional rim-speed limit of a differential drive (m/s), with
            ``track_width`` its ``L`` (m): ``|v| (1 + |κ| L/2) ≤ wheel_speed_max``.
        params: parameters passed to ``path``.
        omega_max: optional yaw-rate limit (rad/s): ``|v κ| ≤ omega_max``.
    Returns:
        :class:`VelocityProfile`.
    Raises:
        ValueError: bad limits, a singular path, a profile unbounded somewhere (a straight
            stretch with no speed limit to bound it), no feasible profile (``v_start``
            above the limit or too fast to brake in time, ``v_end`` out of reach), or a
            ``step`` too coarse for the parametrisation.
    """
    for name, value in (("a_r_max", a_r_max), ("a_t_max", a_t_max), ("step", step)):
        check_range(name, value, 0.0, open_low=True)
    check_range("u_end", u_end, u_start, open_low=True, text=f"> u_start = {u_start!r}")
    for name, value in (("v_max", v_max), ("wheel_speed_max", wheel_speed_max)):
        if value is not None:
            check_range(name, value, 0.0, open_low=True, unit="m/s")
    if omega_max is not None:
        check_range("omega_max", omega_max, 0.0, open_low=True, unit="rad/s")
    for name, value in (("v_start", v_start), ("v_end", v_end)):
        if value is not None:
            check_range(name, value, 0.0, unit="m/s")
    if (wheel_speed_max is None) != (track_width is None):
        raise ValueError("wheel_speed_max and track_width (L, m) must be given together")
    if track_width is not None:
        check_range("track_width", track_width, 0.0, open_low=True, unit="m")

    n = max(int(round((u_end - u_start) / step)) + 1, 2)
    u = np.linspace(u_start, u_end, n)
    du = u[1] - u[0]
    dx, dy, ddx, ddy = path_geometry(path, u, params)
    s2 = dx * dx + dy * dy
    if not np.all(s2 > 1e-18):
        raise ValueError("the path must be regular: x'² + y'² > 0 everywhere")
    kappa = (dx * ddy - dy * ddx) / s2**1.5
    abs_k = np.abs(kappa)
    with np.errstate(divide="ignore"):
        v_cap = np.sqrt(a_r_max / abs_k)
    if v_max is not None:
        v_cap = np.minimum(v_cap, v_max)
    if wheel_speed_max is not None:
        v_cap = np.minimum(v_cap, wheel_speed_max / (1.0 + 0.5 * abs_k * track_width))
    if omega_max is not None:
        with np.errstate(divide="ignore"):
            v_cap = np.minimum(v_cap, omega_max / abs_k)
    w_cap = v_cap**2 / s2
    dot = dx * ddx + dy * ddy
    if np.any(2.0 * du * np.abs(dot) / s2 >= 0.5):
        raise ValueError(
            f"step = {step!r} is too coarse for this parametrisation: it needs "
            "step · |x'x'' + y'y''|/(x'² + y'²) < 1/4 everywhere"
        )

    turns = _turn_points(abs_k)
    limits = (du, a_r_max, a_t_max)
    w_start = w_cap[0] if v_start is None else v_start**2 / s2[0]
    if w_start > w_cap[0] * (1.0 + 1e-9):
        raise ValueError(
            f"v_start = {v_start!r} m/s exceeds the speed limit at u_start "
            f"({np.sqrt(w_cap[0] * s2[0]):.6g} m/s): no feasible profile"
        )
    forward = _pass(w_start, w_cap, s2, dot, kappa, *limits)
    w_end = forward[-1] if v_end is None else v_end**2 / s2[-1]
    if w_end > forward[-1] * (1.0 + 1e-9):
        raise ValueError(
            f"v_end = {v_end!r} m/s is out of reach: at most "
            f"{np.sqrt(forward[-1] * s2[-1]):.6g} m/s at u_end within the limits, "
            "no feasible profile"
        )
    w = _pass(w_end, forward[::-1], s2[::-1], -dot[::-1], kappa[::-1], *limits)[::-1]
    if not np.all(np.isfinite(w)):
        raise ValueError(
            "the speed is unbounded somewhere on the path (no curvature, no speed limit): "
            "give v_max or end speeds"
        )
    # where the braking sweep lowered a point next to an accelerating step (at the crossings,
    # e.g. beside a turn point) that step may no longer be feasible: sweep again under the
    # result until nothing changes (each sweep only lowers; it settles geometrically, within
    # 2 … 30 rounds on the tested paths)
    for _ in range(_ROUNDS):
        again = _pass(w[0], w, s2, dot, kappa, *limits)
        again = _pass(again[-1], again[::-1], s2[::-1], -dot[::-1], kappa[::-1], *limits)[::-1]
        settled = np.max(np.abs(again - w)) <= 1e-13 * np.max(w)
        w = again
        if settled:
            break
    if v_start is not None and w[0] < w_start * (1.0 - 1e-9):
        raise ValueError(
            f"v_start = {v_start!r} m/s is too fast to brake in time within the limits "
            f"(at most {np.sqrt(w[0] * s2[0]):.6g} m/s at u_start): no feasible profile"
        )
    u_dot = np.sqrt(w)
    mean = u_dot[:-1] + u_dot[1:]
    if np.any(mean <= 0):
        raise ValueError("the profile stands still on a stretch of the path")
    t = np.concatenate([[0.0], np.cumsum(2.0 * du / mean)])
    return VelocityProfile(
        path,
        params,
        u,
        u_dot,
        t,
        kappa,
        u_dot * np.sqrt(s2),
        turns,
        np.sqrt(np.stack([w_cap, forward])),
    )


class ProfileProblem(NamedTuple):
    """A velocity-profile planning set-up (e.g. the book's Example 3.17); ``run()`` solves it.

    Attributes mirror :func:`optimal_velocity_profile`; ``name`` and ``title`` label it.
    """

    name: str
    title: str
    path: Callable
    u_start: float
    u_end: float
    a_r_max: float
    a_t_max: float
    step: float = 1e-3
    options: dict = {}

    def run(self, **overrides):
        """The :class:`VelocityProfile` (``overrides``: further keyword arguments)."""
        return optimal_velocity_profile(
            self.path,
            self.u_start,
            self.u_end,
            a_r_max=self.a_r_max,
            a_t_max=self.a_t_max,
            **{"step": self.step, **self.options, **overrides},
        )


def plot_velocity_profile(profile, title=None, path=None):
    """Book-style figure of a profile: the path coloured by speed, ``u̇(u)`` with the
    maximum-speed curve, the sweeps and the turn points, and ``v(t)``, ``ω(t)``.

    Returns:
        The matplotlib figure (written to ``path`` if given).
    """
    from diffwmr.plot import _pyplot

    plt = _pyplot()
    p = profile
    u = np.asarray(p.u)
    xy = np.asarray(jax.vmap(lambda s: jnp.stack(p._point(s)))(jnp.asarray(u)))
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    dots = ax.scatter(xy[:, 0], xy[:, 1], c=p.speed, s=2, cmap="viridis")
    turns = np.asarray(p.turn_index, dtype=int)
    ax.plot(xy[turns, 0], xy[turns, 1], "rx", ms=8, label="turn points")
    fig.colorbar(dots, ax=ax, label="v [m/s]")
    ax.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="path")
    ax.legend(fontsize=8)
    ax = axes[0, 1]
    cap, forward = np.asarray(p.pieces)
    ax.plot(u, cap, "C3:", lw=1.2, label="maximum-speed curve")
    ax.plot(u, forward, "C0--", lw=1.0, label="forward (accelerating) sweep")
    ax.plot(u, p.u_dot, "k", lw=1.8, label="profile (backward sweep under it)")
    ax.plot(u[turns], np.asarray(p.u_dot)[turns], "rx", ms=8)
    ax.set(xlabel="u", ylabel="u̇ [1/s]", title="the limit and the two sweeps")
    ax.set_ylim(0, 1.5 * np.max(p.u_dot))
    ax.legend(fontsize=8)
    ts = np.linspace(0.0, float(p.total_time), 2001)
    ref = sampled(p, ts)
    axes[1, 0].plot(ts, np.asarray(ref.v))
    axes[1, 0].set(xlabel="t [s]", ylabel="v [m/s]")
    axes[1, 1].plot(ts, np.asarray(ref.omega))
    axes[1, 1].set(xlabel="t [s]", ylabel="ω [rad/s]")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    fig.suptitle(title or f"optimal velocity profile, total time {float(p.total_time):.3f} s")
    fig.tight_layout()
    if path is not None:
        from diffwmr.files import save_figure

        save_figure(fig, path)  # atomically, never through a link
    return fig


def save_profile(profile, out, stem, title=None):
    """Write ``stem.npz`` (u, u_dot, t, speed, curvature, turn_index, pieces) and ``stem.png``
    to the folder ``out``; returns their paths."""
    from pathlib import Path

    out = Path(out)
    npz, png = out / f"{stem}.npz", out / f"{stem}.png"
    from diffwmr.files import write_npz

    write_npz(
        npz,
        **{
            name: np.asarray(getattr(profile, name))
            for name in ("u", "u_dot", "t", "speed", "curvature", "turn_index", "pieces")
        },
    )
    plot_velocity_profile(profile, title=title, path=png)
    return npz, png
