"""Trajectory tracking by a particle swarm searched at every step (book 3.3, Examples 3.14–3.15).

At each sampling instant a swarm searches the feedback ``p = (v_fb, ω_fb)``: the candidate
command ``u = (v_ref, ω_ref) + p`` is held over an Euler prediction of ``H`` steps (Example
3.14: ``H = 1``; 3.15: ``H = 3``) and scored by

    ``J(p) = Σ_{i=1..H} e(t + i Ts)ᵀ Q e(t + i Ts) + pᵀ R p``,

``e`` the robot-frame error (:func:`~diffwmr.controllers.base.robot_frame_error`) of the
predicted pose against the reference at the predicted time (for ``H = 1`` the single term of
Example 3.14; for ``H > 1`` the errors of all predicted samples are summed). The swarm (book
values): 25 particles, 20 iterations, inertia 0.25, ``c1 = c2 = 0.5``; the initial swarm is the
last step's solution plus ``N(0, diag(0.1, 3)²)``; particle steps are clipped to
``|Δv| ≤ 0.1``, ``|Δω| ≤ 2``; every candidate command is scaled back onto ``|v| ≤ 1``,
``|ω| ≤ 15`` preserving its curvature ``ω/v`` (the particle moves to the scaled command). The
applied command is the best candidate found.

Randomness: the PRNG key is part of the controller state. ``init`` starts it from the
factory's static ``seed`` (``jax.random.key(seed)``), and every step splits it, so a rollout is
reproducible for a given seed and different seeds are different controllers
(``make("pso_tracking", dt=..., seed=s)``). Particles are evaluated with ``jax.vmap`` and the
iterations run in ``lax.fori_loop``, so the law jits and vmaps like any other. The swarm's
choice is discrete: the command is not differentiable in the gains.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffwmr._math import cos, sin
from diffwmr.controllers.base import (
    Controller,
    check_option_int,
    check_option_nonnegative,
    check_option_positive,
    register,
    robot_frame_error,
)
from diffwmr.layout import command_like
from diffwmr.schema import SEED_LIMIT
from diffwmr.validation import check_vector

LIMITS = {"horizon": 100, "particles": 1024, "iterations": 1000}
"""The largest swarm a control step searches (40 times the book's 25 particles and 20
iterations; the horizon in steps): every scenario of a batch holds its own swarm."""


class PSOGains(NamedTuple):
    """Cost weights (Examples 3.14–3.15): ``Q`` (3,) on ``(e_x, e_y, e_φ)``, ``R`` (2,) on
    ``p = (v_fb, ω_fb)``."""

    Q: Any = (4.0, 80.0, 0.1)
    R: Any = (1e-4, 1e-4)


class PSOState(NamedTuple):
    """The PRNG ``key`` carried from step to step and the last solution ``p`` (2,)."""

    key: Any
    p: Any


def _check_pso(gains):
    for name, size in (("Q", 3), ("R", 2)):
        check_vector(f"gain {name}", getattr(gains, name), size)


def scale_onto_limits(u, limits):
    """Scale a command ``u`` (2,) by one factor so ``|u_i| ≤ limits_i`` (curvature kept)."""
    excess = jnp.max(jnp.abs(u) / limits)
    return u / jnp.maximum(1.0, excess)


@register("pso_tracking", book_example="3.14")
def pso_tracking(
    dt,
    horizon=1,
    seed=0,
    particles=25,
    iterations=20,
    inertia=0.25,
    c1=0.5,
    c2=0.5,
    spread=(0.1, 3.0),
    step_max=(0.1, 2.0),
    v_max=1.0,
    omega_max=15.0,
):
    """Particle-swarm tracking (book Examples 3.14, ``horizon=1``, and 3.15, ``horizon=3``).

    Args:
        dt: sampling time ``Ts`` of the prediction (s).
        horizon: prediction steps ``H`` with the candidate input held (at most 100).
        seed: seed of the PRNG key carried in the state, in ``[0, 2³² − 1]``.
        particles, iterations: swarm size and iterations per control step (at most
            :data:`LIMITS`: 1024 and 1000).
        inertia, c1, c2: PSO inertia and cognitive/social weights.
        spread: (2,) standard deviations of the initial swarm about the last solution.
        step_max: (2,) limits of a particle's step ``(|Δv|, |Δω|)``.
        v_max, omega_max: command limits (m/s, rad/s), kept by curvature-preserving scaling.
    Returns:
        A :class:`~diffwmr.controllers.Controller` with :class:`PSOGains` (book values).
    """
    for name, value in (("horizon", horizon), ("particles", particles), ("iterations", iterations)):
        check_option_int(name, value, 1, LIMITS[name])
    check_option_int("seed", seed, 0, SEED_LIMIT - 1)
    dt = check_option_positive("dt", dt, "s")
    v_max = check_option_positive("v_max", v_max, "m/s")
    omega_max = check_option_positive("omega_max", omega_max, "rad/s")
    inertia, c1, c2 = (
        check_option_nonnegative(n, v) for n, v in (("inertia", inertia), ("c1", c1), ("c2", c2))
    )

    def init(gains, q0, reference):
        del gains, reference
        return PSOState(jax.random.key(seed), jnp.zeros(2, jnp.asarray(q0).dtype))

    def step(gains, state, q, reference, t):
        dtype = jnp.result_type(q[0])
        refs = jax.vmap(reference.sample)(t + dt * jnp.arange(horizon + 1, dtype=dtype))
        u_ref = jnp.stack([refs.v[0], refs.omega[0]])
        targets = jnp.stack([refs.x, refs.y, refs.phi], -1)[1:]
        Q, R = jnp.asarray(gains.Q, dtype), jnp.asarray(gains.R, dtype)
        limits = jnp.array([v_max, omega_max], dtype)
        dp_max = jnp.array(step_max, dtype)

        def feasible(p):
            return scale_onto_limits(u_ref + p, limits) - u_ref

        def cost(p):
            u = u_ref + p

            def predict(pose, target):
                pose = pose + dt * jnp.stack([u[0] * cos(pose[2]), u[0] * sin(pose[2]), u[1]])
                e = robot_frame_error(pose, target)
                return pose, e @ (Q * e)

            _, errors = jax.lax.scan(predict, jnp.stack(q), targets)  # the pose as (3,)
            return jnp.sum(errors) + p @ (R * p)

        costs_of = jax.vmap(cost)
        key, swarm_key = jax.random.split(state.key)
        keys = jax.random.split(swarm_key, iterations + 1)
        noise = jax.random.normal(keys[0], (particles, 2), dtype) * jnp.array(spread, dtype)
        x = jax.vmap(feasible)(state.p + noise)
        costs = costs_of(x)
        best = jnp.argmin(costs)

        def iterate(i, swarm):
            x, vel, p_best, c_best, g_best, c_g = swarm
            r1, r2 = jax.random.uniform(keys[i + 1], (2, particles, 2), dtype)
            vel = inertia * vel + c1 * r1 * (p_best - x) + c2 * r2 * (g_best - x)
            vel = jnp.clip(vel, -dp_max, dp_max)
            x = jax.vmap(feasible)(x + vel)
            c = costs_of(x)
            better = c < c_best
            p_best = jnp.where(better[:, None], x, p_best)
            c_best = jnp.where(better, c, c_best)
            j = jnp.argmin(c_best)
            improved = c_best[j] < c_g
            return (
                x,
                vel,
                p_best,
                c_best,
                jnp.where(improved, p_best[j], g_best),
                jnp.where(improved, c_best[j], c_g),
            )

        swarm = (x, jnp.zeros_like(x), x, costs, x[best], costs[best])
        g_best = jax.lax.fori_loop(0, iterations, iterate, swarm)[4]
        u = u_ref + g_best
        return command_like(q, u[0], u[1]), PSOState(key, g_best)

    return Controller(init, step, PSOGains(), dt=dt, check=_check_pso, pose="soa")
