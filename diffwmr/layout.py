"""The structure-of-arrays layout of the rollout's hot path: a pose and a command as
NamedTuples of scalars (:class:`Posture`, :class:`Command`), not (3,) and (2,) arrays.

Why: under ``vmap`` a (3,) pose is a ``[B, 3]`` array. The forward pass of a law that
indexes it (``q[0]``, ``q[2]``) compiles to slices XLA removes; its reverse-mode transpose is
one ``pad`` into ``[B, 3]`` per indexing, which XLA:CPU lays out with the component as the
minor dimension, does not vectorise across the batch and evaluates in a fusion of its own
(experiments/bench/NOTES.md, issue 28). Kept as scalars, every cotangent stays a ``[B]``
vector.

A NamedTuple indexes (``q[2]``), unpacks (``x, y, phi = q``) and has ``len``, so a function
that only indexes its pose runs unchanged on either layout; :func:`posture_like` and
:func:`command_like` build a result in the layout of the input, which keeps every public
function array-in, array-out for its old callers.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp


class Posture(NamedTuple):
    """A pose ``(x, y, φ)`` as three scalars (m, m, rad), book eq. 2.1's ``q``."""

    x: Any
    y: Any
    phi: Any


class Command(NamedTuple):
    """A command as two scalars: ``(v, ω)`` of a unicycle / differential drive (m/s, rad/s)
    or ``(v, α)`` of an Ackermann drive (m/s, rad)."""

    v: Any
    turn: Any


def is_soa(value):
    """Whether ``value`` is in the structure-of-arrays layout (a tuple of components)."""
    return isinstance(value, tuple)


def posture_like(like, x, y, phi):
    """``(x, y, φ)`` as a :class:`Posture` if ``like`` is a tuple, else stacked to (3,)."""
    return Posture(x, y, phi) if is_soa(like) else jnp.stack([x, y, phi])


def command_like(like, a, b):
    """``(a, b)`` as a :class:`Command` if ``like`` is a tuple, else stacked to (2,)."""
    return Command(a, b) if is_soa(like) else jnp.stack([a, b])


def model_rates(model):
    """``model.derivative`` on the hot path's layout: a :class:`Posture` and a
    :class:`Command` in, a :class:`Posture` out. A model of the old contract (without the
    class attribute ``pose = "soa"`` of :mod:`diffwmr.models`) gets them stacked to (3,) and
    (2,) arrays, the same operations as before."""
    if getattr(model, "pose", "array") == "soa":
        return model.derivative

    def f(pose, u):
        dq = model.derivative(jnp.stack(pose), jnp.stack(u))
        return Posture(dq[0], dq[1], dq[2])

    return f
