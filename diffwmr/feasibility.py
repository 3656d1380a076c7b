"""What a reference asks of the robot, before any tuning or study: the feedforward's
demand on each actuator limit with the nominal model.

Along the reference (sampled at the set-up's control instants ``k dt``), the feedforward
``v_ref, ω_ref`` (book 3.16–3.18) needs, of a differential drive of track width ``L`` and
wheel radii ``r_R, r_L`` (book eq. 2.2 inverted),

    ``ω_R = (v + ω L/2) / r_R``, ``ω_L = (v − ω L/2) / r_L``  (rad/s)

and their rates ``ω̇_R, ω̇_L`` (rad/s², central differences on the grid); of an Ackermann
drive of wheelbase ``d`` the steering ``α_ref = arctan(d ω_ref / v_ref)`` (book 3.21–3.23)
and its rate. Each is compared with its limit — the actuator's ``u_max`` (v, ω or α),
``wheel_speed_max``, ``wheel_accel_max``, ``steer_rate_max`` and the model's ``alpha_max``
where set — as the peak and the fraction of the run spent above it. A reference beyond a
limit cannot be tracked by any gains: :func:`check` refuses it with the numbers.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from diffwmr.models import Ackermann, DiffDrive, WheelMismatch


class Demand(NamedTuple):
    """One quantity the reference asks for: its ``name`` (``"wheel speed"``), the
    ``channel`` (``"right wheel"``), the ``peak`` of its magnitude and its ``unit``, the
    ``limit`` (``None``: none set) and the limit's config ``key``, and the ``fraction`` of
    the run's samples above the limit."""

    name: str
    channel: str
    peak: float
    unit: str
    limit: float | None
    key: str
    fraction: float

    @property
    def exceeded(self):
        return self.limit is not None and self.peak > self.limit

    def sentence(self):
        """``the reference needs 9.9 rad/s at the right wheel, above wheel_speed_max = 7
        for 56 % of the run``."""
        where = f"of {self.name}" if self.channel == "body" else f"at the {self.channel}"
        return (
            f"the reference needs {self.peak:.3g} {self.unit} {where}, above "
            f"{self.key} = {self.limit:g} for {100 * self.fraction:.0f} % of the run"
        )


def _pair(value):
    """A limit as ``(first, second)`` channel values (``None``: none)."""
    if value is None:
        return None, None
    a = np.broadcast_to(np.asarray(value, dtype=float), (2,))
    return tuple(None if not np.isfinite(x) else float(x) for x in a)


def _demand(name, channel, values, unit, limit, key):
    values = np.abs(np.asarray(values, dtype=float))
    fraction = 0.0 if limit is None else float(np.mean(values > limit))
    return Demand(name, channel, float(np.max(values)), unit, limit, key, fraction)


def demands(v, omega, dt, model, limits):
    """The :class:`Demand` s of the feedforward ``v`` (n,) (m/s) and ``omega`` (n,) (rad/s)
    sampled every ``dt`` (s) on the nominal ``model`` (a :class:`DiffDrive` or an
    :class:`Ackermann`), against ``limits`` (``{key: value}``: ``u_max``,
    ``wheel_speed_max``, ``wheel_accel_max``, ``steer_rate_max``, ``alpha_max``; absent or
    ``None``: no limit)."""
    v, omega = np.asarray(v, dtype=float), np.asarray(omega, dtype=float)
    u_first, u_second = _pair(limits.get("u_max"))
    out = [_demand("speed", "body", v, "m/s", u_first, "u_max[0]")]
    if isinstance(model, Ackermann):
        alpha = np.arctan2(model.d * omega * np.sign(np.where(v == 0, 1.0, v)), np.abs(v))
        alpha_max = limits.get("alpha_max")
        if u_second is not None:
            alpha_max = u_second if alpha_max is None else min(alpha_max, u_second)
        out.append(_demand("steering angle", "steering", alpha, "rad", alpha_max, "alpha_max"))
        rate = np.gradient(alpha, dt) if alpha.size > 1 else np.zeros(1)
        out.append(
            _demand(
                "steering rate", "steering", rate, "rad/s", limits.get("steer_rate_max"),
                "steer_rate_max",
            )
        )
        return out
    out.append(_demand("turn rate", "body", omega, "rad/s", u_second, "u_max[1]"))
    r_right, r_left = model.radii
    wheels = {
        "right wheel": (v + omega * model.L / 2) / r_right,
        "left wheel": (v - omega * model.L / 2) / r_left,
    }
    speed_max = _pair(limits.get("wheel_speed_max"))
    accel_max = _pair(limits.get("wheel_accel_max"))
    for k, (channel, rate) in enumerate(wheels.items()):
        out.append(
            _demand("wheel speed", channel, rate, "rad/s", speed_max[k], "wheel_speed_max")
        )
    for k, (channel, rate) in enumerate(wheels.items()):
        accel = np.gradient(rate, dt) if rate.size > 1 else np.zeros(1)
        out.append(
            _demand("wheel acceleration", channel, accel, "rad/s²", accel_max[k],
                    "wheel_accel_max")
        )
    return out


def nominal_model(setup):
    """The robot's nominal model: an identified plant's (the model its commands become
    wheel rates with), else the controller's (``controller_model``), else the plant."""
    if isinstance(setup.model, WheelMismatch):
        return setup.model.nominal
    return setup.options.get("controller_model", setup.model)


def limits_of(setup, actuator=None):
    """``{key: value}`` of the actuator limits (``actuator``, else the set-up's) and the
    steering limit, those set."""
    actuator = actuator if actuator is not None else setup.options.get("actuator")
    out = {}
    for key in ("u_max", "wheel_speed_max", "wheel_accel_max", "steer_rate_max"):
        value = getattr(actuator, key, None) if actuator is not None else None
        if value is not None:
            out[key] = np.asarray(value, dtype=float).tolist()
    model = nominal_model(setup)
    if isinstance(model, Ackermann) and model.alpha_max is not None:
        out["alpha_max"] = float(model.alpha_max)
    return out


def setup_demands(setup, actuator=None):
    """The :class:`Demand` s of ``setup``'s reference over its run (limits: ``actuator``'s,
    e.g. a scenario spec's, else the set-up's)."""
    from diffwmr.references import sampled

    model = nominal_model(setup)
    if not isinstance(model, (DiffDrive, Ackermann)):
        return []
    t = np.arange(setup.steps + 1) * setup.dt
    s = sampled(setup.reference, t)
    limits = limits_of(setup, actuator)
    return demands(np.asarray(s.v), np.asarray(s.omega), setup.dt, model, limits)


def check(setup, actuator=None, allow=False, where="the set-up"):
    """The sentences of every limit ``setup``'s reference exceeds (empty: feasible).

    Raises:
        ValueError: unless ``allow``, when a limit is exceeded: every sentence, and how to
            go on (``--allow-infeasible``).
    """
    found = [d.sentence() for d in setup_demands(setup, actuator) if d.exceeded]
    if found and not allow:
        raise ValueError(
            f"{where}: no gains can track this reference: " + "; ".join(found)
            + " (slow the reference down, or pass --allow-infeasible to go on)"
        )
    return found
