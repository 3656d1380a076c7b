"""Gradient-based tuning with optax: clip-by-global-norm + Adam, run in ``lax.scan`` chunks.

Each step evaluates the jitted ``value_and_grad`` of the (scenario-batched) loss at the
current ``theta``, keeps the best ``theta`` seen, and applies the optimizer's update. Between
chunks the validation loss of the current ``theta`` is measured; the run stops early when it
has not improved for ``patience`` chunks, and the result is the ``theta`` with the best
validation loss (the start included) — or, without a validation loss, the best training
loss seen. Either way the result is never worse than the start on the selecting loss.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from diffwmr.validation import check_option_int, check_option_positive


class GradientSettings(NamedTuple):
    """Settings of the gradient tuner.

    Attributes:
        steps: the most optimizer steps.
        learning_rate: Adam's step size (in ``theta`` units).
        clip_norm: the global gradient norm is clipped to this before Adam.
        chunk: steps per ``lax.scan`` chunk (validation, checkpoints and progress between).
        patience: stop after this many chunks without a better validation loss (0: never).
        window: truncated back-propagation through time for a tuning run's rollouts (steps;
            ``simulate(truncate=)``; 0: through the whole horizon). The tuner does not read
            it: the loss it is given is built with it.
    """

    steps: int = 100
    learning_rate: float = 0.05
    clip_norm: float = 1.0
    chunk: int = 10
    patience: int = 3
    window: int = 0


class GradientState(NamedTuple):
    """``theta`` (d,) and the optimizer state; the best training ``theta``/loss seen; the
    best validation ``theta``/loss and the last validation loss measured; chunks without
    validation progress; steps done."""

    theta: Any
    opt_state: Any
    best_theta: Any
    best_loss: Any
    val_theta: Any
    val_loss: Any
    val_last: Any
    stall: Any
    step: Any


def optimizer(settings):
    """The default optax chain: ``clip_by_global_norm(clip_norm)`` then ``adam(learning_rate)``."""
    return optax.chain(
        optax.clip_by_global_norm(settings.clip_norm), optax.adam(settings.learning_rate)
    )


class GradientTuner(NamedTuple):
    """A gradient tuner as pure functions.

    Attributes:
        init: ``theta0 -> GradientState``.
        run: ``(state, n) -> (state, losses (n,))``: ``n`` steps in one ``lax.scan``
            (``n`` static); ``losses[i]`` is the training loss before step ``i``.
        validate: ``state -> state``: record the validation loss of ``state.theta``.
        done: ``(state, settings) -> bool``.
        result: ``state -> (theta, loss)``: the selected ``theta`` and its selecting loss.
    """

    init: Callable
    run: Callable
    validate: Callable
    done: Callable
    result: Callable


def gradient_tuner(loss, settings=None, validation_loss=None, opt=None, stepwise=False):
    """Build a :class:`GradientTuner` for ``loss(theta) -> scalar`` (and its validation).

    Args:
        loss: the training loss of ``theta`` (d,); differentiable, finite gradients; with
            ``stepwise``, ``loss(theta, step)`` (e.g. a surrogate annealed over the steps).
        settings: :class:`GradientSettings` (default: its defaults).
        validation_loss: ``theta -> scalar`` for early stopping and selection, or ``None``.
        opt: an ``optax.GradientTransformation``; default :func:`optimizer`.
    """
    settings = GradientSettings() if settings is None else settings
    _check(settings)
    opt = optimizer(settings) if opt is None else opt
    if not stepwise:
        loss = (lambda f: lambda theta, step: f(theta))(loss)
    value_and_grad = jax.value_and_grad(loss)
    validation = validation_loss

    @jax.jit
    def _init(theta0):
        theta0 = jnp.asarray(theta0, dtype=jnp.result_type(float))
        inf = jnp.asarray(jnp.inf, theta0.dtype)
        zero = jnp.asarray(0, jnp.int32)
        return GradientState(theta0, opt.init(theta0), theta0, inf, theta0, inf, inf, zero, zero)

    def init(theta0):
        state = _init(jnp.asarray(theta0))
        return validate(state) if validation is not None else state

    def step(state, _):
        value, grad = value_and_grad(state.theta, state.step)
        better = value < state.best_loss
        updates, opt_state = opt.update(grad, state.opt_state, state.theta)
        state = state._replace(
            theta=optax.apply_updates(state.theta, updates),
            opt_state=opt_state,
            best_theta=jnp.where(better, state.theta, state.best_theta),
            best_loss=jnp.where(better, value, state.best_loss),
            step=state.step + 1,
        )
        return state, value

    run = jax.jit(lambda state, n: jax.lax.scan(step, state, None, length=n), static_argnums=1)

    def _validate(state):
        value = validation(state.theta)
        better = value < state.val_loss
        return state._replace(
            val_theta=jnp.where(better, state.theta, state.val_theta),
            val_loss=jnp.where(better, value, state.val_loss),
            val_last=value,
            stall=jnp.where(better, 0, state.stall + 1).astype(jnp.int32),
        )

    validate = jax.jit(_validate)

    def done(state):
        if int(state.step) >= settings.steps:
            return True
        return validation is not None and 0 < settings.patience <= int(state.stall)

    @jax.jit
    def _final(state):
        # the loss at the final theta has not been evaluated yet
        value = loss(state.theta, state.step)
        better = value < state.best_loss
        return (
            jnp.where(better, state.theta, state.best_theta),
            jnp.where(better, value, state.best_loss),
        )

    def result(state):
        if validation is not None:
            return state.val_theta, state.val_loss
        return _final(state)

    return GradientTuner(init, run, validate, done, result)


def _check(settings):
    for name in ("steps", "chunk"):
        check_option_int(name, getattr(settings, name))
    check_option_int("patience", settings.patience, 0)
    check_option_positive("learning_rate", settings.learning_rate)
    check_option_positive("clip_norm", settings.clip_norm)


def minimize(loss, theta0, settings=None, validation_loss=None, callback=None):
    """Run a gradient tuner to the end: returns ``(theta, loss, losses)``.

    ``callback(state, losses_of_chunk)`` is called after every chunk.
    """
    settings = GradientSettings() if settings is None else settings
    tuner = gradient_tuner(loss, settings, validation_loss)
    state = tuner.init(theta0)
    losses = []
    while not tuner.done(state):
        n = min(settings.chunk, settings.steps - int(state.step))
        state, chunk = tuner.run(state, n)
        if validation_loss is not None:
            state = tuner.validate(state)
        losses.extend(chunk.tolist())
        if callback is not None:
            callback(state, chunk)
    theta, value = tuner.result(state)
    return theta, value, jnp.asarray(losses)
