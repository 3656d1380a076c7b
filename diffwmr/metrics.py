"""Costs on one :class:`~diffwmr.Rollout` against its reference (vmap for batches), and the
same quantities reduced inside the rollout's scan (:class:`Running`, :class:`RunningMetrics`
for ``simulate(..., accumulate=...)``), which large batches should prefer.

Integrals are rectangle sums over the samples ``k = 0 … steps`` times ``dt``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr._math import safe_sqrt, wrap_angle
from diffwmr.validation import check_option_nonnegative, check_option_positive


class Errors(NamedTuple):
    """Errors at every sample: ``position`` (steps+1,) m, ``heading`` (steps+1,) rad."""

    position: jax.Array
    heading: jax.Array


@jax.jit  # one program, not op by op, for a stored rollout (``reference``: a pytree)
def errors(rollout, reference):
    """Position distance and wrapped heading error to ``reference.sample(t)`` at every sample."""
    return Errors(*jax.vmap(lambda t, q: _sample_errors(reference, t, q))(rollout.t, rollout.q))


class Totals(NamedTuple):
    """Running totals of one run, accumulated inside the scan by :class:`Running`.

    The same rectangle sums as the functions below on a stored :class:`~diffwmr.Rollout`.

    Attributes:
        ise_position: ``∫ e_pos² dt`` (m²·s); ise_heading: ``∫ e_φ² dt`` (rad²·s).
        itae_position: ``∫ t e_pos dt`` (m·s²); itae_heading: ``∫ t |e_φ| dt`` (rad·s²).
        final_position: ``e_pos(T)`` (m); final_heading: ``|e_φ(T)|`` (rad).
        max_error: largest ``e_pos`` (m); NaN if a pose was NaN.
        late_error: largest ``e_pos`` from the accumulator's ``settle_time`` on (m), the
            error a success criterion judges (:class:`Criteria`).
        effort: (2,) ``∫ u_i² dt``; smoothness: (2,) ``Σ Δu_i² / dt``.
        violation: ``∫ Σ max(|u_i| − u_max_i, 0)² dt`` (0 without ``u_max``).
        finite: every pose and command was finite.
    """

    ise_position: jax.Array
    ise_heading: jax.Array
    itae_position: jax.Array
    itae_heading: jax.Array
    final_position: jax.Array
    final_heading: jax.Array
    max_error: jax.Array
    late_error: jax.Array
    effort: jax.Array
    smoothness: jax.Array
    violation: jax.Array
    finite: jax.Array


# How each total folds one sample in: the pose terms at every sample k = 0 … steps, from
# the squared position error d2 = e_pos² and the heading error h. The square root is taken
# only by the terms that need it (the largest error: once, at the end).
_POSE_TERMS = {
    "ise_position": ("sum", lambda t, d2, h: d2),
    "ise_heading": ("sum", lambda t, d2, h: h * h),
    "itae_position": ("sum", lambda t, d2, h: t * safe_sqrt(d2)),
    "itae_heading": ("sum", lambda t, d2, h: t * jnp.abs(h)),
    "final_position": ("last", lambda t, d2, h: safe_sqrt(d2)),
    "final_heading": ("last", lambda t, d2, h: jnp.abs(h)),
    "max_error": ("max", lambda t, d2, h: d2),
}
_FOLDS = {"sum": jnp.add, "last": lambda old, value: value, "max": jnp.maximum}
_PER_DT = ("smoothness",)  # Σ Δu² / dt; the other sums are rectangle rules (× dt)
_AS_IS = ("final_position", "final_heading", "max_error", "late_error", "finite")


class Running(NamedTuple):
    """The accumulator of :class:`Totals` for ``simulate(..., accumulate=Running())``.

    Reduces a run inside the scan, with no stored ``(steps, batch)`` trajectory. Each total
    costs a pass over the batch every step: ask only for those you need.

    Attributes:
        u_max: ``None`` or (2,) command magnitudes for ``violation`` (a hashable tuple).
        fields: the :class:`Totals` to accumulate (default: all, ``violation`` only with
            ``u_max``, ``late_error`` only with ``settle_time``); the others are ``None``.
        settle_time: the time (s) from which ``late_error`` counts.
    """

    u_max: tuple | None = None
    fields: tuple | None = None
    settle_time: float | None = None

    # The accumulator: a dict of scalars, each command channel apart (diffwmr._xla's rule).

    def init(self, reference, t0, q0):
        unknown = set(self.fields or ()) - set(Totals._fields)
        if unknown:
            raise ValueError(f"fields must be among {Totals._fields}, got {sorted(unknown)}")
        if "violation" in self and self.u_max is None:
            raise ValueError("the violation total needs u_max (2,), the allowed command magnitudes")
        if "late_error" in self and self.settle_time is None:
            raise ValueError("the late_error total needs settle_time (s)")
        d2, heading = _sample_squared_errors(reference, t0, q0)
        zero = jnp.zeros_like(d2)
        acc = {n: f(t0, d2, heading) for n, (_, f) in _POSE_TERMS.items() if n in self}
        acc.update({n: (zero, zero) for n in ("effort", "smoothness") if n in self})
        if "violation" in self:
            acc["violation"] = zero
        if "finite" in self:
            acc["finite"] = jnp.all(jnp.isfinite(q0))
        if "smoothness" in self:
            acc["u_prev"] = (zero, zero)
        if "late_error" in self:
            acc["late_error"] = jnp.where(t0 >= self.settle_time, d2, zero)
        return acc

    def __contains__(self, name):
        if self.fields is None:
            needs = {"violation": self.u_max, "late_error": self.settle_time}
            return name not in needs or needs[name] is not None
        return name in self.fields

    def update(self, acc, reference, k, t, q, u):
        d2, heading = _sample_squared_errors(reference, t, q)
        u = (u[0], u[1])
        new = {}
        for name, (fold, f) in _POSE_TERMS.items():
            if name in self:  # max is NaN-propagating, like jnp.max over a stored trajectory
                new[name] = _FOLDS[fold](acc[name], f(t, d2, heading))
        if "effort" in self:
            new["effort"] = tuple(e + a * a for e, a in zip(acc["effort"], u))
        if "smoothness" in self:
            du = [jnp.where(k > 0, a - b, 0.0) for a, b in zip(u, acc["u_prev"])]
            new["smoothness"] = tuple(r + d * d for r, d in zip(acc["smoothness"], du))
            new["u_prev"] = u
        if "violation" in self:
            excess = [jnp.maximum(jnp.abs(a) - m, 0.0) for a, m in zip(u, self.u_max)]
            new["violation"] = acc["violation"] + excess[0] ** 2 + excess[1] ** 2
        if "finite" in self:
            finite = jnp.all(jnp.isfinite(q)) & jnp.isfinite(u[0]) & jnp.isfinite(u[1])
            new["finite"] = acc["finite"] & finite
        if "late_error" in self:
            # t counts within rounding of the settle time as late (as Criteria judges it)
            late = t >= self.settle_time - 1e-9 * t / (k + 1).astype(t.dtype)
            new["late_error"] = jnp.maximum(acc["late_error"], jnp.where(late, d2, 0.0))
        return new

    def result(self, acc, dt):
        def total(name):
            if name not in self:
                return None
            value = acc[name]
            if name in ("effort", "smoothness"):
                value = jnp.stack(value)
            if name in ("max_error", "late_error"):  # the largest squared error (NaN-propagating)
                value = safe_sqrt(value)
            if name in _AS_IS:
                return value
            return value / dt if name in _PER_DT else value * dt

        return Totals(*(total(name) for name in Totals._fields))


def _sample_squared_errors(reference, t, q):
    """``(e_pos², e_φ)`` of pose ``q`` against the reference at time ``t``."""
    ref = reference.sample(t)
    dx, dy = ref.x - q[0], ref.y - q[1]
    return dx * dx + dy * dy, wrap_angle(ref.phi - q[2])


def _sample_errors(reference, t, q):
    d2, heading = _sample_squared_errors(reference, t, q)
    return safe_sqrt(d2), heading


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

    The defaults mean "the robot converged and stayed there": within 2 cm of the reference
    from 5 s on, and never 2 m off.

    Attributes:
        tolerance: success needs the position error ``≤ tolerance`` (m) …
        settle_time: … at every sample from ``settle_time`` (s) to the end.
        heading_tolerance: if set, also ``|e_φ| ≤ heading_tolerance`` (rad) from then on.
        bound: a run whose position error ever exceeds ``bound`` (m), or whose poses or
            commands are ever non-finite, has diverged; a diverged run is a failure.
        u_max: (2,) saturation levels for :func:`saturation_time`, or ``None`` (not counted).
    """

    tolerance: float = 0.02
    settle_time: float = 5.0
    heading_tolerance: float | None = None
    bound: float = 2.0
    u_max: tuple | None = None

    def check(self, duration):
        """Raise ValueError (TypeError for a non-number) unless the criteria can be judged
        within a run of ``duration`` seconds: finite positive tolerances and bound, and a
        settle time within the run."""
        check_option_positive("criteria.tolerance", self.tolerance, "m")
        check_option_positive("criteria.bound", self.bound, "m")
        if self.heading_tolerance is not None:
            check_option_positive("criteria.heading_tolerance", self.heading_tolerance, "rad")
        check_option_nonnegative("criteria.settle_time", self.settle_time, "s")
        if self.settle_time > duration + 1e-9:
            raise ValueError(
                f"criteria.settle_time must be at most the run's duration {duration:.6g} s (a "
                f"run cannot be judged after it ends), got {self.settle_time!r}"
            )


class ScenarioMetrics(NamedTuple):
    """The metrics of one run (all scalars; vmap for a batch); see :func:`scenario_metrics`."""

    rms_error: jax.Array
    max_error: jax.Array
    final_position_error: jax.Array
    final_heading_error: jax.Array
    settling_time: jax.Array
    saturation_time: jax.Array
    success: jax.Array
    diverged: jax.Array


def divergence(max_error, finite, bound):
    """Whether a run diverged — the one definition every module uses: a pose or command was
    ever non-finite (``finite`` False), or the position error ever exceeded ``bound`` (m),
    its largest value being ``max_error`` (NaN, from a NaN pose, counts as exceeded)."""
    return ~finite | ~(max_error <= bound)


def diverged(rollout, reference, bound):
    """Whether the run left ``bound`` (position error, m) or went non-finite anywhere."""
    return _diverged(rollout, errors(rollout, reference).position, bound)


def _diverged(rollout, position, bound):
    finite = jnp.all(jnp.isfinite(rollout.q)) & jnp.all(jnp.isfinite(rollout.u))
    return divergence(jnp.max(position), finite, bound)


def tail_count(n, alpha):
    """How many of ``n`` values the CVaR at level ``alpha`` averages: ``⌈(1 − alpha) n⌉``
    (at least one)."""
    return max(1, math.ceil((1.0 - alpha) * n - 1e-9))


def cvar(values, alpha=0.95, where=None):
    """Conditional value at risk ``CVaR_α``: the mean of the worst (largest) ``⌈(1−α) n⌉``
    of the ``n`` values along the last axis — the one definition every module uses.

    ``where`` (JAX, may be traced): only the values where it is True count, ``n`` being
    their number (0 when there is none). A NumPy array in gives a float, computed in
    float64 on the host; a JAX array in gives a JAX array (differentiable).
    """
    if where is None and not isinstance(values, jax.Array):
        values = np.sort(np.asarray(values, float), axis=-1)
        return float(np.mean(values[..., -tail_count(values.shape[-1], alpha) :], axis=-1))
    values = jnp.asarray(values)
    if where is None:
        k = tail_count(values.shape[-1], alpha)
        return jnp.mean(jax.lax.top_k(values, k)[0], axis=-1)
    count = jnp.sum(where, axis=-1)
    k = jnp.maximum(1.0, jnp.ceil((1.0 - alpha) * count - 1e-9))
    lowest = jnp.finfo(values.dtype).min
    worst_first = -jnp.sort(-jnp.where(where, values, lowest), axis=-1)
    taken = jnp.arange(values.shape[-1]) < k[..., None]
    total = jnp.sum(jnp.where(taken, worst_first, 0.0), axis=-1)
    return jnp.where(count > 0, total / k, 0.0)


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
    late = rollout.t >= criteria.settle_time - 1e-9 * _dt(rollout)
    inside = e.position <= criteria.tolerance
    if criteria.heading_tolerance is not None:
        inside = inside & (jnp.abs(e.heading) <= criteria.heading_tolerance)
    gone = _diverged(rollout, e.position, criteria.bound)
    if criteria.u_max is None:
        sat = jnp.zeros((), rollout.u.dtype)
    else:
        sat = saturation_time(rollout, criteria.u_max)
    return ScenarioMetrics(
        rms_error=jnp.sqrt(jnp.mean(e.position**2)),
        max_error=jnp.max(e.position),
        final_position_error=e.position[-1],
        final_heading_error=jnp.abs(e.heading[-1]),
        settling_time=_settling(e.position, criteria.tolerance, _dt(rollout)),
        saturation_time=sat,
        success=~gone & jnp.all(inside | ~late),
        diverged=gone,
    )


_TOTALS = Running(fields=("ise_position", "final_position", "final_heading", "max_error", "finite"))


class RunningMetrics(NamedTuple):
    """The accumulator of :class:`ScenarioMetrics` for ``simulate(..., accumulate=...)``:
    the same metrics as :func:`scenario_metrics` of the stored run, reduced inside the scan.
    The errors and finiteness come from :class:`Running`; settling, saturation and success
    are folded in here.

    Attributes:
        criteria: :class:`Criteria` (hashable: ``u_max`` a tuple or ``None``).
    """

    criteria: Criteria = Criteria()

    def _ok(self, t, q, reference, late):
        """Inside the tolerance, or before the settle time (the success condition)."""
        c = self.criteria
        position, heading = _sample_errors(reference, t, q)
        inside = position <= c.tolerance
        if c.heading_tolerance is not None:
            inside = inside & (jnp.abs(heading) <= c.heading_tolerance)
        return position, inside | ~late

    def init(self, reference, t0, q0):
        c = self.criteria
        position, ok = self._ok(t0, q0, reference, t0 >= c.settle_time)
        return {
            "totals": _TOTALS.init(reference, t0, q0),
            "count": jnp.ones((), position.dtype),  # samples so far (the same for a batch)
            # samples 0 … settled−1 may lie outside the tolerance, none after
            "settled": jnp.where(position <= c.tolerance, 0, 1),
            "saturated": jnp.zeros((), position.dtype),
            "ok": ok,
        }

    def update(self, acc, reference, k, t, q, u):
        c = self.criteria
        late = t >= c.settle_time - 1e-9 * t / (k + 1).astype(t.dtype)
        position, ok = self._ok(t, q, reference, late)
        saturated = acc["saturated"]
        if c.u_max is not None:
            hit = (jnp.abs(u[0]) >= c.u_max[0] * (1.0 - 1e-9)) | (
                jnp.abs(u[1]) >= c.u_max[1] * (1.0 - 1e-9)
            )
            saturated = saturated + hit
        return {
            "totals": _TOTALS.update(acc["totals"], reference, k, t, q, u),
            "count": acc["count"] + 1.0,
            "settled": jnp.where(position <= c.tolerance, acc["settled"], k + 2),
            "saturated": saturated,
            "ok": acc["ok"] & ok,
        }

    def result(self, acc, dt):
        totals = _TOTALS.result(acc["totals"], dt)
        gone = divergence(totals.max_error, totals.finite, self.criteria.bound)
        outside_at_end = ~(totals.final_position <= self.criteria.tolerance)
        return ScenarioMetrics(
            rms_error=jnp.sqrt(totals.ise_position / (dt * acc["count"])),
            max_error=totals.max_error,
            final_position_error=totals.final_position,
            final_heading_error=totals.final_heading,
            settling_time=jnp.where(outside_at_end, jnp.inf, acc["settled"] * dt),
            saturation_time=acc["saturated"] * dt,
            success=~gone & acc["ok"],
            diverged=gone,
        )
