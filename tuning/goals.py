"""Tuning goals, declared the way a study judges: hard goals (requirements) and soft goals
(minimised), each with a normalised value, ``≤ 1`` meaning met.

The tuning problem is the one MATLAB's ``systune`` states (Apkarian & Noll, "Nonsmooth H∞
synthesis", IEEE TAC 51(1), 2006; the Control System Toolbox's systune documentation):

    minimise  max_s g_s(k)   subject to   max_h g_h(k) ≤ 1,

over the gains ``k``, for a set of uncertain plants — here a batch of scenarios (bad
starts, noise, mismatch, delay, saturation). Hard goals ``g_h``:

- ``success``: the success rate (:class:`~diffwmr.metrics.Criteria`: tolerance, heading,
  settle time) at least ``p`` — ``g = (1 − rate) / (1 − p)``; ``"book"``: ``p`` is the
  book gains' rate on the same scenarios;
- ``diverged``: the diverged fraction at most ``d`` (0: none) — ``g = fraction / d``;
- ``late_p95``: the 95th percentile of the largest position error from the settle time on
  at most ``e`` (m; a diverged run counts as infinitely far);
- ``saturation_time``, ``effort``: the mean time in saturation (s), the mean
  ``∫ v² + ω² dt``, at most a threshold.

(A rate goal's zero threshold — ``success = 1``, ``diverged = 0`` — is read as half a
scenario's share, ``0.5 / n``, so that one scenario over it gives ``g = 2``; the continuous
goals, in metres, seconds or effort, are strictly positive and judged against their own
threshold.) Soft goals ``g_s``, each relative to the book gains' value on the
same scenarios (the book scores 1): ``late_p95``; ``late_cvar`` (the CVaR at ``alpha`` of
the late error); ``success`` (the failure rate); ``ise``, ``effort``, ``smoothness`` (means);
``cost`` (the ``[objective]``'s weighted cost, aggregated as it says).

**How it is solved.** Exact indicators are used wherever no gradient is taken — the swarm,
validation and selection minimise the lexicographic score ``1 + Σ_h max(g_h − 1, 0)`` when a
hard goal is violated, else ``s / (1 + s)`` with ``s = max_s g_s`` (every feasible design
scores below every infeasible one). The gradient phase minimises a smooth surrogate with an
exact penalty (Nocedal & Wright, *Numerical Optimization*, §17.2): ``max_s g̃_s + μ Σ_h
max(g̃_h − 1, 0)``, where the success rate is the mean of ``σ((tol − e_late)/τ)`` (and the
same of the heading), with ``τ`` annealed geometrically from ``tol / 2`` to ``tol / 20`` over
the phase, and the 95th-percentile and CVaR goals use the Rockafellar–Uryasev form ``CVaR_α(X)
= t + E[(X − t)₊] / (1 − α)`` at ``t`` the α-quantile (Rockafellar & Uryasev, J. Risk 2(3),
2000) — an upper bound of the percentile whose gradient is exact. The surrogate's
normalisers are the book gains' surrogate values at the same ``τ`` (from the book's
per-scenario values, computed once), so the book scores 1 there too.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffwmr.running import Running

from . import objectives

HARD = ("success", "diverged", "late_p95", "saturation_time", "effort")
SOFT = ("late_p95", "late_cvar", "success", "ise", "effort", "smoothness", "cost")
PENALTY = 10.0  # μ of the surrogate's exact penalty
QUANTITIES = (
    "late_error",
    "late_heading",
    "ise",
    "effort",
    "smoothness",
    "saturation_time",
    "cost",
)
"""Per-scenario values every goal is computed from (columns of :func:`quantities`)."""


class Goals(NamedTuple):
    """The goals of a tuning run (plain numbers; see the module docstring).

    Attributes:
        success: hard: a probability in ``[0, 1]``, ``"book"`` or ``None`` (no goal).
        diverged: hard: the largest diverged fraction allowed (0: none), or ``None``.
        late_p95: hard: the largest 95th-percentile late error allowed (m; ``inf``: none).
        saturation_time: hard: the largest mean time in saturation (s; ``inf``: none).
        effort: hard: the largest mean effort ``∫ v² + ω² dt`` (``inf``: none).
        soft: the soft goals' names, minimised (their largest), among :data:`SOFT`.
        alpha: the level of ``late_cvar``.
    """

    success: float | str | None = "book"
    diverged: float | None = 0.0
    late_p95: float = math.inf
    saturation_time: float = math.inf
    effort: float = math.inf
    soft: tuple = ("late_p95",)
    alpha: float = 0.9

    def hard(self):
        """``{name: threshold}`` of the hard goals that are set."""
        out = {}
        for name in HARD:
            value = getattr(self, name)
            if value is not None and not (isinstance(value, float) and math.isinf(value)):
                out[name] = value
        return out


def _other_limits(objective, u_max):
    """Whether the objective's limit penalty judges other command limits than ``u_max``."""
    return bool(objective.limit) and tuple(objective.u_max) != tuple(u_max)


def check(goals, criteria_u_max, objective):
    """Raise ValueError naming the ``goals.*`` key at fault."""
    if isinstance(goals.success, str) and goals.success != "book":
        raise ValueError(
            f"goals.success must be 'book', 'none' or in [0, 1], got {goals.success!r}"
        )
    if isinstance(goals.success, float) and not 0.0 <= goals.success <= 1.0:
        raise ValueError(f"goals.success must be in [0, 1], got {goals.success!r}")
    if not goals.soft:
        raise ValueError(f"goals.soft must name at least one of {list(SOFT)}")
    for name in goals.soft:
        if name not in SOFT:
            raise ValueError(f"goals.soft must be among {list(SOFT)}, got {name!r}")
    if not 0.0 <= goals.alpha < 1.0:
        raise ValueError(f"goals.alpha must lie in [0, 1), got {goals.alpha}")
    if "saturation_time" in goals.hard():
        if criteria_u_max is None:
            raise ValueError("goals.saturation_time needs a saturation (scenarios.actuator.u_max)")
        if _other_limits(objective, criteria_u_max):
            raise ValueError(
                "goals.saturation_time judges the actuator's saturation "
                f"{tuple(criteria_u_max)}; objective.u_max {tuple(objective.u_max)} differs"
            )


def accumulator(objective, settle_time, u_max):
    """The :class:`~diffwmr.running.Running` accumulator of every quantity (the objective's
    totals too, for the ``cost`` goal); ``u_max``: the saturation levels, or ``None``."""
    own = ("late_error", "late_heading", "ise_position", "effort", "smoothness")
    fields = set(own) | set(objectives.cost_accumulator(objective).fields)
    if u_max is not None and not _other_limits(objective, u_max):
        fields.add("saturation_time")  # (one set of limits: the limit penalty's, if it has any)
    limits = tuple(objective.u_max) if objective.limit else u_max
    return Running(limits, tuple(sorted(fields)), float(settle_time))


def quantities(setup, objective, criteria, u_max, gradient="auto"):
    """``q(gains, scenario) -> ((len(QUANTITIES),) values, diverged)`` of one scenario
    (diverged: by the criteria's bound; a diverged scenario's values are 0, with a zero
    gradient: :func:`~tuning.objectives.scenario_values`)."""
    objective = objective._replace(bound=criteria.bound)
    accumulate = accumulator(objective, criteria.settle_time, u_max)

    def values_of(totals):
        cost, diverged = objectives.terms(objective, totals)
        zero = jnp.zeros_like(cost)
        column = {
            "late_error": totals.late_error,
            "late_heading": totals.late_heading,
            "ise": totals.ise_position,
            "effort": jnp.sum(totals.effort),
            "smoothness": jnp.sum(totals.smoothness),
            "saturation_time": zero if totals.saturation_time is None else totals.saturation_time,
            "cost": cost,
        }
        return jnp.stack([column[name] for name in QUANTITIES]), diverged

    return jax.vmap(objectives.scenario_values(setup, accumulate, values_of, gradient), (None, 0))


def _col(q, name):
    return q[..., QUANTITIES.index(name)]


def _quantile(x, level):
    """``np.quantile``'s linear-interpolation quantile of ``x`` (n,) (``inf`` entries
    allowed: the quantile is ``inf`` when it reaches them)."""
    x = jnp.sort(x)
    n = x.shape[0]
    pos = level * (n - 1)
    j = jnp.floor(pos).astype(jnp.int32)
    k = jnp.minimum(j + 1, n - 1)
    g = pos - j
    return jnp.where(g > 0, x[j] + g * (x[k] - x[j]), x[j])


def _cvar_ru(x, level, where):
    """The Rockafellar–Uryasev CVaR of the values ``x`` where ``where``: ``t + E[(x − t)₊] /
    (1 − level)`` at ``t`` their ``level`` quantile (held constant: its gradient cancels)."""
    count = jnp.maximum(jnp.sum(where), 1)
    t = jax.lax.stop_gradient(_quantile(jnp.where(where, x, -jnp.inf), level))
    t = jnp.where(jnp.isfinite(t), t, 0.0)
    excess = jnp.where(where, jnp.maximum(x - t, 0.0), 0.0)
    return t + jnp.sum(excess) / count / (1.0 - level)


def raw_values(goals, objective, criteria, q, diverged, temperature=None):
    """``{goal: value}`` of a batch (q: (n, len(QUANTITIES)), diverged: (n,)): each goal's
    quantity before normalisation — the exact one (``temperature=None``: indicators and
    percentiles) or the smooth surrogate at ``temperature`` (m)."""
    regular = ~diverged
    n = diverged.shape[0]
    late = _col(q, "late_error")
    inside = late <= criteria.tolerance
    if temperature is not None:
        inside = jax.nn.sigmoid((criteria.tolerance - late) / temperature)
    if criteria.judges_heading:
        heading = _col(q, "late_heading")
        if temperature is None:
            inside = inside & (heading <= criteria.heading_tolerance)
        else:
            scale = temperature * criteria.heading_tolerance / criteria.tolerance
            inside = inside * jax.nn.sigmoid((criteria.heading_tolerance - heading) / scale)
    success = jnp.sum(jnp.where(regular, inside, 0.0)) / n
    mean = lambda name: jnp.sum(jnp.where(regular, _col(q, name), 0.0)) / n
    if temperature is None:
        late_p95 = _quantile(jnp.where(regular, late, jnp.inf), 0.95)
        tail = objectives.aggregate(late, "cvar", goals.alpha, where=regular)
    else:  # diverged runs carry no gradient; the diverged goal counts them
        late_p95 = _cvar_ru(late, 0.95, regular)
        tail = _cvar_ru(late, goals.alpha, regular)
    return {
        "success": success,
        "failure": 1.0 - success,
        "diverged": jnp.sum(diverged) / n,
        "late_p95": late_p95,
        "late_cvar": tail,
        "ise": mean("ise"),
        "effort": mean("effort"),
        "smoothness": mean("smoothness"),
        "saturation_time": mean("saturation_time"),
        "cost": objectives.aggregate(
            _col(q, "cost"), objective.aggregate, objective.alpha, regular
        ),
    }


exact_values = jax.jit(raw_values, static_argnums=(0, 1, 2))
""":func:`raw_values` (exact) as one program per ``(goals, objective, criteria)`` and batch
shape, for host arrays: outside a trace each of its operations would be a program of its
own (about 30, each traced, lowered and loaded from the compilation cache)."""


def normalised(goals, values, book, n):
    """``(hard {name: g}, soft {name: g})`` of a batch's raw values, ``book``: the book
    gains' raw values on the same batch (the success threshold ``"book"`` and every soft
    goal's scale); ``n``: the batch size (a rate goal's zero threshold reads as ``0.5 / n``;
    a continuous goal is judged against its own threshold, never a floor)."""
    floor = 0.5 / n
    hard = {}
    for name, threshold in goals.hard().items():
        if name == "success":
            p = book["success"] if threshold == "book" else threshold
            hard[name] = values["failure"] / jnp.maximum(1.0 - p, floor)
        elif name == "diverged":
            hard[name] = values[name] / jnp.maximum(threshold, floor)
        else:  # metres, seconds, effort: strictly positive thresholds (tuning.config)
            hard[name] = values[name] / threshold
    soft = {}
    for name in goals.soft:
        key = "failure" if name == "success" else name
        soft[name] = values[key] / jnp.maximum(book[key], 1e-12 if key != "failure" else floor)
    return hard, soft


SLACK = 1e-5
"""A hard goal counts as met up to ``g ≤ 1 + SLACK``: the rounding of a float32 rate (the
book's own success goal is ``g = 1`` only to rounding)."""


def score(hard, soft):
    """The exact lexicographic score: ``1 + Σ max(g_h − 1, 0)`` (capped at 1e6 a goal)
    when a hard goal is violated (beyond :data:`SLACK`), else ``s / (1 + s)``, ``s`` the
    largest soft goal."""
    s = jnp.max(jnp.stack(list(soft.values())))
    excess = sum(jnp.where(g > 1.0 + SLACK, jnp.minimum(g - 1.0, 1e6), 0.0) for g in hard.values())
    excess = jnp.asarray(excess, s.dtype)
    s = jnp.where(jnp.isfinite(s), s, 1e6)
    return jnp.where(excess > 0, 1.0 + excess, s / (1.0 + s))


def decode(value):
    """``{score, feasible, max_soft, violation}`` of a :func:`score` (floats): ``max_soft``
    the largest soft goal of a feasible design (else ``None``), ``violation`` the summed
    excess of its hard goals (0 when feasible)."""
    value = float(value)
    if value < 1.0:
        return {
            "score": value,
            "feasible": True,
            "max_soft": value / (1.0 - value),
            "violation": 0.0,
        }
    return {"score": value, "feasible": False, "max_soft": None, "violation": value - 1.0}


def surrogate_loss(hard, soft):
    """The gradient phase's loss: ``max_s g̃_s + μ Σ_h max(g̃_h − 1, 0)``."""
    s = jnp.max(jnp.stack(list(soft.values())))
    return s + PENALTY * sum(jnp.maximum(g - 1.0, 0.0) for g in hard.values())


def temperature(tolerance, step, steps):
    """The surrogate's ``τ`` (m) at gradient ``step`` of ``steps``: ``tol / 2`` annealed
    geometrically to ``tol / 20``."""
    fraction = jnp.clip(jnp.asarray(step, float) / max(steps, 1), 0.0, 1.0)
    return 0.5 * tolerance * 10.0 ** (-fraction)


def table(goals, book, tuned, n):
    """The report's rows, one per goal, from the exact raw values (NumPy floats) of the
    book and the tuned gains on ``n`` scenarios: ``{goal, kind, threshold, book, tuned,
    met}``, the threshold and values in the goal's own units (success as a rate)."""
    to_np = lambda d: {k: float(v) for k, v in d.items()}
    book, tuned = to_np(book), to_np(tuned)
    hard_b, soft_b = normalised(goals, book, book, n)
    hard_t, soft_t = normalised(goals, tuned, book, n)
    rows = []
    for name, threshold in goals.hard().items():
        if name == "success":
            threshold = book["success"] if threshold == "book" else threshold
        rows.append(
            {
                "goal": name,
                "kind": "hard",
                "threshold": float(threshold),
                "book": book[name],
                "tuned": tuned[name],
                "book_normalised": float(hard_b[name]),
                "tuned_normalised": float(hard_t[name]),
                "met": bool(float(hard_t[name]) <= 1.0 + SLACK),
            }
        )
    for name in goals.soft:
        key = "failure" if name == "success" else name
        rows.append(
            {
                "goal": name,
                "kind": "soft",
                "threshold": None,
                "book": book["success" if name == "success" else key],
                "tuned": tuned["success" if name == "success" else key],
                "book_normalised": float(soft_b[name]),
                "tuned_normalised": float(soft_t[name]),
                "met": bool(float(soft_t[name]) <= 1.0),
            }
        )
    return rows
