"""Particle swarm optimisation in pure JAX, as ``init / ask / tell`` (evosax style).

Global-best PSO (Kennedy & Eberhart; constriction-factor defaults of Clerc): each generation

    ``v ← w v + c1 r1 (p − x) + c2 r2 (g − x)``,  ``|v_i| ≤ s (hi_i − lo_i)``,  ``x ← x + v``

with ``r1, r2 ~ U(0, 1)`` per particle and coordinate, ``p`` the particle's own best and ``g``
the swarm's best position. Positions stay in the box ``[lo, hi]``: ``"reflect"`` mirrors an
overshoot at the wall (and flips that velocity component), ``"clip"`` puts the particle on the
wall and zeroes that velocity component. A best is replaced only by a strictly better, finite
fitness, so personal and global bests are never lost (the global best is monotone).

The PRNG key comes first, the hyperparameters are a pytree (:class:`PSOParams`) and the state
a NamedTuple, so a whole run fits in one ``lax.scan`` (:func:`run`). The swarm size fixes
array shapes, so it is the static argument of :func:`pso`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr.validation import check_option_choice, check_range

BOUNDARIES = ("reflect", "clip")


class PSOParams(NamedTuple):
    """Hyperparameters: ``inertia`` w, ``cognitive`` c1, ``social`` c2 and ``max_speed`` s
    (the velocity limit as a fraction of the box width)."""

    inertia: Any = 0.7298
    cognitive: Any = 1.49618
    social: Any = 1.49618
    max_speed: Any = 0.5


class PSOState(NamedTuple):
    """The swarm: ``position``/``velocity`` (n, d), personal bests ``best_position`` (n, d)
    with fitness ``best_fitness`` (n,), the global best ``global_position`` (d,) with
    ``global_fitness`` (), and the ``generation`` count."""

    position: Any
    velocity: Any
    best_position: Any
    best_fitness: Any
    global_position: Any
    global_fitness: Any
    generation: Any


class PSO(NamedTuple):
    """A particle swarm as pure functions.

    Attributes:
        init: ``(key, params) -> PSOState``: positions uniform in the box, bests unset.
        ask: ``(key, state, params) -> (positions (n, d), state)``: the positions to evaluate
            (the initial ones in generation 0).
        tell: ``(positions, fitness (n,), state, params) -> state``: record the fitness.
        num_particles: swarm size n.
        lower, upper: (d,) box.
    """

    init: Callable
    ask: Callable
    tell: Callable
    num_particles: int
    lower: Any
    upper: Any


def pso(num_particles, lower, upper, boundary="reflect"):
    """Build a particle swarm of ``num_particles`` in the box ``[lower, upper]`` (d,)."""
    check_range("num_particles", num_particles, 2)
    check_option_choice("boundary", boundary, BOUNDARIES)
    lower = np.asarray(lower, dtype=jnp.result_type(float))  # checked on the host
    upper = np.asarray(upper, dtype=lower.dtype)
    if lower.ndim != 1 or lower.shape != upper.shape or not bool(np.all(lower < upper)):
        raise ValueError(f"need 1-D bounds with lower < upper, got {lower} and {upper}")
    n, d = int(num_particles), lower.shape[0]
    width = upper - lower

    def init(key, params):
        del params
        k_x, k_v = jax.random.split(key)
        x = lower + width * jax.random.uniform(k_x, (n, d), lower.dtype)
        # SPSO-2011 style start: v = (U(lo, hi) − x) / 2 keeps the first move inside the box
        v = 0.5 * (lower + width * jax.random.uniform(k_v, (n, d), lower.dtype) - x)
        inf = jnp.full((n,), jnp.inf, lower.dtype)
        return PSOState(x, v, x, inf, x[0], jnp.asarray(jnp.inf, lower.dtype), jnp.asarray(0))

    def ask(key, state, params):
        r1, r2 = jax.random.uniform(key, (2, n, d), lower.dtype)
        x = state.position
        v = (
            params.inertia * state.velocity
            + params.cognitive * r1 * (state.best_position - x)
            + params.social * r2 * (state.global_position - x)
        )
        v_max = params.max_speed * width
        v = jnp.clip(v, -v_max, v_max)
        x_new, v_new = _enforce(boundary, x + v, v, lower, upper)
        first = state.generation == 0
        x_new = jnp.where(first, x, x_new)
        v_new = jnp.where(first, state.velocity, v_new)
        return x_new, state._replace(position=x_new, velocity=v_new)

    def tell(positions, fitness, state, params):
        del params
        fitness = jnp.where(jnp.isnan(fitness), jnp.inf, fitness)
        better = fitness < state.best_fitness
        best_position = jnp.where(better[:, None], positions, state.best_position)
        best_fitness = jnp.where(better, fitness, state.best_fitness)
        i = jnp.argmin(best_fitness)
        improved = best_fitness[i] < state.global_fitness
        return state._replace(
            best_position=best_position,
            best_fitness=best_fitness,
            global_position=jnp.where(improved, best_position[i], state.global_position),
            global_fitness=jnp.where(improved, best_fitness[i], state.global_fitness),
            generation=state.generation + 1,
        )

    return PSO(init, ask, tell, n, lower, upper)


def place(state, positions):
    """Put the first ``k`` particles at ``positions`` (k, d) (e.g. the current gains), so the
    swarm's result is never worse than them. Call before the first ``ask``."""
    positions = jnp.asarray(positions, state.position.dtype)
    k = positions.shape[0]
    return state._replace(
        position=state.position.at[:k].set(positions),
        best_position=state.best_position.at[:k].set(positions),
    )


def _enforce(boundary, x, v, lower, upper):
    """Bring ``x`` back into ``[lower, upper]``; returns the position and the velocity."""
    if boundary == "clip":
        outside = (x < lower) | (x > upper)
        return jnp.clip(x, lower, upper), jnp.where(outside, 0.0, v)
    width = upper - lower
    # a triangle wave of period 2·width folds any overshoot back in; odd folds reverse v
    y = jnp.mod(x - lower, 2.0 * width)
    folds = jnp.floor((x - lower) / width)
    x = jnp.clip(lower + width - jnp.abs(y - width), lower, upper)
    return x, jnp.where(jnp.mod(folds, 2.0) == 1.0, -v, v)


def run(swarm, params, fitness, key, state, generations):
    """Advance ``state`` by ``generations`` in one ``lax.scan``.

    Generation ``k`` samples with ``fold_in(key, k)``, so a run split into chunks (e.g. across
    a checkpoint) equals the run in one piece.

    Args:
        swarm: a :class:`PSO`.
        params: :class:`PSOParams`.
        fitness: ``positions (n, d) -> (n,)``, every particle in one batched call.
        key: the run's PRNG key.
        state: :class:`PSOState`.
        generations: number of generations (static).

    Returns:
        ``(state, (global_fitness, mean_fitness))`` with (generations,) histories.
    """

    def generation(state, _):
        x, state = swarm.ask(jax.random.fold_in(key, state.generation), state, params)
        f = fitness(x)
        state = swarm.tell(x, f, state, params)
        finite = jnp.isfinite(f)
        mean = jnp.sum(jnp.where(finite, f, 0.0)) / jnp.maximum(jnp.sum(finite), 1)
        return state, (state.global_fitness, mean)

    return jax.lax.scan(generation, state, None, length=generations)


def minimize(fitness, lower, upper, key, generations=50, num_particles=32, params=None, **kw):
    """Minimise ``fitness`` ((n, d) → (n,)) over the box ``[lower, upper]`` (d,).

    Returns:
        ``(x_best (d,), f_best, history)`` with the (generations,) global-best fitness.
    """
    swarm = pso(num_particles, lower, upper, **kw)
    params = PSOParams() if params is None else params
    k_init, k_run = jax.random.split(key)
    state = swarm.init(k_init, params)
    state, (best, _) = jax.jit(lambda s: run(swarm, params, fitness, k_run, s, generations))(state)
    return state.global_position, state.global_fitness, best
