"""Identified plants: the robot a system identification fitted to logged runs (``model.json``).

A differential drive's identified plant is a :class:`~diffwmr.models.WheelMismatch`: the
robot turns a command ``(v, ω)`` into wheel rates with its ``nominal`` track width and
radius, and its real wheels (``r_right``, ``r_left``, track width ``L``) move it. An
Ackermann plant is an :class:`~diffwmr.Ackermann` with its wheelbase ``d``, ``speed_scale``,
``steer_gain`` and ``steer_offset``. Both take the actuator's first-order time constant
``tau`` (s, both channels) and transport delay ``delay`` (control steps).

``lag`` says what ``tau`` is. ``"continuous"`` (what ``diffwmr identify`` fits by default):
the physical time constant of ``τ u̇* + u* = u`` acting continuously inside each sample.
``"discrete"``: the constant of the simulator's own actuator (:mod:`diffwmr.actuators`), the
zero-order-hold filter updated once per step and held over it. The simulator's filter with
the same ``τ`` matches the continuous one at the sample instants but applies, over each
step, the value the continuous lag only reaches at its end, so it leads it by about
``Ts/2``. :func:`apply` hands the simulator :func:`simulator_tau` instead,
``τ_d = dt / ln(1 + dt/τ)`` (pole ``τ/(τ + dt)``: the held output lags the command by ``τ``
plus the hold's ``dt/2``, as the continuous lag does), which of the mappings ``τ``,
``τ + dt/2`` and this one drives the simulator's pose closest to the continuous robot's
(tests/test_identify.py).

``model.json``::

    {"model": "diff_drive" | "ackermann",
     "params": {name: value},     # every parameter of PARAMETERS[model] (fixed ones nominal)
     "std": {name: σ},            # σ of the fitted ones (delay: null, an integer): Laplace,
                                  # or the sandwich σ where the residual tests failed
     "nominal": {name: value},    # the model the robot's commands were computed with
     "lag": "continuous" | "discrete",  # what tau is (absent: "discrete", older files)
     "delay_s": s,                # the delay in seconds (absent: params.delay samples of the
                                  # logs' sample time); params.delay may be fractional
     "wheel_speed_max": rad/s | [right, left] | null,   # the wheels' saturation (absent: none)
     "noise_std": {"position": m, "heading": rad},       # the pose measurement noise
     "free": [names], "rms_position": m, "rms_heading": rad, "logs": [{...}, ...], ...}
"""

from __future__ import annotations

import json
import math
from typing import Any, NamedTuple

import numpy as np

from diffwmr.actuators import Actuator
from diffwmr.models import MODELS, WheelMismatch
from diffwmr.validation import check_parameter, check_range

PARAMETERS = {
    "diff_drive": ("r_right", "r_left", "L", "tau", "delay"),
    "ackermann": ("d", "speed_scale", "steer_gain", "steer_offset", "tau", "delay"),
}
"""The identifiable parameters of each model (units: m, m, m, s, steps; m, 1, 1, rad, s, steps;
physical ranges: :data:`diffwmr.validation.PARAMETER_RANGES`)."""
LAGS = ("continuous", "discrete")
"""What an identified ``tau`` is (module docstring)."""


class Identified(NamedTuple):
    """An identified plant.

    Attributes:
        name: ``"diff_drive"`` or ``"ackermann"``.
        model: the plant (a :class:`WheelMismatch` or an :class:`Ackermann`).
        actuator: its :class:`~diffwmr.Actuator` (``tau``, ``delay``).
        nominal: the nominal model the controller believes in.
        params: name → value of every parameter; std: name → σ of the fitted ones.
        sample_time: the logs' sample time (s), the unit of ``params["delay"]`` (``None``:
            unknown, the delay is taken in the set-up's steps).
        lag: ``"continuous"`` or ``"discrete"``, what ``tau`` is (module docstring).
        delay_s: the delay in seconds (``None``: ``params["delay"]`` samples).
        wheel_speed_max: the wheels' saturation (rad/s, a number or (right, left); ``None``).
        noise_std: ``{"position": m, "heading": rad}`` of the pose measurements, or ``None``.
    """

    name: str
    model: Any
    actuator: Any
    nominal: Any
    params: dict
    std: dict
    sample_time: float | None = None
    lag: str = "discrete"
    delay_s: float | None = None
    wheel_speed_max: Any = None
    noise_std: dict | None = None


def defaults(name, nominal):
    """Every parameter of model ``name`` at its nominal value (no lag, no delay)."""
    if name == "diff_drive":
        r_right, r_left = nominal.radii
        return {"r_right": r_right, "r_left": r_left, "L": nominal.L, "tau": 0.0, "delay": 0}
    return {
        "d": nominal.d,
        "speed_scale": 1.0 if nominal.speed_scale is None else nominal.speed_scale,
        "steer_gain": 1.0 if nominal.steer_gain is None else nominal.steer_gain,
        "steer_offset": 0.0 if nominal.steer_offset is None else nominal.steer_offset,
        "tau": 0.0,
        "delay": 0,
    }


def plant(name, params, nominal):
    """``(model, actuator)`` of the parameters ``params`` (name → value; missing: nominal).

    Values may be traced (the identification differentiates through this); ``delay`` may be
    an integer or a :class:`~diffwmr.actuators.Delay`.
    """
    p = {**defaults(name, nominal), **params}
    if name == "diff_drive":
        model = WheelMismatch(
            nominal, nominal._replace(L=p["L"], r_right=p["r_right"], r_left=p["r_left"])
        )
    else:
        model = nominal._replace(
            d=p["d"],
            speed_scale=p["speed_scale"],
            steer_gain=p["steer_gain"],
            steer_offset=p["steer_offset"],
        )
    return model, Actuator(tau=p["tau"], delay=p["delay"])


def nominal_model(name, values):
    """The nominal :class:`DiffDrive` or :class:`Ackermann` of ``{field: value}``."""
    if name not in MODELS:
        raise ValueError(f"model must be one of {sorted(MODELS)}, got {name!r}")
    cls = MODELS[name]
    unknown = sorted(set(values) - set(cls._fields))
    if unknown:
        raise ValueError(f"nominal {name} has no fields {unknown}; it has {list(cls._fields)}")
    for key, value in values.items():
        if value is not None and not _finite(value):
            raise ValueError(f"nominal[{key!r}] must be a finite number, got {value!r}")
        check_parameter(f"nominal[{key!r}]", key, value)
    return cls(**values)


def _finite(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _nominal_dict(nominal):
    return {f: getattr(nominal, f) for f in nominal._fields if getattr(nominal, f) is not None}


def save_model(path, name, params, std, nominal, free, rms_position, rms_heading, logs, **extra):
    """Write ``model.json`` (the schema above); ``extra`` adds further top-level entries."""
    data = {
        "model": name,
        "params": {k: _number(v) for k, v in params.items()},
        "std": {k: None if v is None else float(v) for k, v in std.items()},
        "nominal": {k: float(v) for k, v in _nominal_dict(nominal).items()},
        "free": list(free),
        "rms_position": float(rms_position),
        "rms_heading": float(rms_heading),
        "logs": list(logs),
        **extra,
    }
    from diffwmr.files import write_atomic

    write_atomic(path, json.dumps(data, indent=2) + "\n")


def _number(v):
    return int(v) if isinstance(v, (int, np.integer)) else float(v)


def load_model(path):
    """The :class:`Identified` plant of a ``model.json``; ValueError naming a bad entry."""
    from diffwmr.files import read_json

    return from_dict(read_json(path, "identified model"), path)


def from_dict(data, path="model"):
    """The :class:`Identified` plant of a ``model.json``'s contents (``path`` names it in
    errors); ValueError naming a bad entry."""
    if not isinstance(data, dict):
        raise ValueError(f"{path}: an identified model must be a JSON object")
    name = data.get("model")
    if name not in PARAMETERS:
        raise ValueError(f"{path}: model must be one of {sorted(PARAMETERS)}, got {name!r}")
    for key in ("params", "std", "nominal"):
        if not isinstance(data.get(key), dict):
            raise ValueError(f"{path}: {key!r} must be an object of name: value")
    try:
        nominal = nominal_model(name, data["nominal"])
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    params = data["params"]
    unknown = sorted(set(params) - set(PARAMETERS[name]))
    if unknown:
        raise ValueError(f"{path}: unknown params {unknown}; {name} has {list(PARAMETERS[name])}")
    for key, value in params.items():
        if not _finite(value):
            raise ValueError(f"{path}: params[{key!r}] must be a finite number, got {value!r}")
        if key == "delay" and isinstance(value, float):
            if not 0 <= value <= 1000:  # fractional samples (newer files)
                raise ValueError(f"{path}: params['delay'] must be in [0, 1000] samples")
            continue
        try:
            check_parameter(f"params[{key!r}]", key, value)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
    lag = data.get("lag", "discrete")
    if lag not in LAGS:
        raise ValueError(f"{path}: lag must be one of {list(LAGS)}, got {lag!r}")
    std = {k: v for k, v in data["std"].items() if v is not None}
    for key, value in std.items():
        if key not in params or not _finite(value) or value < 0:
            raise ValueError(f"{path}: std[{key!r}] must be a finite σ ≥ 0 of a parameter")
    params = {**defaults(name, nominal), **params}
    model, actuator = plant(name, params, nominal)
    extra = _extras(data, path)
    return Identified(
        name, model, actuator, nominal, params, std, _sample_time(data, path), lag, *extra
    )


def _extras(data, path):
    """``(delay_s, wheel_speed_max, noise_std)`` of a ``model.json`` (each ``None`` when
    absent), checked."""
    delay_s = data.get("delay_s")
    if delay_s is not None and not (_finite(delay_s) and 0 <= delay_s <= 10):
        raise ValueError(f"{path}: delay_s must be a delay in [0, 10] s, got {delay_s!r}")
    limit = data.get("wheel_speed_max")
    values = limit if isinstance(limit, list) else [limit]
    if limit is not None and not (
        len(values) in (1, 2) and all(_finite(v) and v > 0 for v in values)
    ):
        raise ValueError(
            f"{path}: wheel_speed_max must be a speed > 0 (rad/s) or [right, left], got {limit!r}"
        )
    noise = data.get("noise_std")
    if noise is not None:
        ok = isinstance(noise, dict) and set(noise) >= {"position", "heading"}
        if not ok or not all(_finite(noise[k]) and noise[k] >= 0 for k in ("position", "heading")):
            raise ValueError(
                f'{path}: noise_std must be {{"position": m, "heading": rad}} (each ≥ 0), '
                f"got {noise!r}"
            )
        noise = {k: float(noise[k]) for k in ("position", "heading")}
    return (None if delay_s is None else float(delay_s)), limit, noise


def _sample_time(data, path):
    """The logs' mean sample time (s) from ``model.json``'s ``logs`` entries (``None``
    without them)."""
    logs = data.get("logs")
    if not isinstance(logs, list) or not logs:
        return None
    try:
        spans = [(float(e["duration"]), int(e["samples"]) - 1) for e in logs]
    except (TypeError, KeyError, ValueError):
        raise ValueError(f"{path}: 'logs' entries need a duration (s) and samples") from None
    duration, steps = sum(d for d, _ in spans), sum(k for _, k in spans)
    if not (steps > 0 and _finite(duration) and duration > 0):
        raise ValueError(f"{path}: 'logs' must span a positive duration over ≥ 2 samples")
    return duration / steps


def delay_seconds(identified):
    """The identified transport delay in seconds (``delay_s``, else the logged delay's
    samples times the logs' sample time); ``None`` when the sample time is unknown."""
    if identified.delay_s is not None:
        return identified.delay_s
    if identified.sample_time is None:
        return None if identified.params["delay"] else 0.0
    return float(identified.params["delay"]) * identified.sample_time


def delay_steps(identified, dt, fractional=False):
    """The identified transport delay in control steps of ``dt`` (s): a float under the
    exact integrator (``fractional``), else rounded to the nearest step (without a known
    sample time: the logged samples taken as steps)."""
    seconds = delay_seconds(identified)
    steps = identified.params["delay"] if seconds is None else seconds / dt
    return float(steps) if fractional else int(round(steps))


MISMATCH_FLOOR = 0.005
"""The least relative half-width of a fitted parameter's mismatch (0.5 %): a fit's σ only
covers the noise of its logs, not wear, load or temperature."""


def conditions(identified, dt, k=3.0, floor=MISMATCH_FLOOR, integrator="euler"):
    """The ``[scenarios]`` entries an identified robot is tuned and studied under — the one
    home of them, which ``diffwmr tune --model`` and ``diffwmr montecarlo --model`` share:
    ``mismatch`` of ``±max(k σ / value, floor)`` of each fitted field, the identified delay
    fixed (``delay_time`` in s under the exact integrator, with ``delay = [0, 0]``; else
    ``delay`` in steps of ``dt``), and the identified pose noise as ``measurement_std``."""
    mismatch = {name: max(h, floor) for name, h in mismatch_from_std(identified, k).items()}
    out = {"mismatch": mismatch}
    seconds = delay_seconds(identified)
    if integrator == "exact" and seconds is not None:
        out["delay_time"] = [seconds, seconds]
        out["delay"] = [0, 0]  # no delay in steps besides it
    else:
        d = delay_steps(identified, dt)
        out["delay"] = [d, d]
    if identified.noise_std is not None:
        p, h = identified.noise_std["position"], identified.noise_std["heading"]
        out["measurement_std"] = [p, p, h]
    return out


def simulator_tau(identified, dt):
    """The time constant (s) of the simulator's discrete filter, stepping ``dt`` s, for the
    identified lag: ``dt / ln(1 + dt/τ)`` of a continuous ``τ`` (module docstring), ``τ``
    itself of a discrete one."""
    tau = identified.actuator.tau
    if identified.lag == "discrete" or not tau > 0:
        return tau
    return dt / math.log1p(dt / tau)


def apply(setup, identified):
    """``setup`` with the identified plant as its nominal plant.

    The controller's model (``controller_model``) is the robot's nominal one; the set-up's actuator
    keeps its saturation and rate limit and takes the identified lag, ``delay`` and
    ``wheel_speed_max``. Under the exact integrator (``setup.options["integrator"]``) the
    lag is the physical ``τ`` and the delay fractional steps; under ``euler``/``rk4``
    ``tau`` is converted to the set-up's step (:func:`simulator_tau`) and the delay rounded
    to its steps (:func:`delay_steps`).
    """
    base = setup.options.get("controller_model", setup.model)
    if not isinstance(base, MODELS[identified.name]):
        raise ValueError(
            f"the set-up's model is a {type(base).__name__}; the identified model is a "
            f"{identified.name}"
        )
    actuator = setup.options.get("actuator") or Actuator()
    exact = setup.options.get("integrator") == "exact"
    tau = identified.actuator.tau if exact else simulator_tau(identified, setup.dt)
    delay = delay_steps(identified, setup.dt, fractional=exact)  # the logs' → the set-up's
    if exact and float(delay).is_integer():
        delay = int(delay)
    actuator = actuator._replace(tau=tau, delay=delay)
    if identified.wheel_speed_max is not None and "wheel_speed_max" in Actuator._fields:
        actuator = actuator._replace(wheel_speed_max=identified.wheel_speed_max)
    # the controller believes in the robot's nominal model (the one its commands become
    # wheel rates with, and its wheel limits act through)
    options = {**setup.options, "controller_model": identified.nominal, "actuator": actuator}
    return setup._replace(model=identified.model, options=options)


def mismatch_from_std(identified, k):
    """A :class:`~diffwmr.scenarios.ScenarioSpec` ``mismatch`` ``{field: h}`` of ``±k σ``
    about the identified plant, ``h = k σ / value`` (a uniform spread: its σ is ``k σ/√3``).

    Covers the model's fitted fields (``r_right``, ``r_left``, ``L``; ``d``, ``speed_scale``,
    ``steer_gain``); ``steer_offset``, ``tau`` and ``delay`` are not relative model fields.
    ``σ`` is model.json's ``std``: the sandwich σ where the fit's residual tests failed (its
    ``std_laplace`` is not used).
    """
    check_range("k", k, 0.0, open_high=True, unit="standard deviations")
    fields = {
        "diff_drive": ("r_right", "r_left", "L"),
        "ackermann": ("d", "speed_scale", "steer_gain"),
    }
    out = {}
    for name in fields[identified.name]:
        if name in identified.std:
            h = k * identified.std[name] / abs(identified.params[name])
            if not h < 1:
                raise ValueError(
                    f"mismatch of {name}: k σ = {k * identified.std[name]:.3g} "
                    f"is not below its value {identified.params[name]:.3g}"
                )
            out[name] = h
    return out
