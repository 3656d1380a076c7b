"""Honest verdicts at the edges of a paired study: no verdict when neither gain set meets the
criteria, a regression in the tail (p99), differences in percentage points and the paired
interval of the p95 late error (:func:`tuning.report.format_table`, ``diffwmr montecarlo``)."""

from __future__ import annotations

NOTHING_MEETS = 0.01
"""Below this success rate of both gain sets no set meets the criteria: no verdict."""


def nothing_meets(comparison, a_label="book", b_label="tuned"):
    """``"no gain set meets the criteria on these conditions ..."`` when the book's and the
    tuned gains both succeed in under 1 % of the paired study, else ``None``."""
    a, b = comparison["a"]["success_rate"], comparison["b"]["success_rate"]
    if max(a, b) >= NOTHING_MEETS:
        return None
    return (
        f"no gain set meets the criteria on these conditions (success: {a_label} {a:.1%}, "
        f"{b_label} {b:.1%}); check the reference's feasibility and the criteria"
    )


def p99_regression(comparison, b_label="the tuned gains"):
    """A sentence when the tuned gains' 99th-percentile late error lies beyond the book's
    interval (a significant regression in the tail), else ``None``."""
    a, b = comparison["a"], comparison["b"]
    hi = (a.get("p99_late_error_ci") or [None, None])[1]
    if hi is None or not b["p99_late_error"] > hi:
        return None
    return (
        f"larger 99th-percentile late error with {b_label}: {b['p99_late_error']:.4g} m "
        f"vs {a['p99_late_error']:.4g} m (beyond the book's interval, up to {hi:.4g} m)"
    )


def paired_p95(d):
    """``; p95 late error difference +0.0012 m [-0.0004, +0.0027] (paired)`` of a paired
    difference (``""`` without one)."""
    if not d or d["difference"] is None:
        return ""
    lo, hi = ("?" if v is None else f"{v:+.4g}" for v in d["ci"])
    return f"; p95 late error difference {d['difference']:+.4g} m [{lo}, {hi}] (paired)"


def points(x):
    """A difference of rates in percentage points."""
    return "?" if x is None else f"{100 * x:+.2f}"
