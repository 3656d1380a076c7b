"""The one loop of a tuning phase — advance a chunk, record, checkpoint, Ctrl-C — that serves
the swarm and the gradient phases alike (:func:`run_phase`), and the two phases' steps.

Resume is exact: every chunk is a pure function of the state saved before it, and the chunk
boundaries do not move. The state and its history are one value (:class:`Progress`), replaced
as a whole after each chunk, so an interrupt saves a state and the history that led to it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from diffwmr import scenarios

from . import goals, gradient, pso


class Progress(NamedTuple):
    """A phase's ``state`` and the ``history`` (list of records) up to it."""

    state: Any
    history: list


class Phase(NamedTuple):
    """One phase as functions of its state.

    Attributes:
        name: ``"pso"`` or ``"gradient"``.
        total: iterations (generations or steps) of the whole phase.
        chunk: iterations per chunk.
        done: ``state -> int``, the iterations done.
        finished: ``state -> bool``.
        launch: ``(state, n) -> pending``: dispatch ``n`` iterations (asynchronously).
        collect: ``pending -> (state, [(loss, validation score or None, candidate or
            None)])``: wait for them; a validated iterate's candidate is its point (the
            swarm's box coordinates, the gradient's ``theta``), a list of floats.
        trees: ``state -> {label: pytree}``, what a checkpoint saves.
    """

    name: str
    total: int
    chunk: int
    done: Callable
    finished: Callable
    launch: Callable
    collect: Callable
    trees: Callable


def records(phase, offset, scores):
    """History records of a chunk: ``offset`` iterations came before it in the run. Each is
    ``{phase, iteration, loss, validation, candidate}``: the phase's loss (the swarm's exact
    goal score of its best, the gradient's surrogate), and for a validated iterate its
    :func:`tuning.goals.decode` d validation score and its point (else ``None``)."""
    out = []
    for i, (value, validation, candidate) in enumerate(scores):
        out.append(
            {
                "phase": phase,
                "iteration": offset + i + 1,
                "loss": float(value),
                "validation": None if validation is None else goals.decode(validation),
                "candidate": candidate,
            }
        )
    return out


def _due(done, saved, total, every):
    """Checkpoint now? At the end of a phase, and on crossing a multiple of ``every``."""
    return done >= total or (every > 0 and done // every > saved // every)


def _settle(pending):
    """Wait for the computation an interrupt left in flight: a process that exits while the
    runtime still computes can crash on the way out."""
    try:
        jax.block_until_ready(pending)
    except Exception:  # noqa: BLE001 - a failed chunk is discarded anyway
        pass


def run_phase(phase, progress, save, every, bar=None, callback=None):
    """Run ``phase`` from ``progress`` to its end; returns the final :class:`Progress`.

    ``save(progress)`` writes a checkpoint: after a chunk that crosses a multiple of
    ``every`` iterations, at the phase's end, and on Ctrl-C (then KeyboardInterrupt is
    raised again). ``bar.update(n, phase, cost)`` and ``callback(phase, done)`` follow every
    chunk.
    """
    saved = phase.done(progress.state)
    offset = len(progress.history) - saved
    pending = None
    try:
        while not phase.finished(progress.state):
            n = min(phase.chunk, phase.total - phase.done(progress.state))
            pending = phase.launch(progress.state, n)
            state, scores = phase.collect(pending)  # blocks until the chunk is complete
            new = records(phase.name, offset + phase.done(progress.state), scores)
            progress = Progress(state, progress.history + new)  # one value, replaced whole
            done = phase.done(state)
            if bar is not None:
                bar.update(n, phase.name, new[-1]["loss"])
            if _due(done, saved, phase.total, every) or phase.finished(state):
                save(progress)
                saved = done
            if callback is not None:
                callback(phase.name, done)
    except KeyboardInterrupt:
        _settle(pending)
        save(progress)
        raise
    return progress


def replicated():
    """The sharding of the tuners' states and points: replicated over the scenario mesh, as
    every chunk returns them (a program given another sharding than at its last call is
    traced and compiled again)."""
    return NamedSharding(scenarios.scenario_sharding().mesh, P())


def swarm_phase(problem, cfg, key):
    """The swarm :class:`Phase` of a problem (``cfg``: its
    :class:`~tuning.problem.SwarmSettings`), and its ``init() -> PSOState`` (the book's
    gains are particle 0: the swarm never ends worse than them)."""
    param = problem.param
    lower, upper = param.box_bounds
    swarm = pso.pso(cfg.particles, lower, upper, cfg.boundary)
    params = pso.PSOParams(cfg.inertia, cfg.cognitive, cfg.social, cfg.max_speed)
    k_init, k_run = jax.random.split(key)

    @functools.partial(jax.jit, out_shardings=replicated())
    def init():
        start = jnp.clip(param.box(param.template), swarm.lower, swarm.upper)
        return pso.place(swarm.init(k_init, params), start[None])

    fitness = jax.vmap(lambda b: problem.train(param.gains_from_box(b)))
    advance = jax.jit(lambda s, n: pso.run(swarm, params, fitness, k_run, s, n), static_argnums=1)
    # the validation score's one program, the candidates' too (their gains replicated)
    to_gains = jax.jit(param.gains_from_box)
    validate = lambda b: problem.validation(to_gains(b))

    def launch(state, n):
        state, (best, _) = advance(state, n)
        return state, best, validate(state.global_position)

    def collect(pending):
        state, best, validation = pending
        best = np.asarray(best).tolist()
        point = np.asarray(state.global_position, float).tolist()
        return state, [(v, None, None) for v in best[:-1]] + [(best[-1], float(validation), point)]

    phase = Phase(
        name="pso",
        total=cfg.generations,
        chunk=cfg.chunk,
        done=lambda s: int(s.generation),
        finished=lambda s: int(s.generation) >= cfg.generations,
        launch=launch,
        collect=collect,
        trees=lambda s: {"pso": s},
    )
    return phase, init


def gradient_phase(problem, settings):
    """The gradient :class:`Phase` of a problem (``settings``: its
    :class:`~tuning.gradient.GradientSettings`) and its tuner (its checkpoints save the
    state as ``"gradient"``; a run adds the previous phase's result)."""
    param = problem.param
    tuner = gradient.gradient_tuner(
        lambda th, step: problem.surrogate(param.gains(th), step),
        settings,
        lambda th: problem.validation(param.gains(th)),
        stepwise=True,
    )

    def launch(state, n):
        new, losses = tuner.run(state, n)
        return tuner.validate(new), losses

    def collect(pending):
        state, losses = pending
        losses = np.asarray(losses).tolist()
        validation = float(state.val_last)
        point = np.asarray(state.theta, float).tolist()
        return state, [(v, None, None) for v in losses[:-1]] + [(losses[-1], validation, point)]

    phase = Phase(
        name="gradient",
        total=settings.steps,
        chunk=settings.chunk,
        done=lambda s: int(s.step),
        finished=tuner.done,
        launch=launch,
        collect=collect,
        trees=lambda s: {"gradient": s},
    )
    return phase, tuner
