"""Bounded parameters as points of a search space: which fields of a NamedTuple are free,
their bounds and their scale — the gains a tuner searches (:mod:`diffwmr_tuning`), the
plant parameters an identification fits (:mod:`diffwmr.identify`).

Two coordinate systems describe the same free gains:

- ``theta`` (unconstrained, for gradient descent): a bounded field is
  ``g = lo + (hi − lo) σ(θ)`` (on a log scale ``log g = log lo + (log hi − log lo) σ(θ)``), a
  field bounded below only is ``g = lo + softplus(θ)`` (log scale: ``g = lo + exp(θ)``), an
  unbounded field is ``g = θ``. Every ``θ ∈ ℝⁿ`` gives admissible gains.
- ``box`` (for the swarm): ``b = g`` (linear) or ``b = log g`` (log scale) inside the box
  ``[box_lower, box_upper]``; needs finite bounds.

Both are flat (n,) vectors: field after field, each flattened.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr.files import plain

SCALES = ("linear", "log")
_EDGE = 1e-6  # σ(θ) is kept in [ε, 1−ε] when a gain on a bound is mapped back to θ


class Free(NamedTuple):
    """A free gain: bounds ``lo ≤ g ≤ hi`` (``None`` = unbounded) and its ``scale``.

    ``"log"`` suits positive gains that may span decades (search and steps in ``log g``).
    """

    lo: float | None = None
    hi: float | None = None
    scale: str = "linear"


class Field(NamedTuple):
    name: str
    shape: tuple
    lo: float
    hi: float
    scale: str


class Parametrization(NamedTuple):
    """The free fields of a gains NamedTuple and the maps between gains, ``theta`` and ``box``.

    Attributes:
        template: the gains whose free fields are replaced; the other fields stay fixed.
        fields: one :class:`Field` per free gain, in search-vector order.
        build: optional ``design -> gains`` map when the search is over design parameters
            (e.g. pole locations) rather than the gains themselves; see :func:`poles`.
    """

    template: Any
    fields: tuple
    build: Any = None

    @property
    def names(self):
        """Names of the free fields."""
        return tuple(f.name for f in self.fields)

    @property
    def size(self):
        """Length of the search vector."""
        return sum(math.prod(f.shape) for f in self.fields)

    def _split(self, vector):
        out, i = [], 0
        for f in self.fields:
            n = math.prod(f.shape)
            out.append(jnp.reshape(vector[i : i + n], f.shape))
            i += n
        return out

    def _assemble(self, values):
        return self.gains_of(self.template._replace(**dict(zip(self.names, values))))

    def gains_of(self, design):
        """The gains of a design (the template type): ``build(design)``, or ``design``."""
        return design if self.build is None else self.build(design)

    def design(self, theta):
        """The template with its free fields set from ``theta`` (n,) (before ``build``)."""
        values = [_from_theta(f, x) for f, x in zip(self.fields, self._split(jnp.asarray(theta)))]
        return self.template._replace(**dict(zip(self.names, values)))

    def gains(self, theta):
        """Gains of the unconstrained vector ``theta`` (n,); differentiable."""
        theta = jnp.asarray(theta)
        return self._assemble([_from_theta(f, x) for f, x in zip(self.fields, self._split(theta))])

    def theta(self, design):
        """``theta`` (n,) of a design (the template type); values on a bound are nudged inside."""
        parts = [_to_theta(f, jnp.asarray(getattr(design, f.name))) for f in self.fields]
        return jnp.concatenate([jnp.ravel(p) for p in parts])

    def gains_from_box(self, box):
        """Gains of a box point ``box`` (n,) (``g`` or ``log g`` per field)."""
        box = jnp.asarray(box)
        return self._assemble([_from_box(f, b) for f, b in zip(self.fields, self._split(box))])

    def design_from_box(self, box):
        """The template with its free fields set from the box point ``box`` (n,)."""
        values = [_from_box(f, b) for f, b in zip(self.fields, self._split(jnp.asarray(box)))]
        return self.template._replace(**dict(zip(self.names, values)))

    def box(self, design):
        """Box coordinates (n,) of a design (the template type)."""
        parts = [_to_box(f, jnp.asarray(getattr(design, f.name))) for f in self.fields]
        return jnp.concatenate([jnp.ravel(p) for p in parts])

    def box_of_theta(self, theta):
        """Box coordinates (n,) of ``theta`` (n,)."""
        values = [_from_theta(f, x) for f, x in zip(self.fields, self._split(jnp.asarray(theta)))]
        return jnp.concatenate([jnp.ravel(_to_box(f, v)) for f, v in zip(self.fields, values)])

    def theta_of_box(self, box):
        """``theta`` (n,) of box coordinates ``box`` (n,)."""
        values = [_from_box(f, b) for f, b in zip(self.fields, self._split(jnp.asarray(box)))]
        return jnp.concatenate([jnp.ravel(_to_theta(f, v)) for f, v in zip(self.fields, values)])

    @property
    def box_bounds(self):
        """``(lower, upper)`` (n,) NumPy arrays of the box; ValueError if a bound is infinite."""
        lower, upper = [], []
        for f in self.fields:
            if not (math.isfinite(f.lo) and math.isfinite(f.hi)):
                raise ValueError(
                    f"gain {f.name} needs finite bounds lo and hi for the swarm, "
                    f"got lo={f.lo}, hi={f.hi}"
                )
            n = math.prod(f.shape)
            lo, hi = (math.log(f.lo), math.log(f.hi)) if f.scale == "log" else (f.lo, f.hi)
            lower += [lo] * n
            upper += [hi] * n
        return np.asarray(lower, float), np.asarray(upper, float)

    def free_values(self, design):
        """Field → value (float or list) of the free fields of ``design``, for reports: the
        digits of their precision (a float32 ``0.9``, not ``0.8999999761581421``)."""
        return {f.name: plain(getattr(design, f.name)) for f in self.fields}


def parametrize(template, free, build=None):
    """Choose the free fields of the gains ``template`` (a NamedTuple) and their bounds.

    Args:
        template: gains NamedTuple (e.g. ``controller.default_gains``); fields not in ``free``
            keep their template value.
        free: field name → :class:`Free`, a ``(lo, hi)`` or ``(lo, hi, scale)`` tuple, or a dict
            with ``lo``/``hi``/``scale``; ``None`` for an unbounded field.
        build: optional ``design -> gains`` (see :func:`poles`).

    Returns:
        A :class:`Parametrization`.

    Raises:
        ValueError: an unknown field, inverted bounds, a log scale without ``lo > 0``, or a
            free field outside its bounds in the template.
    """
    allowed = getattr(template, "_fields", None)
    if allowed is None:
        raise TypeError(f"gains must be a NamedTuple, got {type(template).__name__}")
    if not free:
        raise ValueError(f"choose at least one free gain among {list(allowed)}")
    fields = []
    for name, spec in free.items():
        if name not in allowed:
            raise ValueError(
                f"gain {name!r} is not a field of {type(template).__name__}: {list(allowed)}"
            )
        spec = _as_free(name, spec)
        lo = -math.inf if spec.lo is None else float(spec.lo)
        hi = math.inf if spec.hi is None else float(spec.hi)
        if spec.scale not in SCALES:
            raise ValueError(f"gain {name}: scale must be one of {SCALES}, got {spec.scale!r}")
        if not lo < hi:
            raise ValueError(f"gain {name}: need lo < hi, got lo={lo}, hi={hi}")
        if spec.scale == "log" and not lo > 0:
            raise ValueError(f"gain {name}: a log scale needs lo > 0, got lo={lo}")
        value = np.asarray(getattr(template, name), dtype=float)
        if np.any(value < lo) or np.any(value > hi):
            raise ValueError(f"gain {name}={value.tolist()} lies outside its bounds [{lo}, {hi}]")
        fields.append(Field(name, value.shape, lo, hi, spec.scale))
    return Parametrization(template, tuple(fields), build)


def _as_free(name, spec):
    if spec is None:
        return Free()
    if isinstance(spec, Free):
        return spec
    if isinstance(spec, dict):
        unknown = set(spec) - set(Free._fields)
        if unknown:
            raise ValueError(
                f"gain {name}: unknown keys {sorted(unknown)}; allowed: {list(Free._fields)}"
            )
        return Free(**spec)
    if isinstance(spec, (tuple, list)) and len(spec) in (2, 3):
        return Free(*spec)
    raise ValueError(
        f"gain {name}: bounds must be (lo, hi), (lo, hi, scale), a dict or Free, got {spec!r}"
    )


def _sigmoid_inverse(p):
    p = jnp.clip(p, _EDGE, 1.0 - _EDGE)
    return jnp.log(p) - jnp.log1p(-p)


def _softplus_inverse(y):
    y = jnp.maximum(y, _EDGE)
    return y + jnp.log(-jnp.expm1(-y))


def _from_theta(f, x):
    lo_ok, hi_ok = math.isfinite(f.lo), math.isfinite(f.hi)
    if lo_ok and hi_ok:
        s = jax.nn.sigmoid(x)
        if f.scale == "log":
            g = jnp.exp(math.log(f.lo) + (math.log(f.hi) - math.log(f.lo)) * s)
        else:
            g = f.lo + (f.hi - f.lo) * s
        return jnp.clip(g, f.lo, f.hi)  # exp∘log may round a hair outside a bound
    if lo_ok:
        return f.lo + (jnp.exp(x) if f.scale == "log" else jax.nn.softplus(x))
    if hi_ok:
        return f.hi - jax.nn.softplus(-x)
    return x


def _to_theta(f, g):
    lo_ok, hi_ok = math.isfinite(f.lo), math.isfinite(f.hi)
    if lo_ok and hi_ok:
        if f.scale == "log":
            p = (jnp.log(g) - math.log(f.lo)) / (math.log(f.hi) - math.log(f.lo))
        else:
            p = (g - f.lo) / (f.hi - f.lo)
        return _sigmoid_inverse(p)
    if lo_ok:
        y = g - f.lo
        return jnp.log(jnp.maximum(y, _EDGE)) if f.scale == "log" else _softplus_inverse(y)
    if hi_ok:
        return -_softplus_inverse(f.hi - g)
    return g


def _from_box(f, b):
    return jnp.exp(b) if f.scale == "log" else b


def _to_box(f, g):
    return jnp.log(g) if f.scale == "log" else g
