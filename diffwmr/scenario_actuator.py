"""The actuator's scenario fields (:mod:`diffwmr.scenario_fields` declares them): the
``[scenarios.actuator]`` table (:data:`ACTUATOR_SCHEMA`), the ``delay`` range in control
steps and the ``delay_time`` range in seconds — their checks, resolves, draws and readings.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr import schema as cfg
from diffwmr.actuators import DRIVE_KEYS, Actuator, Delay
from diffwmr.validation import (
    check_at_most,
    check_delay_within,
    check_instance,
    check_needs,
    check_option_int,
    check_range,
)

ACTUATOR_SCHEMA = {  # the [scenarios.actuator] table (u_max: the standard saturation)
    "u_max": cfg.vector(2, [0.6, 6.0], 0, True, infinite_ok=True, unit="m/s, rad/s; inf: no limit"),
    "rate_max": cfg.vector(2, low=0, strict=True, infinite_ok=True, unit="per s; inf: no limit"),
    "tau": cfg.vector(2, low=0, unit="s"),
    "wheel_speed_max": cfg.vector(
        2, low=0, strict=True, infinite_ok=True, unit="rad/s, right and left wheel; diff drive"
    ),
    "wheel_accel_max": cfg.vector(
        2, low=0, strict=True, infinite_ok=True, unit="rad/s², right and left wheel; diff drive"
    ),
    "steer_rate_max": cfg.number(low=0, strict=True, unit="rad/s; Ackermann", infinite_ok=True),
}

STANDARD_DELAY = (0, 6)


def float_dtype():
    """The float dtype of a draw (float64 with ``jax_enable_x64``)."""
    return jnp.result_type(float)


def as_floats(x):
    """``x`` as a float array (``None`` kept): a spread as the draw takes it."""
    return None if x is None else np.asarray(x, float)


# --- the delay in control steps ---------------------------------------------------------------


def delay_range(delay):
    if delay is None:
        return None
    lo, hi = delay
    return check_option_int("delay", lo, 0), check_option_int("delay", hi, lo)


def check_delay(delay, setup):
    # a longer delay never acts within the run, and its command buffer is sized by it
    if (delays := delay_range(delay)) is not None:
        check_at_most("delay", delays[1], setup.steps, f"the {setup.steps} steps of the run")


def draw_delay(delay, setup, key, scenario):
    """The set-up's actuator with the drawn delay (``actuator``, drawn next, keeps it)."""
    lo, hi = delay
    steps = jax.random.randint(key, (), lo, hi + 1)
    base = setup.options.get("actuator") or Actuator()
    return scenario._replace(actuator=base._replace(delay=Delay(steps, hi)))


# --- the delay in seconds ---------------------------------------------------------------------


def _delay_time(value, setup):
    """``(lo, hi)`` in seconds, checked, and the delay's ceiling in control steps."""
    lo, hi = (float(x) for x in value)
    check_range("delay_time", hi, lo, unit="s", text=f">= its low end {lo:g} s")
    check_needs("[scenarios] delay_time (a delay in seconds, a fraction of a control step)",
                'the set-up\'s integrator = "exact"', setup.options.get("integrator") == "exact")
    max_steps = math.ceil(hi / setup.dt - 1e-9)
    check_at_most("delay_time", hi, setup.steps * setup.dt, f"the {setup.steps * setup.dt:g} s "
                  "of the run")  # fmt: skip
    return (lo, hi), max_steps


def check_delay_time(value, setup):
    """``delay_time`` for ``setup``: ``lo <= hi``, within the run, the exact integrator."""
    if value is not None:
        _delay_time(value, setup)


def check_exclusive(spec):
    """A spec's ``delay_time`` replaces its ``delay`` range when that is the standard one (a
    config's default) or none (``[0, 0]``); with another it is refused."""
    delay, seconds = getattr(spec, "delay", None), getattr(spec, "delay_time", None)
    replaced = delay is None or tuple(delay) in (STANDARD_DELAY, (0, 0))
    other = f"other than the standard {list(STANDARD_DELAY)} or [0, 0] (it replaces it)"
    got = f"got delay = {list(delay or ())}"
    check_needs("[scenarios] delay_time", f"no [scenarios] delay range {other}, {got}",
                seconds is None or replaced)  # fmt: skip


def resolve_delay_time(value, setup):
    """``((lo, hi) seconds as float arrays, max_steps)``, or None."""
    if value is None:
        return None
    (lo, hi), max_steps = _delay_time(value, setup)
    return (np.asarray(lo), np.asarray(hi)), max_steps


def draw_delay_time(value, setup, key, scenario):
    """A delay uniform on ``[lo, hi]`` seconds, in the set-up's control steps (a float):
    replaces the delay of the actuator drawn so far."""
    (lo, hi), max_steps = value
    seconds = jax.random.uniform(key, (), float_dtype(), lo, hi)
    steps = seconds / setup.dt
    base = scenario.actuator or setup.options.get("actuator") or Actuator()
    return scenario._replace(actuator=base._replace(delay=Delay(steps, max_steps)))


# --- the actuator table -----------------------------------------------------------------------


def check_actuator(actuator, setup):
    if actuator is not None:
        check_instance("actuator", actuator, Actuator, "a diffwmr.Actuator")
    own = setup.options.get("actuator")
    plant = type(getattr(setup.model, "plant", setup.model)).__name__
    for where, given in (("actuator", actuator), ("the set-up's actuator", own)):
        if given is not None:
            check_delay_within(where, given.delay, setup.steps)
            for key, drive in DRIVE_KEYS.items():
                check_needs(f"[scenarios.actuator] {key}", f"{drive} set-up, got {plant}",
                            getattr(given, key) is None or plant in drive)  # fmt: skip


def _limits(actuator, convert):
    """``actuator``'s fields other than its delay, converted (``None`` kept)."""
    return {k: None if v is None else convert(v) for k, v in actuator._asdict().items()
            if k != "delay"}  # fmt: skip


def resolve_actuator(actuator, setup):
    if actuator is None:
        return None
    # its delay (an int or a Delay) shapes the program: kept as is
    return actuator._replace(**_limits(actuator, as_floats))


def draw_actuator(actuator, setup, key, scenario):
    """``actuator`` for the set-up's, with the delay that ``delay`` drew if it drew one."""
    own = actuator._replace(**_limits(actuator, lambda x: jnp.asarray(x, float_dtype())))
    if scenario.actuator is not None:
        own = own._replace(delay=scenario.actuator.delay)
    return scenario._replace(actuator=own)


def actuator_from_config(table, setup):
    """What the table does not say, the set-up's actuator keeps (an identified lag, its delay)."""
    if table is None:
        return None
    own = setup.options.get("actuator") or Actuator()
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items() if v is not None}
    return own._replace(**given)
