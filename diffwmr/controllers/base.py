"""The controller protocol (DESIGN.md contract), the registry, and shared error models."""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from diffwmr._math import sincos, wrap_angle


class Controller(NamedTuple):
    """A control law as pure functions (DESIGN.md contract).

    Attributes:
        init: ``(gains, q0, reference) -> state``.
        step: ``(gains, state, q_measured, reference, t) -> (command, state)``; ``command``
            is (2,).
        default_gains: the book's values, a NamedTuple pytree.
        command: ``"unicycle"`` for ``(v, ω)`` or ``"ackermann"`` for ``(v, α)``.
        dt: the sampling time a discrete law was built for (s), or ``None`` when the law has
            no memory of time; :func:`diffwmr.simulate` refuses a different ``dt``.
        check: ``gains -> None`` raising ValueError for gains outside the law's valid range,
            or ``None``.
    """

    init: Callable
    step: Callable
    default_gains: Any
    command: str = "unicycle"
    dt: float | None = None
    check: Callable | None = None


class NoState(NamedTuple):
    """The state of a memoryless law."""


def stateless_init(gains, q0, reference):
    """``init`` of a memoryless law."""
    del gains, q0, reference
    return NoState()


REGISTRY: dict[str, Callable[..., Controller]] = {}


def register(name):
    """Register a controller factory under ``name``.

    The factory is memoised on its (hashable) configuration so that building the same law
    twice gives the same functions, and jitted rollouts do not recompile.
    """

    def wrap(factory):
        cached = functools.lru_cache(maxsize=None)(factory)

        @functools.wraps(factory)
        def build(*args, **kwargs):
            try:
                return cached(*args, **kwargs)
            except TypeError as err:  # unhashable configuration: build afresh
                if "unhashable" not in str(err):
                    raise
                return factory(*args, **kwargs)

        REGISTRY[name] = build
        return build

    return wrap


def make(name, **config):
    """Build the registered controller ``name`` with its factory's keyword ``config``."""
    if name not in REGISTRY:
        raise ValueError(f"controller must be one of {sorted(REGISTRY)}, got {name!r}")
    return REGISTRY[name](**config)


def _refused(value, ok):
    """Whether a concrete gain value fails ``ok`` anywhere (NaN fails); False for a tracer."""
    try:
        return bool(jnp.any(~ok(jnp.asarray(value))))
    except Exception:  # a tracer: checked where it is concrete
        return False


def check_positive(gains, *fields):
    """Raise ValueError unless every named gain field is > 0 (concrete values only)."""
    for field in fields:
        value = getattr(gains, field)
        if _refused(value, lambda x: x > 0):
            raise ValueError(f"gain {field} must be > 0, got {value!r}")


def check_nonnegative(gains, *fields):
    """Raise ValueError unless every named gain field is >= 0 (concrete values only)."""
    for field in fields:
        value = getattr(gains, field)
        if _refused(value, lambda x: x >= 0):
            raise ValueError(f"gain {field} must be >= 0, got {value!r}")


def check_gains_like(gains, default, prefix="gains"):
    """Raise TypeError/ValueError unless ``gains`` has the fields of the law's ``default``
    gains, each numeric and of the same shape (a batch of gains is simulated by ``jax.vmap``).
    """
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
            raise TypeError(f"{name} must be a number or an array, got {value!r}")
        try:
            array = jnp.asarray(value)
        except Exception as err:  # anything jnp cannot make an array of
            raise TypeError(f"{name} must be a number or an array, got {value!r}") from err
        if not jnp.issubdtype(array.dtype, jnp.number):
            raise TypeError(f"{name} must be numeric, got dtype {array.dtype}")
        if array.shape != jnp.shape(jnp.asarray(expected)):
            raise ValueError(
                f"{name} must have shape {jnp.shape(jnp.asarray(expected))}, got {array.shape} "
                "(simulate a batch of gains with jax.vmap)"
            )


def check_option_positive(name, value, unit="", infinite_ok=False):
    """A static configuration number: real, > 0 and finite (or ``inf`` if ``infinite_ok``).

    Returns it as a float; raises TypeError (not a number) or ValueError naming ``name``.
    """
    allowed = "a number > 0" + (" (inf: no limit)" if infinite_ok else ", finite")
    allowed += f" ({unit})" if unit else ""
    real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not real or not value > 0 or (math.isinf(value) and not infinite_ok):
        raise (ValueError if real else TypeError)(f"{name} must be {allowed}, got {value!r}")
    return float(value)


def check_option_nonnegative(name, value):
    """A static configuration number: real, finite and ≥ 0; returned as a float."""
    real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not real or not (math.isfinite(value) and value >= 0):
        raise (ValueError if real else TypeError)(
            f"{name} must be a finite number >= 0, got {value!r}"
        )
    return float(value)


def check_option_int(name, value, minimum=1):
    """A static configuration integer ``>= minimum`` (a bool or float is refused)."""
    allowed = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be {allowed}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
    return int(value)


def check_option_choice(name, value, choices):
    """A static configuration option that must be one of ``choices`` (e.g. ``drive``)."""
    if not any(isinstance(value, type(c)) and value == c for c in choices):
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


def check_option_flag(name, value):
    """A static configuration flag: True or False (a string such as ``"no"`` is refused)."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_option_temperature(temperature):
    """The ``temperature`` of a switching law: None (hard switch) or a finite number > 0."""
    if temperature is None:
        return None
    real = isinstance(temperature, numbers.Real) and not isinstance(temperature, bool)
    if not real or not 0 < temperature < math.inf:
        raise (ValueError if real else TypeError)(
            f"temperature must be None (hard switch) or a finite number > 0, got {temperature!r}"
        )
    return float(temperature)


def robot_frame_error(q, q_ref):
    """Tracking error in the robot frame (book 3.3):
    ``e = [[cos φ, sin φ, 0], [−sin φ, cos φ, 0], [0, 0, 1]] (q_ref − q)`` with ``e_φ`` wrapped.

    Args:
        q: (3,) robot pose; q_ref: (3,) reference pose.
    Returns:
        (3,) ``(e_x, e_y, e_φ)``.
    """
    dx, dy = q_ref[0] - q[0], q_ref[1] - q[1]
    s, c = sincos(q[2])
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(q_ref[2] - q[2])])


def heading_error_cos(q, q_ref):
    """``cos e_φ = cos φ_ref cos φ + sin φ_ref sin φ``: the cosine of the heading error of
    :func:`robot_frame_error` by the difference identity (exact: the wrap of ``e_φ`` leaves its
    cosine unchanged). Under ``jit`` the ``sincos φ`` is the one of the frame rotation, so a
    law evaluates one ``sincos`` per scenario instead of two.
    """
    s, c = sincos(q[2])
    s_ref, c_ref = sincos(q_ref[2])
    return c_ref * c + s_ref * s
