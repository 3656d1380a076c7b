"""The controller protocol (:class:`Controller`), the registry, and shared error models."""

from __future__ import annotations

import functools
import inspect
import sys
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.extend.core as jax_core
import jax.numpy as jnp
import numpy as np

from diffwmr._math import sincos, wrap_angle
from diffwmr.layout import Command, posture_like
from diffwmr.validation import (  # noqa: F401 - the laws' checks, re-exported for them
    check_gains_like,
    check_nonnegative,
    check_option_choice,
    check_option_flag,
    check_option_int,
    check_option_nonnegative,
    check_option_positive,
    check_option_temperature,
    check_positive,
)


class Controller(NamedTuple):
    """A control law as pure functions: the contract every law of :mod:`diffwmr.controllers`
    keeps, and :func:`diffwmr.simulate` relies on.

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
        name: the registry name (set by :func:`register`; ``None`` for a hand-built law).
        tunable: the gain fields a tuning run frees when its config names none.
        bounds: ``((field, (lo, hi) or None), …)`` search bounds of tunable fields that are not
            searched over a decade either side of the book's value.
        options: the factory's arguments as text (set by :func:`register`): what tells
            two builds of one law apart, e.g. in a checkpoint's fingerprint.
        pose: the layout ``step`` takes (:mod:`diffwmr.layout`). ``"array"`` (the default,
            any hand-written law): a (3,) pose array, a (2,) command back; the rollout stacks
            its pose for it (:func:`soa_step`). ``"soa"``: ``step`` also takes a
            :class:`~diffwmr.layout.Posture` of scalars and answers it with a
            :class:`~diffwmr.layout.Command` (a (3,) array still gives a (2,) one), so the
            rollout's reverse mode stays on ``[B]`` vectors.
    """

    init: Callable
    step: Callable
    default_gains: Any
    command: str = "unicycle"
    dt: float | None = None
    check: Callable | None = None
    name: str | None = None
    tunable: tuple = ()
    bounds: tuple = ()
    options: str = ""
    pose: str = "array"


POSES = ("array", "soa")


def soa_step(step, pose):
    """``step`` of a law whose ``Controller.pose`` is ``pose``, on the structure-of-arrays
    contract ``(gains, state, Posture, reference, t) -> (Command, state)``: an ``"array"``
    law gets the pose stacked to (3,) and its (2,) command split (the old contract's exact
    operations, so the same trajectories bit for bit)."""
    if pose == "soa":
        return step

    def adapted(gains, state, q, reference, t):
        u, state = step(gains, state, jnp.stack(q), reference, t)
        u = jnp.asarray(u)
        return Command(u[0], u[1]), state

    return adapted


class NoState(NamedTuple):
    """The state of a memoryless law."""


def stateless_init(gains, q0, reference):
    """``init`` of a memoryless law."""
    del gains, q0, reference
    return NoState()


REGISTRY: dict[str, Callable[..., Controller]] = {}


BOOK_EXAMPLES: dict[str, str] = {}
"""Registry name → the book example whose set-up builds the law (laws that need ``dt``:
:func:`make`'s refusal without one names it)."""


def register(name, tunable=(), bounds=None, book_example=None):
    """Register a controller factory under ``name``; every law it builds carries ``name``
    and its tunable gains (``tunable``: the fields a tuning run frees by default;
    ``bounds``: ``{field: (lo, hi)}`` for those searched elsewhere than a decade either side
    of the book's value; ``book_example``: the example number of its book set-up).

    The factory is memoised on its configuration when that is hashable, so that building the
    same law twice gives the same functions and jitted rollouts do not recompile (they are
    static arguments of the compiled rollout).
    """
    tunable = tuple(tunable)
    bounds = dict(bounds or {})

    def wrap(factory):
        def named(*args, **kwargs):
            law = factory(*args, **kwargs)
            with np.printoptions(threshold=sys.maxsize, floatmode="unique"):
                options = repr((args, sorted(kwargs.items())))
            return law._replace(
                name=name, tunable=tunable, bounds=tuple(bounds.items()), options=options
            )

        cached = functools.lru_cache(maxsize=None)(named)

        @functools.wraps(factory)
        def build(*args, **kwargs):
            try:
                hash((args, tuple(kwargs.items())))
            except TypeError:  # an array or a table in the configuration: build afresh
                return named(*args, **kwargs)
            return cached(*args, **kwargs)

        REGISTRY[name] = build
        if book_example is not None:
            BOOK_EXAMPLES[name] = book_example
        return build

    return wrap


def make(name, **config):
    """Build the registered controller ``name`` with its factory's keyword ``config``.

    A discrete law that needs ``dt`` must be given it: the sampling time is its set-up's
    fact, which the set-ups give where they meet the laws (:mod:`diffwmr.book` builds each
    example's law with its ``Ts``; :func:`diffwmr.config.build_controller` passes the
    set-up's ``dt``). Without it, a TypeError names the book example whose set-up has one.
    """
    check_option_choice("controller", name, sorted(REGISTRY))
    dt = inspect.signature(REGISTRY[name]).parameters.get("dt")
    if "dt" not in config and dt is not None and dt.default is inspect.Parameter.empty:
        where = (
            f"diffwmr.book.example({BOOK_EXAMPLES[name]!r}) builds it with its set-up's"
            if name in BOOK_EXAMPLES
            else "no book set-up gives one"
        )
        raise TypeError(f"{name} needs dt= (s), its sampling time: {where}")
    return REGISTRY[name](**config)


def robot_frame_error(q, q_ref):
    """Tracking error in the robot frame (book 3.3):
    ``e = [[cos φ, sin φ, 0], [−sin φ, cos φ, 0], [0, 0, 1]] (q_ref − q)`` with ``e_φ`` wrapped.

    Args:
        q: (3,) robot pose or a :class:`~diffwmr.layout.Posture`; q_ref: (3,) reference pose.
    Returns:
        ``(e_x, e_y, e_φ)`` in the layout of ``q``.
    """
    dx, dy = q_ref[0] - q[0], q_ref[1] - q[1]
    s, c = sincos(q[2])
    return posture_like(q, c * dx + s * dy, -s * dx + c * dy, wrap_angle(q_ref[2] - q[2]))


def heading_error_cos(q, q_ref):
    """``cos e_φ = cos φ_ref cos φ + sin φ_ref sin φ``: the cosine of the heading error of
    :func:`robot_frame_error` by the difference identity (exact: the wrap of ``e_φ`` leaves its
    cosine unchanged). Under ``jit`` the ``sincos φ`` is the one of the frame rotation, so a
    law evaluates one ``sincos`` per scenario instead of two.
    """
    s, c = sincos(q[2])
    s_ref, c_ref = sincos(q_ref[2])
    return c_ref * c + s_ref * s


def step_bytes(controller, gains, q0, reference):
    """The bytes of the arrays one control step of ``controller`` computes for one scenario
    (those that depend on its pose, state or time: a swarm law's particles, a residual's
    activations; its state too), counted on the step's traced program without running it —
    an upper bound of its working set, for memory estimates that scale it by a batch. The
    arrays of the gains alone (a residual's weights) are one per gain set, not counted."""
    q0 = jnp.asarray(q0)
    state = jax.eval_shape(controller.init, gains, q0, reference)
    program = jax.make_jaxpr(controller.step)(gains, state, q0, reference, 0.0)
    n_gains = len(jax.tree_util.tree_leaves(gains))
    varying = set(program.jaxpr.invars[n_gains:])
    total = sum(_nbytes(leaf) for leaf in jax.tree_util.tree_leaves(state))
    for eqn in program.jaxpr.eqns:
        if any(v in varying for v in eqn.invars if not isinstance(v, jax_core.Literal)):
            varying.update(eqn.outvars)
            total += sum(_nbytes(v.aval) for v in eqn.outvars)
            total += sum(_all_bytes(sub) for sub in jax_core.jaxprs_in_params(eqn.params))
    return total


def _all_bytes(jaxpr):
    """Bytes of every array a (sub-)program computes, its own sub-programs' included."""
    total = 0
    for eqn in jaxpr.eqns:
        total += sum(_nbytes(v.aval) for v in eqn.outvars)
        total += sum(_all_bytes(sub) for sub in jax_core.jaxprs_in_params(eqn.params))
    return total


def _nbytes(aval):
    """Bytes of an array, number or abstract value (a PRNG key: its key data)."""
    if not hasattr(aval, "dtype"):
        aval = jnp.asarray(aval)
    dtype = aval.dtype
    itemsize = 8 if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key) else dtype.itemsize
    return int(np.prod(aval.shape, dtype=np.int64)) * itemsize
