"""A learned residual on a book law: ``u = u_base + b ⊙ tanh(MLP(features))``.

The base is a registered trajectory-tracking law (book 3.3, e.g. Example 3.9's
``linear_tracking``) commanding ``(v, ω)``; the correction comes from a small multilayer
perceptron in plain JAX of the robot-frame tracking error ``e = (e_x, e_y, e_φ)``
(:func:`~diffwmr.controllers.base.robot_frame_error`) and the reference's feedforward
``(v_ref, ω_ref)``:

    features = (e_x / 0.1 m, e_y / 0.1 m, sin e_φ, 1 − cos e_φ, v_ref / (1 m/s), ω_ref / (1 rad/s))

hidden layers ``tanh``, the output bounded by ``bound = (b_v, b_ω)`` (m/s, rad/s). The
parameters are one flat vector (:class:`ResidualGains` ``weights``, the tuner's free field;
:func:`layers` gives the ``((W, b), …)`` pytree); :func:`init_weights` draws the hidden
layers from a key (LeCun normal) with a zero output layer, so a fresh residual law is its
base law exactly, and training moves it from there.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffwmr.controllers.base import (
    REGISTRY,
    Controller,
    check_option_choice,
    check_option_int,
    check_option_positive,
    make,
    register,
    robot_frame_error,
)
from diffwmr.layout import command_like
from diffwmr.schema import SEED_LIMIT
from diffwmr.validation import check_shape, echo

N_FEATURES = 6
MAX_WIDTH = 1024
"""The widest hidden layer (4 of them: about 3.2 million weights, 13 MB in float32 a gain
set; wider ones would not fit a tuning swarm's batch, and their ``init_weights`` alone
can exhaust memory)."""
POSITION_SCALE = 0.1  # m: the tracking errors the features see are of this order


class ResidualGains(NamedTuple):
    """The base law's gains (``base``, kept at the book's by default) and the MLP's
    parameters as one flat ``weights`` vector (see :func:`layers`)."""

    base: Any
    weights: Any


def layer_sizes(hidden):
    """``[(n_in, n_out), …]`` of the MLP: features → ``hidden`` → 2 commands."""
    sizes = (N_FEATURES, *hidden, 2)
    return list(zip(sizes[:-1], sizes[1:]))


def n_weights(hidden):
    """The number of parameters of an MLP with ``hidden`` layer widths."""
    return sum(i * o + o for i, o in layer_sizes(hidden))


def layers(weights, hidden):
    """The ``((W, b), …)`` pytree of a flat ``weights`` vector (``W``: (n_in, n_out))."""
    out, start = [], 0
    for i, o in layer_sizes(hidden):
        W = weights[start : start + i * o].reshape(i, o)
        b = weights[start + i * o : start + i * o + o]
        out.append((W, b))
        start += i * o + o
    return tuple(out)


def init_weights(key, hidden):
    """Hidden layers LeCun-normal (``W ~ N(0, 1/n_in)``, ``b = 0``), the output layer zero:
    the residual starts at exactly 0. Returns the flat (n,) vector."""
    parts = []
    sizes = layer_sizes(hidden)
    keys = jax.random.split(key, len(sizes))
    for k, (i, o), last in zip(keys, sizes, [False] * (len(sizes) - 1) + [True]):
        W = jnp.zeros((i, o)) if last else jax.random.normal(k, (i, o)) / math.sqrt(i)
        parts += [W.ravel(), jnp.zeros(o)]
    return jnp.concatenate(parts)


def features(q, ref):
    """The MLP's inputs (see the module docstring) at pose ``q`` and reference sample ``ref``."""
    e = robot_frame_error(q, ref.pose)
    return jnp.stack(
        [
            e[0] / POSITION_SCALE,
            e[1] / POSITION_SCALE,
            jnp.sin(e[2]),
            1.0 - jnp.cos(e[2]),
            ref.v,
            ref.omega,
        ]
    )


def correction(weights, hidden, bound, x):
    """``bound ⊙ tanh(MLP(x))``: the residual command (2,) of features ``x``."""
    h = x
    params = layers(weights, hidden)
    for W, b in params[:-1]:
        h = jnp.tanh(h @ W + b)
    W, b = params[-1]
    return jnp.asarray(bound) * jnp.tanh(h @ W + b)


@register("residual", tunable=("weights",), bounds={"weights": None}, book_example="3.9")
def residual(base="linear_tracking", hidden=(32, 32), bound=(0.2, 2.0), seed=0):
    """A learned bounded correction on the registered law ``base`` (module docstring).

    Args:
        base: a registered unicycle tracking law (its factory's defaults).
        hidden: hidden layer widths, a sequence of 1 to 4 integers in ``[1, MAX_WIDTH]``.
        bound: the correction's limits ``(b_v, b_ω)``, m/s and rad/s, each > 0.
        seed: the key of :func:`init_weights` (the default gains' hidden layers), an
            integer in ``[0, 2³² − 1]``.
    """
    check_option_choice("base", base, sorted(set(REGISTRY) - {"residual"}))
    if isinstance(hidden, (str, bytes)) or not hasattr(hidden, "__len__"):  # tuple("32"): 3, 2
        raise TypeError(f"hidden must be a list of 1 to 4 layer widths, got {echo(hidden)}")
    hidden = tuple(hidden)
    check_shape("hidden", hidden, (range(1, 5),), "1 to 4 layer widths")
    for width in hidden:
        check_option_int("hidden width", width, 1, MAX_WIDTH)
    check_shape("bound", bound, (2,), "(b_v, b_omega)")
    bound = tuple(check_option_positive("bound", b) for b in bound)
    check_option_int("seed", seed, 0, SEED_LIMIT - 1)
    law = make(base)
    check_option_choice(f"the command of base {base}", law.command, ["unicycle"])

    def init(gains, q0, reference):
        return law.init(gains.base, q0, reference)

    def step(gains, state, q, reference, t):
        u, state = law.step(gains.base, state, q, reference, t)
        du = correction(gains.weights, hidden, bound, features(q, reference.sample(t)))
        u = jnp.stack(u) + du  # a (2,) sum as before, for its bits (on scalars it rounds apart)
        return command_like(q, u[0], u[1]), state

    def check(gains):  # (the weights' shape is checked against the defaults by simulate)
        if law.check is not None:
            law.check(gains.base)

    defaults = ResidualGains(law.default_gains, init_weights(jax.random.key(seed), hidden))
    # the base law's layout: its step is given the pose the rollout gives this one
    return Controller(init, step, defaults, dt=law.dt, check=check, pose=law.pose)
