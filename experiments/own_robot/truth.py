"""The true robot of the own-robot experiment, in NumPy alone (independent of diffwmr): the
book's Example 3.9 law computed every control period from noisy poses, its ``(v, ω)``
saturated and turned into wheel-rate commands with the nominal model, each wheel clipped at
its limit, delayed, lagged continuously (``τ ẇ + w = w_cmd``) and integrated with the pose by
classical RK4 at 1 ms (book eq. 2.2 with unequal wheels)."""

from __future__ import annotations

import numpy as np


def figure_eight(t, period, x0=1.1, y0=0.9, a=0.7):
    """The pose and feedforward ``(x, y, φ, v, ω)`` of the figure eight of ``period`` s at
    times ``t``, from its closed-form derivatives (book 3.16–3.18)."""
    w = 2 * np.pi / period
    x, y = x0 + a * np.sin(w * t), y0 + a * np.sin(2 * w * t)
    dx, dy = a * w * np.cos(w * t), 2 * a * w * np.cos(2 * w * t)
    ddx, ddy = -a * w**2 * np.sin(w * t), -4 * a * w**2 * np.sin(2 * w * t)
    v = np.hypot(dx, dy)
    return x, y, np.arctan2(dy, dx), v, (dx * ddy - dy * ddx) / v**2


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def closed_loop(truth, nominal, gains, q0, period, dt, steps, noise, seed, substep=1e-3):
    """Poses (steps + 1, n, 3) at the control instants of ``n`` runs from ``q0`` (n, 3) under
    the Example 3.9 law with ``gains`` ``(ζ, g)``; ``truth``: ``r_right``, ``r_left``, ``L``,
    ``tau`` (s), ``delay`` (control periods), ``wheel_speed_max`` (rad/s), ``u_max``."""
    zeta, g = gains
    r_r, r_l, track, tau = (truth[k] for k in ("r_right", "r_left", "L", "tau"))
    rng = np.random.default_rng(seed)
    n = q0.shape[0]
    s = np.concatenate([q0, np.zeros((n, 2))], axis=1).T  # x, y, φ, w_r, w_l
    queue = [np.zeros((2, n))] * truth["delay"]
    out = [s[:3].T.copy()]
    sub = int(round(dt / substep))
    h = dt / sub

    def f(s, w_cmd):
        x, y, phi, w_right, w_left = s
        v = 0.5 * (r_r * w_right + r_l * w_left)
        omega = (r_r * w_right - r_l * w_left) / track
        return np.stack(
            [v * np.cos(phi), v * np.sin(phi), omega, (w_cmd[0] - w_right) / tau,
             (w_cmd[1] - w_left) / tau]
        )

    for k in range(steps):
        xr, yr, phir, vr, wr = figure_eight(k * dt, period)
        m = s[:3] + np.asarray(noise)[:, None] * rng.standard_normal((3, n))
        ex = np.cos(m[2]) * (xr - m[0]) + np.sin(m[2]) * (yr - m[1])
        ey = -np.sin(m[2]) * (xr - m[0]) + np.cos(m[2]) * (yr - m[1])
        ephi = wrap(phir - m[2])
        K = 2 * zeta * np.sqrt(wr**2 + g * vr**2)
        v = np.clip(vr * np.cos(ephi) + K * ex, -truth["u_max"][0], truth["u_max"][0])
        omega = np.clip(wr + g * vr * ey + K * ephi, -truth["u_max"][1], truth["u_max"][1])
        half = 0.5 * nominal["L"] * omega
        cmd = np.clip(
            np.stack([v + half, v - half]) / nominal["r"],
            -truth["wheel_speed_max"],
            truth["wheel_speed_max"],
        )
        queue.append(cmd)
        w_cmd = queue.pop(0)
        for _ in range(sub):
            k1 = f(s, w_cmd)
            k2 = f(s + 0.5 * h * k1, w_cmd)
            k3 = f(s + 0.5 * h * k2, w_cmd)
            k4 = f(s + h * k3, w_cmd)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(s[:3].T.copy())
    return np.array(out)


def success(q, period, dt, tolerance=0.02, heading_tolerance=0.5, settle_time=5.0, bound=2.0):
    """Per run: within ``tolerance`` m and ``heading_tolerance`` rad of the reference from
    ``settle_time`` on and never ``bound`` m off (the criteria of ``diffwmr.metrics``)."""
    t = np.arange(q.shape[0]) * dt
    xr, yr, phir, _, _ = figure_eight(t, period)
    err = np.hypot(q[..., 0] - xr[:, None], q[..., 1] - yr[:, None])
    head = np.abs(wrap(q[..., 2] - phir[:, None]))
    late = t >= settle_time - 1e-9
    ok = (err[late].max(0) <= tolerance) & (head[late].max(0) <= heading_tolerance)
    return ok & (err.max(0) < bound) & np.all(np.isfinite(err), 0)
