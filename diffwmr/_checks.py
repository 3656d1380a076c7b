"""The generic checks that :mod:`diffwmr.validation` exports — ranges, vectors, shapes,
names, requirements — and what they share (:func:`is_concrete`, :func:`echo`). Import them
from :mod:`diffwmr.validation`, the one place of every input check.

Each raises ``ValueError`` naming the argument and what it allows (``TypeError`` for a value
of the wrong kind); a tracer passes (it is checked where it is concrete, before tracing).
"""

from __future__ import annotations

import math
import numbers

import jax
import numpy as np

ECHO_LIMIT = 200  # characters of a refused value an error message repeats


def is_concrete(tree):
    """Whether no leaf of ``tree`` is a tracer (its values can be checked now)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(tree))


def echo(value, limit=ECHO_LIMIT):
    """``repr(value)`` for an error message, cut to ``limit`` characters (a huge array or
    table in a config must not produce a huge message)."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 25]}… ({len(text)} characters)"


def _is_real(value):
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _floats(name, value, allowed):
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        array = None
    if array is None or isinstance(value, (bool, str, bytes)):
        raise TypeError(f"{name} must be {allowed}, got {echo(value)}")
    return array


def _interval(low, high, open_low, open_high):
    """``low … high`` in words: ``in [0, 1)``; ``> 2`` for a half-line, ``a finite number
    > 2`` when it excludes its infinite end."""
    if np.ndim(low) or np.ndim(high) or not (math.isinf(low) or math.isinf(high)):
        return f"in {'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
    finite = "a finite number" if (open_high if math.isinf(high) else open_low) else ""
    if math.isinf(low) and math.isinf(high):
        return "a finite number" if open_low and open_high else "a number"
    if math.isinf(high):
        return f"{finite} {'>' if open_low else '>='} {low:g}".lstrip()
    return f"{finite} {'<' if open_high else '<='} {high:g}".lstrip()


def check_range(
    name,
    value,
    low=-math.inf,
    high=math.inf,
    *,
    open_low=False,
    open_high=False,
    unit="",
    text=None,
):
    """Raise unless every entry of the concrete ``value`` (a number or an array; ``low`` and
    ``high`` may be arrays too) is a real number from ``low`` to ``high``, each end included
    unless ``open_low``/``open_high`` (so ``inf`` passes only an included infinite end; NaN
    never passes); ``text`` words the range when the bounds alone do not (e.g. ``"> 2 R"``).
    A tracer passes; ``value`` is returned."""
    if not is_concrete((value, low, high)):
        return value
    if text is None:
        text = _interval(low, high, open_low, open_high)
    text += f" ({unit})" if unit else ""
    x = _floats(name, value, text)
    above = x > low if open_low else x >= low
    below = x < high if open_high else x <= high
    if not np.all(above & below):
        raise ValueError(f"{name} must be {text}, got {echo(value)}")
    return value


def check_vector(name, value, size, positive=False, noun="weights", batched=True):
    """Raise unless the concrete ``value`` holds ``size`` finite numbers ≥ 0 (> 0 if
    ``positive``) along its last axis — exactly shape ``(size,)`` unless ``batched``. A tracer
    passes; ``value`` is returned."""
    if not is_concrete(value):
        return value
    allowed = f"{size} {noun} {'>' if positive else '>='} 0"
    x = _floats(name, value, allowed)
    shaped = x.shape[-1:] == (size,) and (batched or x.ndim == 1)
    if not shaped or not np.all(np.isfinite(x) & ((x > 0) if positive else (x >= 0))):
        raise ValueError(f"{name} must be {allowed}, got {echo(value)}")
    return value


def check_shape(name, value, shape, text=None):
    """Raise unless the shape of ``value`` (an array or a tracer: shapes are static) matches
    ``shape``: each entry an exact length, a ``range`` of lengths or ``None`` (any); a leading
    ``...`` lets batch dimensions come first. ``text`` words the shape for the error."""
    actual = np.shape(value)
    batched = bool(shape) and shape[0] is Ellipsis
    wanted = shape[1:] if batched else shape
    tail = actual[len(actual) - len(wanted) :] if len(actual) >= len(wanted) else None
    ok = tail is not None and (batched or len(actual) == len(wanted))
    ok = ok and all(
        w is None or (d in w if isinstance(w, range) else d == w) for d, w in zip(tail, wanted)
    )
    if not ok:
        shown = text or f"have shape {tuple(shape)}".replace("Ellipsis", "...")
        raise ValueError(f"{name} must {shown}, got shape {actual}")
    return value


def check_bounds(name, value):
    """Raise unless the concrete ``value`` is a ``[min, max]`` pair (a batch of them along the
    last axis) with ``min < max``. A tracer passes."""
    if not is_concrete(value):
        return value
    b = _floats(name, value, "[min, max]")
    if b.shape[-1:] != (2,) or not np.all(b[..., 0] < b[..., 1]):
        raise ValueError(f"{name} must be [min, max] with min < max, got {echo(b)}")
    return value


def check_known(what, name, known):
    """Raise unless ``name`` is one of ``known`` (field names, say): ``"<what> 'x' is not one
    of [...]"``."""
    if name not in known:
        raise ValueError(f"{what} {name!r} is not one of {list(known)}")
    return name


def check_subset(name, values, allowed):
    """Raise unless every one of ``values`` is among ``allowed``, naming the others."""
    unknown = sorted(set(values) - set(allowed), key=str)
    if unknown:
        raise ValueError(f"{name} must be among {tuple(allowed)}, got {echo(unknown)}")
    return values


def check_needs(what, needed, given):
    """Raise ``"<what> needs <needed>"`` unless ``given``: an option that only works with
    another (``pid=True`` needs ``dt``; noise needs a PRNG key)."""
    if not given:
        raise ValueError(f"{what} needs {needed}")


def check_at_most(name, value, limit, text):
    """Raise unless the number ``value`` is at most ``limit``, worded by ``text`` (e.g.
    ``"the 40 steps of the run"``)."""
    if value > limit:
        raise ValueError(f"{name} must be at most {text}, got {echo(value)}")
    return value


def check_solved(what, solved):
    """Raise ``"no <what>"`` unless ``solved``: a design problem on the inputs (an LMI, say)
    has no solution."""
    if not solved:
        raise ValueError(f"no {what}")


def check_close(name, value, expected, what):
    """Raise unless the concrete number ``value`` is ``expected`` (to rounding), ``what``
    saying what ``expected`` is. A tracer passes."""
    if is_concrete(value) and not math.isclose(float(value), expected):
        raise ValueError(f"{name}={float(value):g} differs from {what}")
    return value


def check_instance(name, value, types, text):
    """Raise TypeError unless ``value`` is one of ``types``, ``text`` naming them."""
    if not isinstance(value, types):
        raise TypeError(f"{name} must be {text}, got {echo(value)}")
    return value


def check_accumulator(accumulate):
    """``simulate(..., accumulate=...)``: ``None`` or an object with ``init``, ``update`` and
    ``result`` methods that hashes (it is static under ``jit``)."""
    if accumulate is None:
        return
    if not all(callable(getattr(accumulate, m, None)) for m in ("init", "update", "result")):
        raise TypeError(f"accumulate must have init, update and result methods, got {accumulate!r}")
    try:
        hash(accumulate)
    except TypeError:
        raise TypeError(
            f"accumulate must be hashable (it is static under jit), got {accumulate!r}"
        ) from None


def check_float_range(name, value, dtype=None):
    """Raise ValueError unless the finite number ``value`` stays finite and, if nonzero,
    normal in the floating precision ``dtype`` (default: JAX's, float32 unless x64 is on):
    ``1e300`` overflows to infinity in float32, ``1e-300`` rounds to 0 (an infinity given as
    such passes: it means no bound)."""
    info = np.finfo(jax.numpy.result_type(float) if dtype is None else dtype)
    try:
        x = abs(float(value))
    except OverflowError:  # an integer beyond any float
        x = None
    if x is None or (math.isfinite(x) and (x > float(info.max) or 0 < x < float(info.tiny))):
        raise ValueError(
            f"{name} must lie within the {info.dtype} range ({float(info.tiny):.3g} ≤ |x| ≤ "
            f"{float(info.max):.3g}, or 0), got {echo(value)}"
        )
    return value
