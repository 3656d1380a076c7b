"""Scenario-batched tuning objectives: tracking costs, penalties, risk-aware aggregation.

The cost of gains ``k`` in one scenario is a weighted sum of :mod:`diffwmr.metrics` terms

    ``J = w_ise ISE_pos + w_iseφ ISE_φ + w_itae ITAE_pos + w_itaeφ ITAE_φ
    + w_fp |e_pos(T)| + w_fφ |e_φ(T)| + w_u effort + w_du smoothness + w_lim violation``,

``violation = ∫ Σ max(|u_i| − u_max_i, 0)² dt`` (commands beyond the allowed limits). A scenario
*diverges* when its rollout is non-finite or its position error ever exceeds ``bound``; its
cost is then the finite ``divergence_cost`` and its gradient exactly zero (never NaN), so a
divergent scenario is never averaged away and never poisons a gradient. Scenario costs are
aggregated by their mean, their CVaR at level ``alpha`` (mean of the worst ``1 − alpha``
fraction) or the worst case.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from diffwmr import metrics, scenarios

AGGREGATES = ("mean", "cvar", "worst")


class Objective(NamedTuple):
    """Weights of the cost terms and how scenarios are aggregated (static configuration).

    Attributes:
        ise_position: weight of ``∫ e_pos² dt`` (m²·s).
        ise_heading: weight of ``∫ e_φ² dt`` (rad²·s).
        itae_position: weight of ``∫ t |e_pos| dt`` (m·s²).
        itae_heading: weight of ``∫ t |e_φ| dt`` (rad·s²).
        final_position: weight of the final position error (m) — pose laws.
        final_heading: weight of the final heading error (rad) — pose laws.
        effort: weight of ``∫ (v² + ω²) dt``.
        smoothness: weight of ``∫ |u̇|² dt``.
        limit: weight of the limit violation ``∫ Σ max(|u_i| − u_max_i, 0)² dt``.
        u_max: (2,) allowed command magnitudes for ``limit`` (e.g. ``(v_max, ω_max)``).
        aggregate: ``"mean"``, ``"cvar"`` or ``"worst"``.
        alpha: CVaR level in ``[0, 1)``: the mean of the worst ``1 − alpha`` of the scenarios.
        bound: a position error above this (m) counts as divergence.
        divergence_cost: the finite cost of a divergent scenario.
    """

    ise_position: float = 1.0
    ise_heading: float = 0.0
    itae_position: float = 0.0
    itae_heading: float = 0.0
    final_position: float = 0.0
    final_heading: float = 0.0
    effort: float = 0.0
    smoothness: float = 0.0
    limit: float = 0.0
    u_max: Any = None
    aggregate: str = "mean"
    alpha: float = 0.9
    bound: float = 5.0
    divergence_cost: float = 1e3


def check_objective(objective):
    """Raise ValueError for an inconsistent :class:`Objective`, naming the field."""
    if objective.aggregate not in AGGREGATES:
        raise ValueError(f"aggregate must be one of {AGGREGATES}, got {objective.aggregate!r}")
    if not 0.0 <= objective.alpha < 1.0:
        raise ValueError(f"alpha must lie in [0, 1), got {objective.alpha}")
    if not objective.bound > 0:
        raise ValueError(f"bound must be > 0 (m), got {objective.bound}")
    if not (math.isfinite(objective.divergence_cost) and objective.divergence_cost > 0):
        raise ValueError(f"divergence_cost must be finite and > 0, got {objective.divergence_cost}")
    for name in Objective._fields[:9]:
        value = getattr(objective, name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"weight {name} must be finite and >= 0, got {value}")
    if objective.limit > 0 and objective.u_max is None:
        raise ValueError("the limit penalty needs u_max (2,), the allowed command magnitudes")
    if objective.u_max is not None and (
        np.shape(objective.u_max) != (2,) or not np.all(np.asarray(objective.u_max) > 0)
    ):
        raise ValueError(f"u_max must be 2 numbers > 0, got {objective.u_max!r}")


# the weight of the cost → the total it multiplies
_WEIGHTED = {
    "ise_position": "ise_position",
    "ise_heading": "ise_heading",
    "itae_position": "itae_position",
    "itae_heading": "itae_heading",
    "final_position": "final_position",
    "final_heading": "final_heading",
    "effort": "effort",
    "smoothness": "smoothness",
    "limit": "violation",
}


def cost_accumulator(objective):
    """The :class:`~diffwmr.metrics.Running` accumulator of the totals ``objective`` weighs
    (only those: each costs a pass over the batch per step), plus the divergence checks."""
    fields = [total for weight, total in _WEIGHTED.items() if getattr(objective, weight)]
    u_max = tuple(float(x) for x in np.ravel(objective.u_max)) if objective.limit else None
    return metrics.Running(u_max, tuple(fields) + ("max_error", "finite"))


def terms(objective, totals):
    """The weighted cost of one run (scalar) and whether it diverged (bool), from its
    :class:`~diffwmr.metrics.Totals` (accumulated inside the rollout's scan by
    :func:`cost_accumulator`)."""
    cost = jnp.zeros_like(totals.max_error)
    for weight, total in _WEIGHTED.items():
        if getattr(objective, weight):
            cost = cost + getattr(objective, weight) * jnp.sum(getattr(totals, total))
    # a NaN pose makes the largest error NaN, and a comparison with NaN is False
    inside = totals.max_error <= objective.bound
    return cost, ~inside | ~totals.finite | ~jnp.isfinite(cost)


GRADIENT_MODES = ("auto", "forward", "reverse")
FORWARD_MODE_MAX_GAINS = 8  # "auto": forward mode up to this many gain elements


def scenario_cost(setup, objective, gradient="auto"):
    """``cost(gains, scenario) -> scalar``: the guarded cost of ``setup`` in one scenario.

    Divergent scenarios cost ``objective.divergence_cost`` with an exactly zero gradient;
    the gradient of a regular one is the plain gradient (non-finite entries set to 0).

    ``gradient`` picks how that gradient is computed when the cost is reverse-differentiated
    (``jax.grad``): ``"forward"`` pushes one tangent per gain element through the rollout's
    scan alongside the value (no per-step residuals stored: memory flat in the horizon, and
    ≈ 3× cheaper than reverse mode for 2 gains on the CPU), ``"reverse"`` runs the scan's
    adjoint; ``"auto"`` is forward mode for at most :data:`FORWARD_MODE_MAX_GAINS` gain
    elements, all floating point, and reverse mode otherwise.
    """
    check_objective(objective)
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"gradient must be one of {GRADIENT_MODES}, got {gradient!r}")
    accumulate = cost_accumulator(objective)

    def raw(gains, scenario):
        # a scenario may follow a perturbed reference; its errors are measured against it
        totals = scenarios.simulate_scenario(setup, gains, scenario, accumulate=accumulate).value
        return terms(objective, totals)

    @jax.custom_vjp
    def cost(gains, scenario):
        value, diverged = raw(gains, scenario)
        return jnp.where(diverged, objective.divergence_cost, value)

    def fwd(gains, scenario):
        if _forward_mode(gradient, gains):
            (value, diverged), grads = _value_and_grad_forward(raw, gains, scenario)
        else:
            (value, diverged), grads = jax.value_and_grad(raw, has_aux=True)(gains, scenario)
        # select, not multiply: a NaN or inf gradient of a divergent run becomes exactly 0
        grads = jax.tree_util.tree_map(
            lambda g: jnp.where(diverged | ~jnp.isfinite(g), 0.0, g), grads
        )
        return jnp.where(diverged, objective.divergence_cost, value), (grads, scenario)

    def bwd(residual, ct):
        grads, scenario = residual
        return jax.tree_util.tree_map(lambda g: ct * g, grads), _zero_cotangent(scenario)

    cost.defvjp(fwd, bwd)
    return cost


def _forward_mode(gradient, gains):
    """Whether ``gains`` get their gradient by forward mode (see :func:`scenario_cost`)."""
    if gradient != "auto":
        return gradient == "forward"
    leaves = [jnp.asarray(x) for x in jax.tree_util.tree_leaves(gains)]
    size = sum(x.size for x in leaves)
    inexact = all(jnp.issubdtype(x.dtype, jnp.inexact) for x in leaves)
    return inexact and 0 < size <= FORWARD_MODE_MAX_GAINS


def _value_and_grad_forward(raw, gains, scenario):
    """``((value, diverged), ∂value/∂gains)`` of ``raw(gains, scenario)`` by forward mode:
    the rollout runs once, with one tangent per gain element (the unit vectors) vmapped
    alongside it."""
    flat, unravel = ravel_pytree(gains)

    def push(tangent):
        return jax.jvp(lambda x: raw(unravel(x), scenario), (flat,), (tangent,), has_aux=True)

    units = jnp.eye(flat.size, dtype=flat.dtype)
    value, slopes, diverged = jax.vmap(push, out_axes=(None, 0, None))(units)
    return (value, diverged), unravel(slopes)


def _zero_cotangent(tree):
    def zero(x):
        x = jnp.asarray(x) if not hasattr(x, "dtype") else x
        if jnp.issubdtype(x.dtype, jnp.inexact):
            return jnp.zeros_like(x)
        return np.zeros(x.shape, dtype=jax.dtypes.float0)

    return jax.tree_util.tree_map(zero, tree)


def aggregate(costs, how="mean", alpha=0.9):
    """Aggregate scenario costs (n,): ``"mean"``, ``"cvar"`` (mean of the worst
    ``⌈(1 − alpha) n⌉``) or ``"worst"`` (the maximum)."""
    if how == "mean":
        return jnp.mean(costs)
    if how == "worst":
        return jnp.max(costs)
    if how == "cvar":
        return jnp.mean(jax.lax.top_k(costs, _tail(costs.shape[-1], alpha))[0], axis=-1)
    raise ValueError(f"aggregate must be one of {AGGREGATES}, got {how!r}")


def _tail(n, alpha):
    """How many of ``n`` scenarios the CVaR at level ``alpha`` averages: ``⌈(1 − alpha) n⌉``."""
    return max(1, math.ceil((1.0 - alpha) * n - 1e-9))


def batch_costs(setup, objective, gradient="auto"):
    """``costs(gains, batch) -> (n,)``: the guarded cost of every scenario of a batch
    (``gradient``: see :func:`scenario_cost`)."""
    cost = scenario_cost(setup, objective, gradient)
    return jax.vmap(cost, in_axes=(None, 0))


def objective_fn(setup, objective, batch, gradient="auto", devices=None):
    """``J(gains) -> scalar``: the aggregated cost of ``gains`` over the scenario ``batch``,
    sharded along the scenarios over ``devices`` (default: ``jax.devices()``; see
    :func:`~diffwmr.scenarios.scenario_sharding`). ``gradient``: see :func:`scenario_cost`."""
    costs = batch_costs(setup, objective, gradient)
    sharding = scenarios.scenario_sharding(devices)

    def J(gains):
        per_scenario = costs(gains, scenarios.shard(batch, sharding))
        return aggregate(per_scenario, objective.aggregate, objective.alpha)

    return J


class ScenarioSets(NamedTuple):
    """Training and validation scenarios (batched :class:`~diffwmr.scenarios.Scenario`)."""

    train: Any
    validation: Any


def split(spec, setup, seed, n_train, n_validation):
    """Scenario sets of the study ``(spec, setup, seed)``: scenarios ``0 … n_train−1`` train,
    the next ``n_validation`` validate — disjoint, and fixed by ``seed``."""
    if n_train < 1 or n_validation < 1:
        raise ValueError(f"need n_train >= 1 and n_validation >= 1, got {n_train}, {n_validation}")
    # scenario i depends on (spec, setup, seed, i) alone: one batch, sliced
    both = scenarios.sample(spec, setup, seed, n_train + n_validation)
    return ScenarioSets(
        train=jax.tree_util.tree_map(lambda x: x[:n_train], both),
        validation=jax.tree_util.tree_map(lambda x: x[n_train:], both),
    )


def summary(costs, objective):
    """Statistics of the scenario costs (n,): the objective's aggregate and the mean, CVaR,
    worst case and fraction of divergent scenarios (floats; computed in NumPy)."""
    costs = np.asarray(costs, dtype=float)
    stats = {
        "mean": float(np.mean(costs)),
        "cvar": float(np.mean(np.sort(costs)[::-1][: _tail(costs.size, objective.alpha)])),
        "worst": float(np.max(costs)),
        "diverged": float(np.mean(costs >= objective.divergence_cost)),
    }
    return {"cost": stats[objective.aggregate], **stats}
