"""A differential-drive robot written in NumPy alone, independent of diffwmr's code: its
wheel rates follow a continuous first-order lag ``τ ẇ + w = w_cmd`` of the delayed wheel-rate
commands, and the pose and the wheel rates are integrated together by classical RK4 at
``substeps`` sub-steps per sample (book eq. 2.2 kinematics). It makes logs for
identification checks whose structure is the physical one, not the library's discrete
actuator."""

from __future__ import annotations

import numpy as np

ISSUE_ROBOT = {"r_right": 0.0508, "r_left": 0.0493, "L": 0.309, "tau": 0.06, "delay": 1}
"""The robot of issue 30: unequal wheels, a 60 ms continuous motor lag, one 50 ms sample of
delay (nominal ``L = 0.3``, ``r = 0.05``)."""
ISSUE_NOMINAL = {"L": 0.3, "r": 0.05}


def commands(n, seed, dt=0.05, jitter=0.0):
    """Sample times (n,) s and exciting ``(v, ω)`` commands (n, 2): random steps held 0.5–2 s
    (they excite the lag) plus slow sines; ``jitter`` spreads the sample intervals by ±."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(np.r_[0.0, dt * (1 + jitter * rng.uniform(-1, 1, n - 1))])
    edges = np.cumsum(rng.uniform(0.5, 2.0, n))
    level = rng.uniform(-1, 1, (n, 2))[np.searchsorted(edges, t)]
    v = 0.25 + 0.12 * level[:, 0] + 0.05 * np.sin(0.7 * t + seed)
    omega = 0.9 * level[:, 1] + 0.4 * np.sin(1.1 * t + 2 * seed)
    return t, np.stack([v, omega], 1)


def simulate(t, u, truth, nominal, q0=(0.0, 0.0, 0.0), substeps=10, t_u=None, wheel_max=None):
    """Poses (n, 3) at the sample times ``t`` (n,) of the robot ``truth`` (``r_right``,
    ``r_left``, ``L``, ``tau`` s, and ``delay_s`` s or ``delay`` samples of the first
    interval) driven by ``u`` (m, 2) ``(v, ω)`` sent at the times ``t_u`` (m,) (default
    ``t``).

    Each command, turned into wheel rates with the ``nominal`` ``L`` and ``r`` (and clipped
    to ``±wheel_max`` rad/s, a saturating motor, if given), is applied from its time plus
    the delay until the next one's (zero before the first); the robot starts at rest at
    ``q0``. Every interval is split where the applied command switches, and each piece
    integrated by ``substeps`` RK4 steps per sample interval's length (at least one).
    """
    t = np.asarray(t, float)
    t_u = t if t_u is None else np.asarray(t_u, float)
    r_r, r_l, track, tau = (truth[k] for k in ("r_right", "r_left", "L", "tau"))
    delay = truth["delay_s"] if "delay_s" in truth else truth["delay"] * (t[1] - t[0])
    half = 0.5 * nominal["L"] * u[:, 1]
    wheel = np.stack([u[:, 0] + half, u[:, 0] - half], 1) / nominal["r"]
    if wheel_max is not None:
        wheel = np.clip(wheel, -wheel_max, wheel_max)
    starts = t_u + delay  # when each command reaches the wheels

    def f(s, w_cmd):
        x, y, phi, w_r, w_l = s
        v, omega = 0.5 * (r_r * w_r + r_l * w_l), (r_r * w_r - r_l * w_l) / track
        return np.array(
            [
                v * np.cos(phi),
                v * np.sin(phi),
                omega,
                (w_cmd[0] - w_r) / tau,
                (w_cmd[1] - w_l) / tau,
            ]
        )

    s = np.r_[np.asarray(q0, float), 0.0, 0.0]
    out = [s[:3].copy()]
    for k in range(len(t) - 1):
        inside = starts[(starts > t[k]) & (starts < t[k + 1])]
        edges = np.r_[t[k], inside, t[k + 1]]
        for a, b in zip(edges[:-1], edges[1:]):
            j = np.searchsorted(starts, a, side="right") - 1
            w_cmd = wheel[j] if j >= 0 else np.zeros(2)
            steps = max(1, int(np.ceil(substeps * (b - a) / (t[k + 1] - t[k]))))
            h = (b - a) / steps
            for _ in range(steps):
                k1 = f(s, w_cmd)
                k2 = f(s + 0.5 * h * k1, w_cmd)
                k3 = f(s + 0.5 * h * k2, w_cmd)
                k4 = f(s + h * k3, w_cmd)
                s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(s[:3].copy())
    return np.array(out)


def shifted(q, t, every, seed, size=(0.3, 0.05)):
    """``q`` (n, 3) as map-frame localisation logs it: every ``every`` s its frame is
    corrected by a random rigid shift (rotation about the origin up to ``size[1]`` rad,
    translation up to ``size[0]`` m), which holds until the next correction."""
    rng = np.random.default_rng(seed)
    out = np.array(q, float)
    for start in np.arange(every, t[-1], every):
        angle = rng.uniform(-size[1], size[1])
        move = rng.uniform(-size[0], size[0], 2)
        later = t >= start
        c, s_ = np.cos(angle), np.sin(angle)
        x, y = out[later, 0], out[later, 1]
        out[later, 0] = c * x - s_ * y + move[0]
        out[later, 1] = s_ * x + c * y + move[1]
        out[later, 2] += angle
    return out


def noisy(q, sigma, seed):
    """``q`` (n, 3) plus white Gaussian noise of σ ``sigma`` (3,) (m, m, rad)."""
    return q + np.asarray(sigma) * np.random.default_rng(seed).standard_normal(q.shape)


def map_frame_run(seconds, seed=0, dt=0.05, every=30.0, noise=(1e-3, 1e-3, 2e-3)):
    """``(t, q, u)`` of :data:`ISSUE_ROBOT` (its delay one sample of ``dt``, in seconds)
    driven for ``seconds`` by :func:`commands`, its poses logged as map-frame localisation
    does (:func:`shifted` every ``every`` s) with white noise ``noise``."""
    t, u = commands(int(round(seconds / dt)) + 1, seed, dt)
    truth = {**ISSUE_ROBOT, "delay_s": ISSUE_ROBOT["delay"] * dt}
    q = shifted(simulate(t, u, truth, ISSUE_NOMINAL), t, every, seed)
    return t, noisy(q, noise, 50 + seed), u
