"""The controller protocol (DESIGN.md contract), the registry, and shared error models."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp

from diffwmr._math import wrap_angle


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


def check_positive(gains, *fields):
    """Raise ValueError unless every named gain field is > 0 (concrete values only)."""
    for field in fields:
        value = getattr(gains, field)
        try:
            bad = bool(jnp.any(jnp.asarray(value) <= 0))
        except Exception:  # a tracer: checked where it is concrete
            continue
        if bad:
            raise ValueError(f"gain {field} must be > 0, got {value!r}")


def check_nonnegative(gains, *fields):
    """Raise ValueError unless every named gain field is >= 0 (concrete values only)."""
    for field in fields:
        value = getattr(gains, field)
        try:
            bad = bool(jnp.any(jnp.asarray(value) < 0))
        except Exception:  # a tracer: checked where it is concrete
            continue
        if bad:
            raise ValueError(f"gain {field} must be >= 0, got {value!r}")


def robot_frame_error(q, q_ref):
    """Tracking error in the robot frame (book 3.3):
    ``e = [[cos φ, sin φ, 0], [−sin φ, cos φ, 0], [0, 0, 1]] (q_ref − q)`` with ``e_φ`` wrapped.

    Args:
        q: (3,) robot pose; q_ref: (3,) reference pose.
    Returns:
        (3,) ``(e_x, e_y, e_φ)``.
    """
    dx, dy = q_ref[0] - q[0], q_ref[1] - q[1]
    c, s = jnp.cos(q[2]), jnp.sin(q[2])
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(q_ref[2] - q[2])])
