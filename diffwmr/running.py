"""A run's totals reduced inside the rollout's scan (:class:`Running`, for
``simulate(..., accumulate=Running(...))``), with no stored ``(steps, batch)`` trajectory,
and the one definition of when a sample is *late* (:func:`is_late`).

Integrals are rectangle sums over the samples ``k = 0 … steps`` times ``dt``, as the
functions of :mod:`diffwmr.metrics` compute them on a stored :class:`~diffwmr.Rollout`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from diffwmr._math import safe_sqrt, wrap_angle
from diffwmr.validation import check_needs, check_subset


def is_late(t, settle_time, dt):
    """Whether a sample at time ``t`` (s) is judged by a success criterion: ``t`` at or
    after ``settle_time`` (s), a time within ``1e-9 dt`` of it (rounding of ``k dt``)
    counting as after — the one definition every metric and criterion uses."""
    return t >= settle_time - 1e-9 * dt


class Totals(NamedTuple):
    """Running totals of one run, accumulated inside the scan by :class:`Running`.

    Attributes:
        ise_position: ``∫ e_pos² dt`` (m²·s); ise_heading: ``∫ e_φ² dt`` (rad²·s).
        itae_position: ``∫ t e_pos dt`` (m·s²); itae_heading: ``∫ t |e_φ| dt`` (rad·s²).
        final_position: ``e_pos(T)`` (m); final_heading: ``|e_φ(T)|`` (rad).
        max_error: largest ``e_pos`` (m); NaN if a pose was NaN.
        start_error: ``e_pos(0)`` (m), the start's own offset, which the divergence bound
            is measured from (:func:`~diffwmr.metrics.divergence`).
        late_error: largest ``e_pos`` from the accumulator's ``settle_time`` on (m), the
            error a success criterion judges (:class:`~diffwmr.metrics.Criteria`).
        late_heading: largest ``|e_φ|`` from ``settle_time`` on (rad).
        late_rms: root-mean-square ``e_pos`` over the samples from ``settle_time`` on (m).
        effort: (2,) ``∫ u_i² dt``; smoothness: (2,) ``Σ Δu_i² / dt``.
        violation: ``∫ Σ max(|u_i| − u_max_i, 0)² dt`` (0 without ``u_max``).
        saturation_time: time a command channel is at ``|u_i| ≥ u_max_i`` (s; needs ``u_max``).
        finite: every pose and command was finite.
        soft_margin: the smooth :func:`margin`: ``−T log Σ exp(−m_i / T)`` over its terms
            ``m_i`` at every sample (:func:`margin_terms`), below the exact margin by at most
            ``T log(number of terms)`` (needs ``margin_scales``).
    """

    ise_position: jax.Array
    ise_heading: jax.Array
    itae_position: jax.Array
    itae_heading: jax.Array
    final_position: jax.Array
    final_heading: jax.Array
    max_error: jax.Array
    start_error: jax.Array
    late_error: jax.Array
    late_heading: jax.Array
    late_rms: jax.Array
    effort: jax.Array
    smoothness: jax.Array
    violation: jax.Array
    saturation_time: jax.Array
    finite: jax.Array
    soft_margin: jax.Array = None


_NOT_JUDGED = 1e6  # a term before the settle time: finite, so the log-sum-exp stays finite


def margin_terms(d2, heading, late, scales):
    """The terms ``m_i`` of a sample whose minimum over the run is its :func:`margin`
    (normalised, ≥ 0 within the criterion): ``(bound − e_pos) / bound`` at every sample, and
    ``(tolerance − e_pos) / tolerance`` and ``(heading_tolerance − |e_φ|) /
    heading_tolerance`` when ``late`` (a large number before). ``scales``: ``(tolerance,
    heading_tolerance or None, bound, T)``."""
    tolerance, heading_tolerance, bound, _ = scales
    position = safe_sqrt(d2)
    terms = [(bound - position) / bound, (tolerance - position) / tolerance]
    if heading_tolerance is not None and heading_tolerance != float("inf"):
        terms.append((heading_tolerance - jnp.abs(heading)) / heading_tolerance)
    return terms[:1] + [jnp.where(late, m, _NOT_JUDGED) for m in terms[1:]]


def margin(late_error, late_heading, max_error, finite, tolerance, heading_tolerance, bound):
    """The robustness margin of a run against the success criterion (book §3.3's tracking
    judged as :class:`~diffwmr.metrics.Criteria` does) — the one definition: the smallest of
    ``(tolerance − e_pos)/tolerance`` and ``(heading_tolerance − |e_φ|)/heading_tolerance``
    from the settle time on (``late_error`` m, ``late_heading`` rad: their largest values)
    and ``(bound − e_pos)/bound`` over the run (``max_error`` m); ``−inf`` for a non-finite
    run. ``≥ 0`` exactly when the run succeeds; ``heading_tolerance`` ``None``/``inf``: not
    judged."""
    value = jnp.minimum((tolerance - late_error) / tolerance, (bound - max_error) / bound)
    if heading_tolerance is not None and heading_tolerance != float("inf"):
        value = jnp.minimum(value, (heading_tolerance - late_heading) / heading_tolerance)
    return jnp.where(finite & ~jnp.isnan(value), value, -jnp.inf)


def _soft_fold(acc, terms, temperature):
    """Fold the terms into the running log-sum-exp ``(peak, Σ exp(z − peak))`` of
    ``z = −m / T`` (stable: no overflow for a diverging run)."""
    peak, total = acc
    for m in terms:
        z = -m / temperature
        new = jnp.maximum(peak, z)
        total = total * jnp.exp(peak - new) + jnp.exp(z - new)
        peak = new
    return peak, total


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
    "start_error": ("first", lambda t, d2, h: safe_sqrt(d2)),
}
# the late terms: (fold, value) of the samples from the settle time on (0 before it)
_LATE_TERMS = {
    "late_error": ("max", lambda d2, h: d2),
    "late_heading": ("max", lambda d2, h: jnp.abs(h)),
    "late_rms": ("sum", lambda d2, h: d2),
}
_FOLDS = {
    "sum": jnp.add,
    "last": lambda old, value: value,
    "first": lambda old, value: old,
    "max": jnp.maximum,
}
_PER_DT = ("smoothness",)  # Σ Δu² / dt; the other sums are rectangle rules (× dt)
_AS_IS = (
    "final_position",
    "final_heading",
    "max_error",
    "start_error",
    "late_error",
    "late_heading",
    "finite",
)
_NEEDS = {"violation": "u_max", "saturation_time": "u_max"} | {
    n: "settle_time" for n in _LATE_TERMS
}
_NEEDS["soft_margin"] = "margin_scales"


def sample_squared_errors(reference, t, q):
    """``(e_pos², e_φ)`` of pose ``q`` against the reference at time ``t`` (m², rad wrapped)."""
    ref = reference.sample(t)
    dx, dy = ref.x - q[0], ref.y - q[1]
    return dx * dx + dy * dy, wrap_angle(ref.phi - q[2])


def sample_errors(reference, t, q):
    """``(e_pos, e_φ)`` of pose ``q`` against the reference at time ``t`` (m, rad)."""
    d2, heading = sample_squared_errors(reference, t, q)
    return safe_sqrt(d2), heading


class Running(NamedTuple):
    """The accumulator of :class:`Totals` for ``simulate(..., accumulate=Running())``.

    Each total costs a pass over the batch every step: ask only for those you need.

    Attributes:
        u_max: ``None`` or (2,) command magnitudes for ``violation`` and ``saturation_time``
            (a hashable tuple; ``inf`` for a channel without a limit).
        fields: the :class:`Totals` to accumulate (default: all those whose setting is given:
            ``violation``, ``saturation_time`` need ``u_max``, the late terms
            ``settle_time``); the others are ``None``.
        settle_time: the time (s) from which the late terms count (:func:`is_late`).
        margin_scales: ``(tolerance, heading_tolerance or None, bound, temperature T)`` of
            the ``soft_margin`` (m, rad, m, normalised); it needs ``settle_time`` too.
    """

    u_max: tuple | None = None
    fields: tuple | None = None
    settle_time: float | None = None
    margin_scales: tuple | None = None

    # The accumulator: a dict of scalars, each command channel apart (diffwmr._xla's rule).
    pose = "soa"  # update takes q and u in either layout of diffwmr.layout

    def init(self, reference, t0, q0):
        check_subset("fields", self.fields or (), Totals._fields)
        for name, setting in _NEEDS.items():
            check_needs(
                f"the {name} total", setting, name not in self or getattr(self, setting) is not None
            )
        d2, heading = sample_squared_errors(reference, t0, q0)
        zero = jnp.zeros_like(d2)
        acc = {n: f(t0, d2, heading) for n, (_, f) in _POSE_TERMS.items() if n in self}
        acc.update({n: (zero, zero) for n in ("effort", "smoothness") if n in self})
        acc.update({n: zero for n in ("violation", "saturation_time") if n in self})
        if "finite" in self:
            acc["finite"] = jnp.all(jnp.isfinite(q0))
        if "smoothness" in self:
            acc["u_prev"] = (zero, zero)
        if any(n in self for n in _LATE_TERMS):
            late = is_late(t0, self.settle_time, 0.0)
            for name, (_, f) in _LATE_TERMS.items():
                if name in self:
                    acc[name] = jnp.where(late, f(d2, heading), zero)
            acc["late_count"] = jnp.where(late, 1.0, 0.0).astype(zero.dtype)
        if "soft_margin" in self:
            late = is_late(t0, self.settle_time, 0.0)
            first, *rest = margin_terms(d2, heading, late, self.margin_scales)
            start = (-first / self.margin_scales[3], jnp.ones_like(d2))
            acc["soft_margin"] = _soft_fold(start, rest, self.margin_scales[3])
        return acc

    def __contains__(self, name):
        if self.fields is None:
            return name not in _NEEDS or getattr(self, _NEEDS[name]) is not None
        return name in self.fields

    def update(self, acc, reference, k, t, q, u):
        d2, heading = sample_squared_errors(reference, t, q)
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
        if "saturation_time" in self:
            hit = (jnp.abs(u[0]) >= self.u_max[0] * (1.0 - 1e-9)) | (
                jnp.abs(u[1]) >= self.u_max[1] * (1.0 - 1e-9)
            )
            new["saturation_time"] = acc["saturation_time"] + hit
        if "finite" in self:
            finite = jnp.isfinite(q[0]) & jnp.isfinite(q[1]) & jnp.isfinite(q[2])
            finite = finite & jnp.isfinite(u[0]) & jnp.isfinite(u[1])
            new["finite"] = acc["finite"] & finite
        if "late_count" in acc:
            late = is_late(t, self.settle_time, t / (k + 1).astype(t.dtype))  # t = (k + 1) dt
            for name, (fold, f) in _LATE_TERMS.items():
                if name in self:
                    value = jnp.where(late, f(d2, heading), 0.0)
                    new[name] = _FOLDS[fold](acc[name], value)
            new["late_count"] = acc["late_count"] + late
        if "soft_margin" in self:
            late = is_late(t, self.settle_time, t / (k + 1).astype(t.dtype))
            terms = margin_terms(d2, heading, late, self.margin_scales)
            new["soft_margin"] = _soft_fold(acc["soft_margin"], terms, self.margin_scales[3])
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
            if name == "soft_margin":
                peak, total = value
                return -self.margin_scales[3] * (peak + jnp.log(total))
            if name == "late_rms":
                return safe_sqrt(value / jnp.maximum(acc["late_count"], 1.0))
            if name in _AS_IS:
                return value
            return value / dt if name in _PER_DT else value * dt

        return Totals(*(total(name) for name in Totals._fields))
