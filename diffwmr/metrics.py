"""Costs on one :class:`~diffwmr.Rollout` against its reference (vmap for batches), how a
run is judged (:class:`Criteria`, :class:`ScenarioMetrics`), and the same quantities reduced
inside the rollout's scan (:class:`~diffwmr.running.Running`, :class:`RunningMetrics` for
``simulate(..., accumulate=...)``), which large batches should prefer.

Integrals are rectangle sums over the samples ``k = 0 … steps`` times ``dt``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr.running import Running, Totals, is_late  # noqa: F401 (metrics.Running as before)
from diffwmr.running import margin as _margin
from diffwmr.running import sample_errors as _sample_errors
from diffwmr.validation import check_at_most, check_option_nonnegative, check_option_positive


class Errors(NamedTuple):
    """Errors at every sample: ``position`` (steps+1,) m, ``heading`` (steps+1,) rad."""

    position: jax.Array
    heading: jax.Array


@jax.jit  # one program, not op by op, for a stored rollout (``reference``: a pytree)
def errors(rollout, reference):
    """Position distance and wrapped heading error to ``reference.sample(t)`` at every sample."""
    return Errors(*jax.vmap(lambda t, q: _sample_errors(reference, t, q))(rollout.t, rollout.q))


def _dt(rollout):
    return rollout.t[1] - rollout.t[0]


def ise(rollout, reference, heading_weight=0.0):
    """Integral of squared error ``∫ (e_pos² + w e_φ²) dt`` (m²·s)."""
    e = errors(rollout, reference)
    return jnp.sum(e.position**2 + heading_weight * e.heading**2) * _dt(rollout)


def itae(rollout, reference, heading_weight=0.0):
    """Integral of time-weighted absolute error ``∫ t (|e_pos| + w |e_φ|) dt`` (m·s²)."""
    e = errors(rollout, reference)
    return jnp.sum(rollout.t * (e.position + heading_weight * jnp.abs(e.heading))) * _dt(rollout)


def rms_error(rollout, reference):
    """Root-mean-square position error over the run (m)."""
    return jnp.sqrt(jnp.mean(errors(rollout, reference).position ** 2))


def max_error(rollout, reference):
    """Largest position error over the run (m)."""
    return jnp.max(errors(rollout, reference).position)


def final_pose_error(rollout, reference):
    """``(position error, |heading error|)`` at the last sample (m, rad)."""
    e = errors(rollout, reference)
    return e.position[-1], jnp.abs(e.heading[-1])


def effort(rollout, weights=(1.0, 1.0)):
    """Control effort ``∫ (w_0 u_0² + w_1 u_1²) dt``."""
    return jnp.sum(jnp.asarray(weights) * rollout.u**2) * _dt(rollout)


def smoothness(rollout, weights=(1.0, 1.0)):
    """Command roughness ``Σ w |Δu|² / dt`` (the integral of the squared command rate)."""
    du = jnp.diff(rollout.u, axis=0)
    return jnp.sum(jnp.asarray(weights) * du**2) / _dt(rollout)


def violation(rollout, u_max):
    """``∫ Σ max(|u_i| − u_max_i, 0)² dt``: how far the commands exceed ``u_max`` (2,)."""
    excess = jnp.maximum(jnp.abs(rollout.u) - jnp.asarray(u_max, rollout.u.dtype), 0.0)
    return jnp.sum(excess**2) * _dt(rollout)


def settling_time(rollout, reference, tolerance):
    """First time after which the position error stays ``≤ tolerance`` (s); ``inf`` if the
    last sample is outside (a non-finite error counts as outside)."""
    return _settling(errors(rollout, reference).position, tolerance, _dt(rollout))


def _settling(position, tolerance, dt):
    outside = ~(position <= tolerance)
    k = jnp.arange(outside.shape[0])
    settled_at = jnp.max(jnp.where(outside, k, -1)) + 1
    return jnp.where(outside[-1], jnp.inf, settled_at * dt)


def saturation_time(rollout, u_max, rtol=1e-9):
    """Time the applied command spends at a saturation level ``|u_i| ≥ u_max_i`` on any
    channel (s). ``u_max``: (2,), ``inf`` for a channel without a limit."""
    u_max = jnp.asarray(u_max)
    saturated = jnp.any(jnp.abs(rollout.u) >= u_max * (1.0 - rtol), axis=-1)
    return jnp.sum(saturated) * _dt(rollout)


class Criteria(NamedTuple):
    """When a scenario succeeds, and when it diverges (plain numbers, not traced).

    The defaults mean "the robot converged and stayed there, facing the way the reference
    goes": within 2 cm and 0.5 rad of the reference from 5 s on, and never 2 m further off
    than it started. The heading test tells a run that tracks the path *in reverse*
    (``|e_φ| ≈ π``, e.g. feedback linearisation's other equilibrium) from one that tracks it.

    Attributes:
        tolerance: success needs the position error ``≤ tolerance`` (m) …
        settle_time: … at every sample from ``settle_time`` (s) to the end.
        heading_tolerance: … and ``|e_φ| ≤ heading_tolerance`` (rad) from then on;
            ``inf`` or ``None``: the heading is not judged.
        bound: a run whose position error ever exceeds its start's own error plus
            ``bound`` (m), or whose poses or commands are ever non-finite, has diverged
            (:func:`divergence`); a diverged run is a failure.
        u_max: (2,) saturation levels for :func:`saturation_time`, or ``None`` (not counted).
    """

    tolerance: float = 0.02
    settle_time: float = 5.0
    heading_tolerance: float | None = 0.5
    bound: float = 2.0
    u_max: tuple | None = None

    @property
    def judges_heading(self):
        """Whether success also needs the heading within :attr:`heading_tolerance`."""
        return self.heading_tolerance is not None and not math.isinf(self.heading_tolerance)

    def check(self, duration):
        """Raise ValueError (TypeError for a non-number) unless the criteria can be judged
        within a run of ``duration`` seconds: finite positive tolerances and bound (the
        heading tolerance may be ``inf``), and a settle time within the run."""
        check_option_positive("criteria.tolerance", self.tolerance, "m")
        check_option_positive("criteria.bound", self.bound, "m")
        if self.heading_tolerance is not None:
            check_option_positive(
                "criteria.heading_tolerance", self.heading_tolerance, "rad", infinite_ok=True
            )
        check_option_nonnegative("criteria.settle_time", self.settle_time, "s")
        text = f"the run's duration {duration:.6g} s (a run cannot be judged after it ends)"
        check_at_most("criteria.settle_time", self.settle_time, duration + 1e-9, text)


REVERSED_HEADING = math.pi / 2
"""A run whose final heading error exceeds this (rad) ends tracking in reverse."""


class ScenarioMetrics(NamedTuple):
    """The metrics of one run (all scalars; vmap for a batch); see :func:`scenario_metrics`.

    ``late_max_error`` and ``late_rms_error`` are the largest and the root-mean-square
    position error from the criteria's settle time on (m): what success judges, and the
    headline error of a study (the whole-run ``max_error`` mostly measures the start
    offset). ``margin`` is the run's robustness margin (:func:`diffwmr.running.margin`:
    the smallest normalised distance to the criterion's limits, ``≥ 0`` exactly when it
    succeeds)."""

    rms_error: jax.Array
    max_error: jax.Array
    late_max_error: jax.Array
    late_rms_error: jax.Array
    final_position_error: jax.Array
    final_heading_error: jax.Array
    settling_time: jax.Array
    saturation_time: jax.Array
    margin: jax.Array
    success: jax.Array
    diverged: jax.Array


FLAGS = ("success", "diverged")
"""The boolean fields of :class:`ScenarioMetrics`; the others are float64 columns."""

METRICS = tuple(f for f in ScenarioMetrics._fields if f not in FLAGS)
"""The float metrics of a run, in :class:`ScenarioMetrics` order (a study's columns)."""


def column_dtype(field):
    """The dtype a study stores the :class:`ScenarioMetrics` ``field`` in."""
    return np.bool_ if field in FLAGS else np.float64


def divergence(max_error, finite, bound, start_error):
    """Whether a run diverged — the one definition every module uses (a study, the tuner's
    score and its goals): a pose or command was ever non-finite (``finite`` False), or the
    position error ever exceeded ``start_error + bound`` (m), its largest value being
    ``max_error`` (NaN, from a NaN pose, counts as exceeded). The bound is measured from the
    start's own error ``e_pos(0)``: a run that starts 5 m from its goal and converges has
    not diverged under a 2 m bound; one that ends up 2 m further off than it started has."""
    return ~finite | ~(max_error <= start_error + bound)


def diverged(rollout, reference, bound):
    """Whether the run went ``bound`` (m) beyond its start's position error, or non-finite,
    anywhere (:func:`divergence`)."""
    return _diverged(rollout, errors(rollout, reference).position, bound)


def _diverged(rollout, position, bound):
    finite = jnp.all(jnp.isfinite(rollout.q)) & jnp.all(jnp.isfinite(rollout.u))
    return divergence(jnp.max(position), finite, bound, position[0])


def tail_count(n, alpha):
    """How many of ``n`` values the CVaR at level ``alpha`` averages: ``⌈(1 − alpha) n⌉``,
    at least one and at most ``n`` (≥ 1) — the one convention. A traced count gives a JAX
    float."""
    if isinstance(n, (int, np.integer)):
        return max(1, min(int(n), math.ceil((1.0 - alpha) * n - 1e-9)))
    return jnp.maximum(1.0, jnp.minimum(n, jnp.ceil((1.0 - alpha) * n - 1e-9)))


def tail_mean(source, k, threshold):
    """The mean of the ``k`` largest values of ``source`` (a function returning an iterator
    of float64 blocks; called once, twice when their sum overflows), ``threshold`` being the
    ``k``-th largest: the values above it and as many copies of it as complete ``k``, summed
    exactly (``math.fsum``) and divided by ``k`` once — the same, bit for bit, however the
    values are cut into blocks. As the mean of ``np.sort(values)[-k:]`` (NaN sorts last):
    NaN when one of them is NaN or they hold both infinities, ``±inf`` when they hold one."""
    if math.isnan(threshold):
        return math.nan
    seen = {"above": 0, "nan": False, "inf": False}

    def terms(scale):
        seen["above"] = 0
        for block in source():
            above = block[~(block <= threshold)]  # (NaN included)
            seen["above"] += above.size
            regular = np.isfinite(above)
            seen["nan"] |= bool(np.isnan(above).any())
            seen["inf"] |= bool((above == math.inf).any())
            yield from (above[regular] * scale).tolist()
        copies = k - seen["above"]  # ≥ 1; their sum exactly, as powers of two times threshold
        if math.isfinite(threshold):
            yield from (
                threshold * scale * 2.0**i for i in range(copies.bit_length()) if copies >> i & 1
            )

    def exact(scale):
        try:
            return math.fsum(terms(scale))
        except OverflowError:
            return math.inf

    total, scale = exact(1.0), 1.0
    if math.isinf(total):  # finite values whose sum is not: summed scaled down (exactly)
        total, scale = exact(2.0**-64), 2.0**-64
    if seen["nan"] or (seen["inf"] and threshold == -math.inf):
        return math.nan
    if seen["inf"] or math.isinf(threshold):
        return math.inf if seen["inf"] else threshold
    return total / k / scale


def cvar(values, alpha=0.95, where=None):
    """Conditional value at risk ``CVaR_α``: the mean of the worst (largest)
    ``⌈(1−α) n⌉`` (:func:`tail_count`) of the ``n`` values along the last axis — the one
    definition every module uses.

    ``where`` (JAX, may be traced): only the values where it is True count, ``n`` being
    their number (0 when there is none). A NumPy array in gives a float (an array of them
    for several rows), computed exactly in float64 on the host by :func:`tail_mean`, as the
    block-wise summaries of :mod:`diffwmr.montecarlo` are (NaN when a value is NaN or none
    is there); a JAX array in gives a JAX array (differentiable).
    """
    if where is None and not isinstance(values, jax.Array):
        out = np.apply_along_axis(_host_cvar, -1, np.asarray(values, float), alpha)
        return float(out) if out.ndim == 0 else out
    values = jnp.asarray(values)
    if where is None:
        k = tail_count(values.shape[-1], alpha)
        return jnp.mean(jax.lax.top_k(values, k)[0], axis=-1)
    count = jnp.sum(where, axis=-1)
    k = tail_count(count, alpha)
    # those left out sort below every value, -inf too; NaN sorts first, as in top_k
    worst_first = jnp.flip(jnp.sort(jnp.where(where, values, -jnp.inf), axis=-1), axis=-1)
    taken = jnp.arange(values.shape[-1]) < k[..., None]
    total = jnp.sum(jnp.where(taken, worst_first, 0.0), axis=-1)
    return jnp.where(count > 0, total / k, 0.0)


def _host_cvar(values, alpha):
    n = values.size
    if n == 0:
        return math.nan
    k = tail_count(n, alpha)
    return tail_mean(lambda: iter([values]), k, float(np.partition(values, n - k)[n - k]))


def scenario_metrics(rollout, reference, criteria=None):
    """Tracking errors, settling and saturation time, success and divergence of one run.

    Args:
        rollout: an unbatched :class:`~diffwmr.Rollout`.
        reference: the reference it tracked.
        criteria: :class:`Criteria` (default: ``Criteria()``).
    Returns:
        :class:`ScenarioMetrics`; ``success`` is False for every diverged run.
    """
    criteria = Criteria() if criteria is None else criteria
    e = errors(rollout, reference)
    late = is_late(rollout.t, criteria.settle_time, _dt(rollout))
    inside = e.position <= criteria.tolerance
    if criteria.judges_heading:
        inside = inside & (jnp.abs(e.heading) <= criteria.heading_tolerance)
    gone = _diverged(rollout, e.position, criteria.bound)
    if criteria.u_max is None:
        sat = jnp.zeros((), rollout.u.dtype)
    else:
        sat = saturation_time(rollout, criteria.u_max)
    late_position = jnp.where(late, e.position, 0.0)
    finite = jnp.all(jnp.isfinite(rollout.q)) & jnp.all(jnp.isfinite(rollout.u))
    late_heading = jnp.max(jnp.where(late, jnp.abs(e.heading), 0.0))
    margin = _margin(
        jnp.max(late_position), late_heading, jnp.max(e.position), finite, *criteria_scales(criteria)
    )
    return ScenarioMetrics(
        rms_error=jnp.sqrt(jnp.mean(e.position**2)),
        max_error=jnp.max(e.position),
        late_max_error=jnp.max(late_position),
        late_rms_error=jnp.sqrt(jnp.sum(late_position**2) / jnp.maximum(jnp.sum(late), 1)),
        final_position_error=e.position[-1],
        final_heading_error=jnp.abs(e.heading[-1]),
        settling_time=_settling(e.position, criteria.tolerance, _dt(rollout)),
        saturation_time=sat,
        margin=margin,
        success=~gone & jnp.all(inside | ~late),
        diverged=gone,
    )


_TOTALS = ("ise_position", "final_position", "final_heading", "max_error", "start_error", "finite")
_LATE = ("late_error", "late_heading", "late_rms")


def criteria_scales(criteria):
    """``(tolerance, heading_tolerance or None, bound)`` of ``criteria``: the scales of
    :func:`~diffwmr.running.margin` (the heading ``None`` when it is not judged)."""
    heading = criteria.heading_tolerance if criteria.judges_heading else None
    return criteria.tolerance, heading, criteria.bound


class RunningMetrics(NamedTuple):
    """The accumulator of :class:`ScenarioMetrics` for ``simulate(..., accumulate=...)``:
    the same metrics as :func:`scenario_metrics` of the stored run, reduced inside the scan.
    The errors, the late terms and finiteness come from :class:`Running`; settling,
    saturation and success are folded in here (success: diverged never, and the late
    errors within the tolerances).

    Attributes:
        criteria: :class:`Criteria` (hashable: ``u_max`` a tuple or ``None``).
    """

    criteria: Criteria = Criteria()
    pose = "soa"  # update takes q and u in either layout of diffwmr.layout

    @property
    def _totals(self):
        c = self.criteria
        fields = _TOTALS + _LATE + (("saturation_time",) if c.u_max is not None else ())
        return Running(c.u_max, fields, c.settle_time)

    def init(self, reference, t0, q0):
        position = _sample_errors(reference, t0, q0)[0]
        return {
            "totals": self._totals.init(reference, t0, q0),
            "count": jnp.ones((), position.dtype),  # samples so far (the same for a batch)
            # samples 0 … settled−1 may lie outside the tolerance, none after
            "settled": jnp.where(position <= self.criteria.tolerance, 0, 1),
        }

    def update(self, acc, reference, k, t, q, u):
        position = _sample_errors(reference, t, q)[0]
        return {
            "totals": self._totals.update(acc["totals"], reference, k, t, q, u),
            "count": acc["count"] + 1.0,
            "settled": jnp.where(position <= self.criteria.tolerance, acc["settled"], k + 2),
        }

    def result(self, acc, dt):
        c = self.criteria
        totals = self._totals.result(acc["totals"], dt)
        gone = divergence(totals.max_error, totals.finite, c.bound, totals.start_error)
        inside = totals.late_error <= c.tolerance
        if c.judges_heading:
            inside = inside & (totals.late_heading <= c.heading_tolerance)
        outside_at_end = ~(totals.final_position <= c.tolerance)
        sat = jnp.zeros_like(totals.max_error) if c.u_max is None else totals.saturation_time
        return ScenarioMetrics(
            rms_error=jnp.sqrt(totals.ise_position / (dt * acc["count"])),
            max_error=totals.max_error,
            late_max_error=totals.late_error,
            late_rms_error=totals.late_rms,
            final_position_error=totals.final_position,
            final_heading_error=totals.final_heading,
            settling_time=jnp.where(outside_at_end, jnp.inf, acc["settled"] * dt),
            saturation_time=sat,
            margin=_margin(
                totals.late_error,
                totals.late_heading,
                totals.max_error,
                totals.finite,
                *criteria_scales(c),
            ),
            success=~gone & inside,
            diverged=gone,
        )
