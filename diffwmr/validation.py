"""Every input check of the library, in one place: concrete values, configuration numbers,
gains, and the conversion of gains given as a mapping (e.g. a tuning ``result.json``). The
generic ones (a number in a range, a vector of weights, a shape, a name among known ones, an
option that needs another) are written in ``diffwmr._checks`` and exported here.

Checks run on concrete values only (:func:`is_concrete`): under ``jit``, ``grad`` or ``vmap``
a value is a tracer and is checked where it is concrete, before tracing. Each raises
``ValueError`` (a value out of range) or ``TypeError`` (a value of the wrong kind) naming the
argument and what it allows.
"""

from __future__ import annotations

import math
import numbers
import os
import shutil
from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr._checks import (  # noqa: F401 (the generic checks live there; they are these)
    ECHO_LIMIT,
    _is_real,
    check_accumulator,
    check_at_most,
    check_bounds,
    check_close,
    check_float_range,
    check_instance,
    check_known,
    check_needs,
    check_range,
    check_shape,
    check_solved,
    check_subset,
    check_vector,
    echo,
    is_concrete,
)

# --- static configuration numbers ----------------------------------------------------------


def check_option_positive(name, value, unit="", infinite_ok=False):
    """A static configuration number: real, > 0 and finite (or ``inf`` if ``infinite_ok``).

    Returns it as a float; raises TypeError (not a number) or ValueError naming ``name``.
    """
    allowed = "a number > 0 (inf: no limit)" if infinite_ok else "a finite number > 0"
    allowed += f" ({unit})" if unit else ""
    real = _is_real(value)
    if not real or not value > 0 or (math.isinf(value) and not infinite_ok):
        raise (ValueError if real else TypeError)(f"{name} must be {allowed}, got {echo(value)}")
    return float(value)


def check_option_nonnegative(name, value, unit=""):
    """A static configuration number: real, finite and ≥ 0; returned as a float."""
    real = _is_real(value)
    if not real or not (math.isfinite(value) and value >= 0):
        unit = f" ({unit})" if unit else ""
        raise (ValueError if real else TypeError)(
            f"{name} must be a finite number >= 0{unit}, got {echo(value)}"
        )
    return float(value)


def check_option_int(name, value, minimum=1, maximum=None, none_ok=False):
    """A static configuration integer in ``[minimum, maximum]`` (a bool or float is refused;
    ``None`` passes if ``none_ok``)."""
    if value is None and none_ok:
        return None
    allowed = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
    if maximum is not None:
        allowed = f"an integer in [{minimum}, {maximum}]"
    allowed = f"None or {allowed}" if none_ok else allowed
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be {allowed}, got {echo(value)}")
    if value < minimum or (maximum is not None and value > maximum):
        raise ValueError(f"{name} must be {allowed}, got {echo(value)}")
    return int(value)


def check_option_choice(name, value, choices):
    """A static configuration option that must be one of ``choices`` (e.g. ``drive``)."""
    if not any(isinstance(value, type(c)) and value == c for c in choices):
        shown = choices if isinstance(choices, list) else tuple(choices)
        raise ValueError(f"{name} must be one of {shown}, got {echo(value)}")
    return value


def check_option_flag(name, value):
    """A static configuration flag: True or False (a string such as ``"no"`` is refused)."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {echo(value)}")
    return bool(value)


def check_option_temperature(temperature):
    """The ``temperature`` of a switching law: None (hard switch) or a finite number > 0."""
    if temperature is None:
        return None
    real = _is_real(temperature)
    if not real or not 0 < temperature < math.inf:
        raise (ValueError if real else TypeError)(
            f"temperature must be None (hard switch) or a finite number > 0, got "
            f"{echo(temperature)}"
        )
    return float(temperature)


# --- concrete values of the rollout's arguments and the plant's parameters --------------------


def check_scalar_positive(name, value, unit=""):
    """Raise ValueError unless the concrete ``value`` (a number or a 0-d array; a tracer
    passes) is one real, finite number > 0."""
    if not is_concrete(value):
        return
    array = np.asarray(value)
    if array.shape != () or not np.isrealobj(array) or array.dtype.kind not in "iuf":
        ok = False
    else:
        ok = bool(np.isfinite(array) and array > 0)
    if not ok:
        unit = f" ({unit})" if unit else ""
        raise ValueError(f"{name} must be a positive, finite scalar{unit}, got {echo(value)}")


def check_integers(name, value, low, high, unit="", text=None):
    """Raise ValueError unless every entry of the concrete ``value`` is a whole number in
    ``[low, high]`` (a tracer passes); ``text`` words the range when the bounds do not."""
    if not is_concrete(value):
        return
    x = np.asarray(value, dtype=float)
    if not np.all((x >= low) & (x <= high) & (x == np.round(x))):
        unit = f" {unit}" if unit else ""
        allowed = text or f"an integer in [{low}, {high}]"
        raise ValueError(f"{name} must be {allowed}{unit}, got {echo(value)}")


# --- physical ranges of the plant's parameters ------------------------------------------------


class Range(NamedTuple):
    """A parameter's physical range: ``low < x ≤ high`` (``low ≤ x`` if ``closed_low``), in
    ``unit``; ``integer``: an integer in ``[low, high]``."""

    low: float
    high: float
    unit: str = ""
    closed_low: bool = False
    integer: bool = False

    def text(self):
        """The range in words, as errors say it."""
        unit = f" ({self.unit})" if self.unit else ""
        if self.integer:
            return f"an integer in [{self.low:g}, {self.high:g}]{unit}"
        return f"{'>=' if self.closed_low else '>'} {self.low:g} and <= {self.high:g}{unit}"


PARAMETER_RANGES = {
    "L": Range(0.0, 100.0, "m"),
    "r": Range(0.0, 10.0, "m"),
    "r_right": Range(0.0, 10.0, "m"),
    "r_left": Range(0.0, 10.0, "m"),
    "d": Range(0.0, 100.0, "m"),
    "alpha_max": Range(0.0, math.pi / 2, "rad"),
    "speed_scale": Range(0.0, 10.0),
    "steer_gain": Range(0.0, 10.0),
    "steer_offset": Range(-math.pi / 2, math.pi / 2, "rad"),
    "tau": Range(0.0, 10.0, "s", closed_low=True),
    "delay": Range(0, 1000, "steps", closed_low=True, integer=True),
}
"""The physical range of every parameter of the models (:mod:`diffwmr.models`) and of an
identified plant (:data:`diffwmr.identified.PARAMETERS`), by field name: lengths and radii
> 0 (a track width or wheelbase up to 100 m, a wheel up to 10 m), a steering limit up to
π/2 (where ``tan α`` ends), speed and steering gains > 0 and at most 10 (a car that moves or
steers backwards to its command is not a miscalibration), a steering offset within ±π/2, a
lag of 0–10 s, a delay of 0–1000 samples."""

POSE_BOUND = 1e6
"""``|x|, |y|`` (m) and ``|φ|`` (rad) of a start ``q0``: beyond, float rounding eats the
motion of a step (``1e30`` returned NaN)."""


def check_parameter(where, name, value):
    """Raise ValueError unless the concrete ``value`` (a number or an array) of the plant
    parameter ``name`` lies in its :data:`PARAMETER_RANGES` range; ``where`` names it in the
    error. A tracer or an unlisted name passes."""
    allowed = PARAMETER_RANGES.get(name)
    if allowed is None or value is None or not is_concrete(value):
        return
    array = np.asarray(value)
    if allowed.integer:
        ok = (
            np.issubdtype(array.dtype, np.integer)
            and bool(np.all(array >= allowed.low))
            and bool(np.all(array <= allowed.high))
        )
    else:
        x = array.astype(float)
        above = x >= allowed.low if allowed.closed_low else x > allowed.low
        ok = bool(np.all(above & (x <= allowed.high)))
    if not ok:
        raise ValueError(f"{where} must be {allowed.text()}, got {echo(value)}")


def check_model(name, model):
    """:func:`check_parameter` on every concrete, set field of a model NamedTuple (those of
    a nested model, e.g. a :class:`~diffwmr.models.WheelMismatch`'s ``plant``, too), each
    named ``name.field``."""
    for field in getattr(model, "_fields", ()):
        value = getattr(model, field)
        if hasattr(value, "_fields"):
            check_model(f"{name}.{field}", value)
        elif value is not None:
            check_parameter(f"{name}.{field}", field, value)


def check_commands(controller, model, controller_model=None):
    """Raise ValueError unless the plant ``model`` takes the commands of ``controller`` (a
    steering law needs an Ackermann plant) and ``controller_model`` is of the plant's kind."""
    if controller_model is not None and controller_model.command != model.command:
        raise ValueError(
            f"controller_model must be a model of the plant's kind (it takes "
            f"{model.command!r} commands), got a {type(controller_model).__name__}"
        )
    if controller.command == "ackermann" and model.command != "ackermann":
        raise ValueError(
            "this controller commands a steering angle (v, α): the plant must be an Ackermann model"
        )


def check_pose(name, q):
    """Raise unless the concrete pose(s) ``q`` are real, finite, of shape (3,) or (..., 3),
    and every entry is within ``±POSE_BOUND`` (m, m, rad); a tracer passes."""
    if not is_concrete(q):
        return
    value = np.asarray(q)
    check_real_finite(name, value)
    if value.ndim < 1 or value.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (..., 3), got {value.shape}")
    if not np.all(np.abs(value) <= POSE_BOUND):
        raise ValueError(f"{name} must lie within ±{POSE_BOUND:g} (m, m, rad), got {echo(q)}")


# --- arrays and gains ----------------------------------------------------------------------


def check_real_finite(name, tree, numbers_only=False):
    """Refuse complex, non-numeric, NaN or infinite leaves of a concrete ``tree`` (tracers
    pass), naming the leaf as ``name`` plus its path. ``numbers_only``: leaves that are not
    numbers or arrays (a reference's function, say) are not checked."""
    if not is_concrete(tree):
        return
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        if numbers_only and not isinstance(
            leaf, (numbers.Number, np.ndarray, np.generic, jax.Array)
        ):
            continue
        where = name + jax.tree_util.keystr(path)
        if isinstance(leaf, (str, bytes)):
            raise TypeError(f"{where} must be a number or an array, got {echo(leaf)}")
        array = np.asarray(leaf)
        if np.iscomplexobj(array):
            raise TypeError(f"{where} must be real, got a complex value {echo(leaf)}")
        if array.dtype == object or not (
            np.issubdtype(array.dtype, np.number) or array.dtype == bool
        ):
            raise TypeError(f"{where} must be numeric, got {echo(leaf)}")
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{where} must be finite, got {echo(leaf)}")


def _refused(value, ok):
    """Whether a concrete gain value fails ``ok`` anywhere (NaN fails); False for a tracer."""
    if not is_concrete(value):
        return False
    return bool(np.any(~ok(np.asarray(value, dtype=float))))


def check_positive(gains, *fields):
    """Raise ValueError unless every named gain field is > 0 (concrete values only)."""
    for field in fields:
        value = getattr(gains, field)
        if _refused(value, lambda x: x > 0):
            raise ValueError(f"gain {field} must be > 0, got {echo(value)}")


def check_nonnegative(gains, *fields):
    """Raise ValueError unless every named gain field is >= 0 (concrete values only)."""
    for field in fields:
        value = getattr(gains, field)
        if _refused(value, lambda x: x >= 0):
            raise ValueError(f"gain {field} must be >= 0, got {echo(value)}")


def gain_check(positive=(), nonnegative=(), extra=None):
    """A law's declarative gain check: ``check(gains)`` raising ValueError unless the fields
    ``positive`` are > 0 and ``nonnegative`` ≥ 0, then ``extra(gains)`` if given."""

    def check(gains):
        check_positive(gains, *positive)
        check_nonnegative(gains, *nonnegative)
        if extra is not None:
            extra(gains)

    return check


def check_gains_like(gains, default, prefix="gains"):
    """Raise TypeError/ValueError unless ``gains`` has the fields of the law's ``default``
    gains, each real, finite and of the same shape (a batch of gains is simulated by
    ``jax.vmap``)."""
    fields = getattr(default, "_fields", None)
    if fields is None:
        return
    missing = [f for f in fields if not hasattr(gains, f)]
    if missing:
        raise TypeError(
            f"{prefix} must be a {type(default).__name__} with fields {fields} (the law's "
            f"default_gains), got {type(gains).__name__} without {tuple(missing)}"
        )
    for field in fields:
        value, expected = getattr(gains, field), getattr(default, field)
        name = f"{prefix}.{field}"
        if hasattr(expected, "_fields"):
            check_gains_like(value, expected, name)
            continue
        if isinstance(value, (str, bytes, bool)) or value is None:
            raise TypeError(f"{name} must be a number or an array, got {echo(value)}")
        if is_concrete(value):
            check_real_finite(name, value)
        try:
            array = jnp.asarray(value)
        except Exception as err:  # noqa: BLE001 - whatever jnp cannot make an array of
            raise TypeError(f"{name} must be a number or an array, got {echo(value)}") from err
        if not jnp.issubdtype(array.dtype, jnp.number):
            raise TypeError(f"{name} must be numeric, got dtype {array.dtype}")
        if array.shape != jnp.shape(jnp.asarray(expected)):
            raise ValueError(
                f"{name} must have shape {jnp.shape(jnp.asarray(expected))}, got {array.shape} "
                "(simulate a batch of gains with jax.vmap)"
            )


def gains_from(value, default, where="gains"):
    """The law's gains from ``value``: its gains NamedTuple as it is, or a mapping of field
    names to numbers or (nested) lists — e.g. ``result.json``'s ``"gains"`` — over the
    ``default`` gains (fields not named keep their default). Every field is then checked by
    :func:`check_gains_like` (real, finite, the default's shape).

    Raises:
        TypeError: ``value`` is neither; ValueError: an unknown field, a wrong shape or a
            non-finite value.
    """
    if isinstance(value, type(default)):
        gains = value
    elif isinstance(value, Mapping):
        fields = default._fields
        unknown = sorted(set(value) - set(fields), key=str)
        if unknown:
            raise ValueError(
                f"{where}: unknown gains {echo(unknown)}; {type(default).__name__} has "
                f"{list(fields)}"
            )
        converted = {}
        for field, v in value.items():
            name = f"{where}.{field}"
            expected = getattr(default, field)
            if hasattr(expected, "_fields"):
                converted[field] = gains_from(v, expected, name)
                continue
            if isinstance(v, (bool, str, bytes)) or v is None:
                raise TypeError(f"{name} must be a number or a list of numbers, got {echo(v)}")
            try:
                array = np.asarray(v)
            except (TypeError, ValueError) as err:
                raise TypeError(f"{name} must be a number or a list of numbers") from err
            check_real_finite(name, array)
            dtype = np.asarray(expected).dtype
            converted[field] = array.astype(dtype if np.issubdtype(dtype, np.inexact) else float)
        gains = default._replace(**converted)
    else:
        raise TypeError(
            f"{where} must be a {type(default).__name__} or a mapping of its fields "
            f"{list(default._fields)}, got {type(value).__name__}"
        )
    check_gains_like(gains, default, where)
    return gains


def available_memory():
    """Bytes of memory this process can still take (Linux ``MemAvailable``; else the
    physical memory), or ``None`` when unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(what, needed):
    """Raise ValueError when ``what`` needs more than the memory available (bytes), saying
    both — before anything is allocated."""
    available = available_memory()
    if available is not None and needed > available:
        raise ValueError(
            f"{what} needs about {needed / 2**30:.3g} GiB of memory; this machine has "
            f"{available / 2**30:.3g} GiB available"
        )


def check_disk(what, needed, directory):
    """Raise ValueError when ``what`` needs more than the free space of ``directory``
    (bytes), saying both — before anything is written."""
    free = shutil.disk_usage(directory).free
    if needed > free:
        raise ValueError(
            f"{what} needs about {needed / 2**30:.3g} GiB of disk in {directory}; it has "
            f"{free / 2**30:.3g} GiB free"
        )


def check_delay_within(where, delay, steps):
    """Raise ValueError unless the actuator delay ``delay`` (control steps: an integer, or a
    :class:`~diffwmr.actuators.Delay` by its ``max_steps``) is at most the ``steps`` of the
    run: a longer one never acts within it, and its command buffer is sized by it."""
    longest = getattr(delay, "max_steps", delay)
    if isinstance(longest, numbers.Real) and not isinstance(longest, bool) and longest > steps:
        raise ValueError(
            f"{where}: an actuator delay of {longest} steps is longer than the {steps} "
            "steps of the run"
        )


def check_delay_steps(name, steps, max_steps):
    """Raise ValueError unless the concrete delay ``steps`` are in ``[0, max_steps]``: whole
    numbers, unless they are floats (a fractional delay, for ``integrator="exact"``)."""
    if jnp.issubdtype(jnp.result_type(steps), jnp.floating):
        check_range(name, steps, 0, max_steps, unit="steps")
    else:
        check_integers(name, steps, 0, max_steps, "steps")

