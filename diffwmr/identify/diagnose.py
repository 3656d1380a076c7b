"""Plain-words checks of a fit (:class:`~diffwmr.identify.fitting.Fit`) beyond its residual
tests: how much of the logged motion it explains, whether it moved a parameter far from the
nominal model, and whether the wheels saturated.

- Explained motion: the pose increments over :data:`HORIZON` s of every window, logged and
  replayed; ``1 − Σ‖Δpred − Δlog‖² / Σ‖Δlog‖²`` is the share the model explains. A gate on
  the motion, not on a noise level read off the same logs (which a jumping pose source
  inflates), so a model that explains little fails (:data:`MIN_EXPLAINED`).
- The nominal model turns the commands ``(v, ω)`` into wheel speeds: a fit that moves a
  radius or the track width more than :data:`NOMINAL_DRIFT` from it says so.
- Saturation: with ``wheel_speed_max`` the commands that ask a wheel for more are counted;
  without it, increment residuals that concentrate where the commands are largest, the robot
  moving less than the model there, are named as saturation.
"""

from __future__ import annotations

import numpy as np

HORIZON = 1.0
"""The increments' horizon (s)."""
MIN_EXPLAINED = 0.9
"""A fit that explains less of the logged motion fails."""
NOMINAL_DRIFT = 0.2
"""A fitted radius, track width or wheelbase this far (relative) from the nominal one."""
SATURATED_SHARE = 0.01
"""Commands above ``wheel_speed_max`` in more than this share of samples are reported."""
CONCENTRATION = 3.0
"""Residuals this many times larger where the commands are largest (top decile) than
elsewhere, with the robot moving less than the model there, read as saturation."""


def increments(fit, logs, data):
    """``(logged, replayed, effort)`` pose increments (k, 2) m over :data:`HORIZON` s inside
    every window, and the largest commanded effort over each (a wheel speed of the nominal
    model, rad/s, for a differential drive; ``|v|`` for a car)."""
    mask = np.asarray(data.mask, bool)
    q, t = np.asarray(data.q), np.asarray(data.t)
    t_cmd, u_cmd = np.asarray(data.t_cmd), np.asarray(data.u_cmd)
    h = max(1, int(round(HORIZON / fit.extra["sample_time"])))
    out = [[], [], []]
    for w in range(len(mask)):
        keep = np.flatnonzero(mask[w])
        k = min(h, len(keep) - 1)
        if k < 1:
            continue
        held = u_cmd[w][np.maximum(np.searchsorted(t_cmd[w], t[w][keep], side="right") - 1, 0)]
        effort = _effort(fit, held)
        logged, replayed = q[w][keep, :2], _replayed(fit, data, w)[keep, :2]
        out[0].append(logged[k:] - logged[:-k])
        out[1].append(replayed[k:] - replayed[:-k])
        windowed = np.lib.stride_tricks.sliding_window_view(effort, k + 1)
        out[2].append(windowed.max(axis=1))
    if not out[0]:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    return tuple(np.concatenate(x) for x in out)


def _replayed(fit, data, w):
    log = int(data.log[w])
    index = data.index[w]
    out = np.zeros((len(index), 3))
    out[index >= 0] = fit.predicted[log][index[index >= 0]]
    return out


def _effort(fit, held):
    if fit.model == "diff_drive":
        right, left = fit.nominal.wheel_rates(held[:, 0], held[:, 1])
        return np.maximum(np.abs(np.asarray(right)), np.abs(np.asarray(left)))
    return np.abs(held[:, 0])


def explained(logged, replayed):
    """The share of the logged increments ``logged`` (k, 2) the ``replayed`` ones explain
    (1: all; None: the robot did not move)."""
    total = float(np.sum(logged**2))
    if total == 0:
        return None
    return 1.0 - float(np.sum((replayed - logged) ** 2)) / total


def nominal_drift(fit):
    """Warnings for the fitted parameters more than :data:`NOMINAL_DRIFT` from the nominal."""
    nominal = fit.nominal
    if fit.model == "diff_drive":
        r_right, r_left = nominal.radii
        reference = {"r_right": r_right, "r_left": r_left, "L": nominal.L}
    else:
        reference = {"d": nominal.d, "speed_scale": 1.0, "steer_gain": 1.0}
    out = []
    for name, value in reference.items():
        if name in fit.free and abs(fit.params[name] / value - 1) > NOMINAL_DRIFT:
            out.append(
                f"the fit moves {name} {100 * (fit.params[name] / value - 1):+.0f} % from the "
                f"nominal {value:.4g} (to {fit.params[name]:.4g}): the nominal model is probably "
                "wrong (the commands are turned into wheel speeds with it); give the one the "
                "robot's controller uses, --nominal "
                + ("L=…,r=…" if fit.model == "diff_drive" else "d=…")
            )
    return out


def saturation(fit, logs, effort, logged, replayed, wheel_speed_max):
    """Warnings naming wheel saturation (module docstring)."""
    out = []
    if wheel_speed_max is not None and fit.model == "diff_drive":
        from .windows import held_commands

        asked = np.concatenate([_effort(fit, held_commands(g)) for g in logs])
        over = int(np.sum(asked > wheel_speed_max))
        if over > SATURATED_SHARE * len(asked):
            out.append(
                f"{over} of {len(asked)} commands ({100 * over / len(asked):.1f} %) ask a wheel "
                f"for more than --wheel-speed-max {wheel_speed_max:g} rad/s (up to "
                f"{asked.max():.3g} rad/s): the wheels saturate there, which the fit does not "
                "model; its estimates are biased: leave those stretches out of the logs"
            )
    if len(effort) < 20:
        return out
    error = np.hypot(*(replayed - logged).T)
    top = effort >= np.quantile(effort, 0.9)
    rest = effort <= np.quantile(effort, 0.5)
    if not (top.any() and rest.any()):
        return out
    ratio = np.sqrt(np.mean(error[top] ** 2)) / max(np.sqrt(np.mean(error[rest] ** 2)), 1e-12)
    shortfall = np.mean(np.hypot(*replayed[top].T) - np.hypot(*logged[top].T))
    moved = np.mean(np.hypot(*logged[top].T))
    if ratio > CONCENTRATION and shortfall > 0.02 * moved:
        out.append(
            f"the residuals concentrate where the commands are largest ({ratio:.3g} × the rest; "
            f"the robot moved {100 * shortfall / max(moved + shortfall, 1e-12):.0f} % less than "
            "the model there): the commands probably exceed what the wheels deliver (wheel "
            "saturation); give --wheel-speed-max W (rad/s) or leave those stretches out"
        )
    return out


def review(fit, logs, data, wheel_speed_max=None):
    """``fit`` with the checks of this module added to its warnings and failures, and
    ``explained_motion`` and ``wheel_speed_max`` to its ``extra``."""
    logged, replayed, effort = increments(fit, logs, data)
    share = explained(logged, replayed)
    failures = list(fit.failures)
    if share is not None and share < MIN_EXPLAINED:
        failures.append(
            f"the model explains {100 * share:.3g} % of the logged motion over {HORIZON:g} s "
            f"steps (at least {100 * MIN_EXPLAINED:g} % needed): it does not reproduce the "
            "logs (check the pose source, the units, the nominal model and the clock)"
        )
    warnings = saturation(fit, logs, effort, logged, replayed, wheel_speed_max)
    warnings += nominal_drift(fit) + list(fit.warnings)
    extra = {**fit.extra, "explained_motion": share, "wheel_speed_max": wheel_speed_max}
    return fit._replace(warnings=warnings, failures=failures, extra=extra)
