"""Scenario-batched tuning objectives: tracking costs, penalties, risk-aware aggregation.

The cost of gains ``k`` in one scenario is a weighted sum of :mod:`diffwmr.metrics` terms

    ``J = w_ise ISE_pos + w_iseφ ISE_φ + w_itae ITAE_pos + w_itaeφ ITAE_φ
    + w_fp |e_pos(T)| + w_fφ |e_φ(T)| + w_late max_{t ≥ t_s} e_pos + w_u effort
    + w_du smoothness + w_lim violation``,

``violation = ∫ Σ max(|u_i| − u_max_i, 0)² dt`` (commands beyond the allowed limits). A scenario
*diverges* when its rollout is non-finite or its position error ever exceeds its start's
error plus ``bound`` (:func:`diffwmr.metrics.divergence`, a flag carried from the rollout,
never inferred from a cost); its gradient is then exactly zero (never NaN).

The regular scenarios' costs are aggregated by their mean, their CVaR at level ``alpha``
(mean of the worst ``1 − alpha`` fraction) or the worst case, into ``J ≥ 0``. What a tuner
minimises is the lexicographic *score* ``n_diverged + J / (1 + J)``: the diverged count
first, then the cost (``J / (1 + J) < 1`` is increasing in ``J``), so no gain set with more
diverged scenarios ever scores better, whatever the weights (:func:`score`,
:func:`decode`). Its gradient is that of ``J`` scaled by ``1 / (1 + J)²``.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from diffwmr import metrics, scenarios
from diffwmr.validation import check_option_choice, check_option_int, check_range, check_vector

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
        late_error: weight of the largest position error from ``settle_time`` on (m): the
            error a success criterion (:class:`~diffwmr.metrics.Criteria`) judges.
        effort: weight of ``∫ (v² + ω²) dt``.
        smoothness: weight of ``∫ |u̇|² dt``.
        limit: weight of the limit violation ``∫ Σ max(|u_i| − u_max_i, 0)² dt``.
        u_max: (2,) allowed command magnitudes for ``limit`` (e.g. ``(v_max, ω_max)``).
        aggregate: ``"mean"``, ``"cvar"`` or ``"worst"``.
        alpha: CVaR level in ``[0, 1)``: the mean of the worst ``1 − alpha`` of the scenarios.
        bound: a position error above the start's own error plus this (m) counts as
            divergence (:func:`diffwmr.metrics.divergence`).
        settle_time: from when ``late_error`` counts (s).
    """

    ise_position: float = 1.0
    ise_heading: float = 0.0
    itae_position: float = 0.0
    itae_heading: float = 0.0
    final_position: float = 0.0
    final_heading: float = 0.0
    late_error: float = 0.0
    effort: float = 0.0
    smoothness: float = 0.0
    limit: float = 0.0
    u_max: Any = None
    aggregate: str = "mean"
    alpha: float = 0.9
    bound: float = 5.0
    settle_time: float = 5.0


def check_objective(objective):
    """Raise ValueError for an inconsistent :class:`Objective`, naming the field."""
    check_option_choice("aggregate", objective.aggregate, AGGREGATES)
    if not 0.0 <= objective.alpha < 1.0:
        raise ValueError(f"alpha must lie in [0, 1), got {objective.alpha}")
    check_range("bound", objective.bound, 0.0, open_low=True, unit="m")
    check_range("settle_time", objective.settle_time, 0.0, open_high=True, unit="s")
    for name in WEIGHTS:
        check_range(f"weight {name}", getattr(objective, name), 0.0, open_high=True)
    if objective.limit > 0 and objective.u_max is None:
        raise ValueError("the limit penalty needs u_max (2,), the allowed command magnitudes")
    if objective.u_max is not None:
        check_vector("u_max", objective.u_max, 2, positive=True, noun="numbers", batched=False)


# the weight of the cost → the total it multiplies (WEIGHTS: their names)
_WEIGHTED = {
    "ise_position": "ise_position",
    "ise_heading": "ise_heading",
    "itae_position": "itae_position",
    "itae_heading": "itae_heading",
    "final_position": "final_position",
    "final_heading": "final_heading",
    "late_error": "late_error",
    "effort": "effort",
    "smoothness": "smoothness",
    "limit": "violation",
}
WEIGHTS = tuple(_WEIGHTED)


def cost_accumulator(objective):
    """The :class:`~diffwmr.metrics.Running` accumulator of the totals ``objective`` weighs
    (only those: each costs a pass over the batch per step), plus the divergence checks."""
    fields = [total for weight, total in _WEIGHTED.items() if getattr(objective, weight)]
    u_max = tuple(float(x) for x in np.ravel(objective.u_max)) if objective.limit else None
    settle = float(objective.settle_time) if objective.late_error else None
    return metrics.Running(u_max, tuple(fields) + ("max_error", "start_error", "finite"), settle)


def terms(objective, totals):
    """The weighted cost of one run (scalar) and whether it diverged (bool), from its
    :class:`~diffwmr.metrics.Totals` (accumulated inside the rollout's scan by
    :func:`cost_accumulator`)."""
    cost = jnp.zeros_like(totals.max_error)
    for weight, total in _WEIGHTED.items():
        if getattr(objective, weight):
            cost = cost + getattr(objective, weight) * jnp.sum(getattr(totals, total))
    diverged = metrics.divergence(
        totals.max_error, totals.finite, objective.bound, totals.start_error
    )
    return cost, diverged | ~jnp.isfinite(cost)


GRADIENT_MODES = ("auto", "forward", "reverse")
FORWARD_MODE_MAX_GAINS = 8  # "auto": forward mode up to this many gain elements


def scenario_cost(setup, objective, gradient="auto"):
    """``cost(gains, scenario) -> (cost, diverged)``: the cost of ``setup`` in one scenario
    and whether it diverged. A diverged scenario's cost is 0 with an exactly zero gradient
    (it counts through ``diverged``, see :func:`score`); the gradient of a regular one is the
    plain gradient (non-finite entries set to 0). ``gradient``: see :func:`scenario_values`.
    """
    check_objective(objective)
    values = scenario_values(
        setup,
        cost_accumulator(objective),
        lambda totals: (lambda c, d: (c[None], d))(*terms(objective, totals)),
        gradient,
    )

    def cost(gains, scenario):
        value, diverged = values(gains, scenario)
        return value[0], diverged

    return cost


def scenario_values(setup, accumulate, values_of, gradient="auto"):
    """``values(gains, scenario) -> ((m,) values, diverged)``: ``values_of(totals)`` of the
    run of ``setup`` in one scenario (``totals`` accumulated by ``accumulate`` in the scan;
    a scenario may follow a perturbed reference, its errors measured against it). The
    values of a diverged scenario are 0 with an exactly zero gradient; the gradient of a
    regular one is the plain gradient, non-finite entries set to 0 (the one home of that
    rule, which every tuning objective and goal uses).

    ``gradient`` picks how the gradient is computed when the values are
    reverse-differentiated (``jax.grad``): ``"forward"`` pushes one tangent per gain element
    through the rollout's scan alongside the value (no per-step residuals stored: memory
    flat in the horizon, and ≈ 3× cheaper than reverse mode for 2 gains on the CPU),
    ``"reverse"`` runs the scan's adjoint; ``"auto"`` is forward mode for at most
    :data:`FORWARD_MODE_MAX_GAINS` gain elements, all floating point, and reverse mode
    otherwise.
    """
    if gradient not in GRADIENT_MODES:
        raise ValueError(f"gradient must be one of {GRADIENT_MODES}, got {gradient!r}")

    def raw(gains, scenario):
        totals = scenarios.simulate_scenario(setup, gains, scenario, accumulate=accumulate).value
        values, diverged = values_of(totals)
        return values, diverged | ~jnp.all(jnp.isfinite(values))

    @jax.custom_vjp
    def values(gains, scenario):
        value, diverged = raw(gains, scenario)
        return jnp.where(diverged, 0.0, value), diverged

    def fwd(gains, scenario):
        # the residual: the Jacobian (forward mode) or the vjp function (reverse mode)
        if _forward_mode(gradient, gains):
            (value, diverged), jacobian = _value_and_jacobian_forward(raw, gains, scenario)
        else:
            value, jacobian, diverged = jax.vjp(raw, gains, scenario, has_aux=True)
        return (jnp.where(diverged, 0.0, value), diverged), (jacobian, diverged, scenario)

    def bwd(residual, cts):
        jacobian, diverged, scenario = residual
        ct = cts[0]
        if callable(jacobian):  # jax.vjp's function (a pytree of its residuals)
            grads = jacobian(ct)[0]
        else:
            grads = jax.tree_util.tree_map(lambda j: jnp.tensordot(ct, j, axes=1), jacobian)
        # select, not multiply: a NaN or inf gradient of a divergent run becomes exactly 0
        grads = jax.tree_util.tree_map(
            lambda g: jnp.where(diverged | ~jnp.isfinite(g), 0.0, g), grads
        )
        return grads, _zero_cotangent(scenario)

    values.defvjp(fwd, bwd)
    return values


def _forward_mode(gradient, gains):
    """Whether ``gains`` get their gradient by forward mode (see :func:`scenario_cost`)."""
    if gradient != "auto":
        return gradient == "forward"
    leaves = [jnp.asarray(x) for x in jax.tree_util.tree_leaves(gains)]
    size = sum(x.size for x in leaves)
    inexact = all(jnp.issubdtype(x.dtype, jnp.inexact) for x in leaves)
    return inexact and 0 < size <= FORWARD_MODE_MAX_GAINS


def _value_and_jacobian_forward(raw, gains, scenario):
    """``((values (m,), diverged), ∂values/∂gains)`` of ``raw(gains, scenario)`` by forward
    mode: the rollout runs once, with one tangent per gain element (the unit vectors)
    vmapped alongside it; each gain leaf's Jacobian has the values' axis first."""
    flat, unravel = ravel_pytree(gains)

    def push(tangent):
        return jax.jvp(lambda x: raw(unravel(x), scenario), (flat,), (tangent,), has_aux=True)

    units = jnp.eye(flat.size, dtype=flat.dtype)
    value, slopes, diverged = jax.vmap(push, out_axes=(None, 1, None))(units)
    return (value, diverged), jax.vmap(unravel)(slopes)


def _zero_cotangent(tree):
    def zero(x):
        x = jnp.asarray(x) if not hasattr(x, "dtype") else x
        if jnp.issubdtype(x.dtype, jnp.inexact):
            return jnp.zeros_like(x)
        return np.zeros(x.shape, dtype=jax.dtypes.float0)

    return jax.tree_util.tree_map(zero, tree)


def aggregate(costs, how="mean", alpha=0.9, where=None):
    """Aggregate scenario costs (n,): ``"mean"``, ``"cvar"`` (mean of the worst
    ``⌈(1 − alpha) n⌉``, :func:`diffwmr.metrics.cvar`) or ``"worst"`` (the maximum); with
    ``where``, of the costs where it is True only (0 when there is none)."""
    if how not in AGGREGATES:
        raise ValueError(f"aggregate must be one of {AGGREGATES}, got {how!r}")
    costs = jnp.asarray(costs)
    if how == "cvar":
        return metrics.cvar(costs, alpha, where)
    if where is None:
        return jnp.mean(costs) if how == "mean" else jnp.max(costs)
    if how == "mean":
        return jnp.sum(jnp.where(where, costs, 0.0)) / jnp.maximum(jnp.sum(where), 1)
    return jnp.max(jnp.where(where, costs, 0.0))  # costs are >= 0


def score(costs, diverged, how="mean", alpha=0.9):
    """The lexicographic score ``n_diverged + J / (1 + J)`` of a batch: ``J`` the aggregate
    of the regular scenarios' ``costs`` (n,), ``diverged`` (n,) the flags (module docstring)."""
    J = aggregate(costs, how, alpha, where=~diverged)
    return jnp.sum(diverged).astype(J.dtype) + J / (1.0 + J)


def decode(value):
    """``(n_diverged, J)`` of a :func:`score` (floats; the inverse of ``n + J / (1 + J)``)."""
    value = float(value)
    n = math.floor(value)
    fraction = value - n
    return n, fraction / (1.0 - fraction) if fraction < 1.0 else math.inf


def batch_costs(setup, objective, gradient="auto"):
    """``costs(gains, batch) -> ((n,) costs, (n,) diverged)`` of every scenario of a batch
    (see :func:`scenario_cost`)."""
    cost = scenario_cost(setup, objective, gradient)
    return jax.vmap(cost, in_axes=(None, 0))


def objective_fn(setup, objective, batch, gradient="auto", devices=None):
    """``J(gains) -> scalar``: the :func:`score` of ``gains`` over the scenario ``batch``,
    sharded along the scenarios over ``devices`` (default: ``jax.devices()``; see
    :func:`~diffwmr.scenarios.scenario_sharding`). ``gradient``: see :func:`scenario_cost`."""
    costs = batch_costs(setup, objective, gradient)
    sharding = scenarios.scenario_sharding(devices)

    def J(gains):
        per_scenario, diverged = costs(gains, scenarios.shard(batch, sharding))
        return score(per_scenario, diverged, objective.aggregate, objective.alpha)

    return J


class ScenarioSets(NamedTuple):
    """Training and validation scenarios (batched :class:`~diffwmr.scenarios.Scenario`)."""

    train: Any
    validation: Any


TUNING_INDICES = 2**30
"""Tuning sets are scenarios ``2**30 …`` of their seed: a Monte Carlo study, which counts
from 0, never tests on the scenarios the gains were tuned on."""


def split(spec, setup, seed, n_train, n_validation):
    """Scenario sets of the study ``(spec, setup, seed)``: scenarios ``2**30 …`` train, the
    next ``n_validation`` validate — disjoint, fixed by ``seed``, and disjoint from the
    scenarios ``0 … 2**30 − 1`` that a Monte Carlo study of the same seed draws."""
    check_option_int("n_train", n_train)
    check_option_int("n_validation", n_validation)
    # scenario i depends on (spec, setup, seed, i) alone: one batch, sliced
    both = scenarios.sample(spec, setup, seed, n_train + n_validation, start=TUNING_INDICES)
    return ScenarioSets(*_split_at(both, n_train))


@functools.partial(jax.jit, static_argnums=1)
def _split_at(batch, n):
    """``batch``'s first ``n`` scenarios and the rest, in one program (sliced leaf by leaf
    outside a trace, each slice of each leaf was a program of its own)."""
    head = jax.tree_util.tree_map(lambda x: x[:n], batch)
    return head, jax.tree_util.tree_map(lambda x: x[n:], batch)


def summary(costs, diverged, objective):
    """Statistics of a batch's scenario costs (n,) and divergence flags (n,): the count of
    diverged scenarios and, over the regular ones, the ``mean``, ``cvar`` (at the
    objective's ``alpha``) and ``worst`` cost (floats, computed in NumPy; ``None`` when every
    scenario diverged). The objective's own aggregate is the entry named by its
    ``aggregate``."""
    costs, diverged = np.asarray(costs, dtype=float), np.asarray(diverged, dtype=bool)
    regular = costs[~diverged]
    stats = {"n_scenarios": int(costs.size), "n_diverged": int(diverged.sum())}
    if regular.size == 0:
        return stats | {"mean": None, "cvar": None, "worst": None}
    return stats | {
        "mean": float(np.mean(regular)),
        "cvar": metrics.cvar(regular, objective.alpha),
        "worst": float(np.max(regular)),
    }
