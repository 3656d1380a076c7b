"""Statistics of Monte Carlo results: Wilson intervals, quantile intervals, summaries and the
paired comparison of two gain sets on the same scenarios."""

from __future__ import annotations

import math
import statistics

import numpy as np

from diffwmr.metrics import cvar
from diffwmr.montecarlo.study import METRICS


def _z(confidence):
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    return statistics.NormalDist().inv_cdf(0.5 + confidence / 2)


def wilson(successes, n, confidence=0.95):
    """Wilson score interval ``(lo, hi)`` of a binomial proportion ``successes / n``.

    ``(p̂ + z²/2n ± z √(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n)`` with ``z`` the normal quantile.
    """
    if n <= 0:
        raise ValueError(f"n must be > 0, got {n!r}")
    z = _z(confidence)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    return lo, 1.0 if successes == n else min(1.0, centre + half)


def quantile_ci(values, q, confidence=0.95):
    """The ``q`` quantile of ``values`` and its distribution-free confidence interval
    ``(estimate, lo, hi)``: order statistics at ranks ``n q ∓ z √(n q (1 − q))`` (the normal
    approximation of the binomial count of values below the quantile). NaN when empty."""
    values = np.sort(np.asarray(values, float))
    n = values.size
    if n == 0:
        return math.nan, math.nan, math.nan
    z = _z(confidence)
    half = z * math.sqrt(n * q * (1 - q))
    lo = int(min(max(math.floor(n * q - half), 0), n - 1))
    hi = int(min(max(math.ceil(n * q + half), 0), n - 1))
    return _interpolate(values, q), float(values[lo]), float(values[hi])


def _interpolate(ordered, q):
    """numpy's linear-interpolation quantile of the sorted ``ordered`` values, except that
    between two order statistics of which one is infinite it is that infinity (numpy's
    formula computes inf − inf = NaN there: diverged scenarios have an infinite error)."""
    position = q * (ordered.size - 1)
    below, above = float(ordered[math.floor(position)]), float(ordered[math.ceil(position)])
    if not (math.isinf(below) or math.isinf(above)):
        return float(np.quantile(ordered, q))
    if below == above or position == math.floor(position):
        return below
    if below == -math.inf:
        return math.nan if above == math.inf else below
    return above  # +inf


def describe(values, alpha=0.95):
    """mean, std, p50/p95/p99, CVaR_α, min, max of the finite ``values``; non-finite ones
    (diverged runs, never-settled settling times) are counted in ``n_nonfinite``."""
    values = np.asarray(values, float)
    finite = values[np.isfinite(values)]
    stats = {"n_nonfinite": int(values.size - finite.size)}
    if finite.size == 0:
        return {k: None for k in ("mean", "std", "p50", "p95", "p99", "cvar", "min", "max")} | stats
    p50, p95, p99 = np.percentile(finite, [50, 95, 99])
    return {
        "mean": float(finite.mean()),
        "std": float(finite.std(ddof=1)) if finite.size > 1 else 0.0,
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "cvar": cvar(finite, alpha),
        "min": float(finite.min()),
        "max": float(finite.max()),
    } | stats


def headline(result, confidence=0.95):
    """The numbers a study is judged by: success rate with its Wilson interval, the 95th
    percentile of the largest position error with its interval (diverged runs count as
    infinitely far), and the diverged count."""
    n_success = int(result.success.sum())
    worst = np.where(result.diverged, np.inf, result.metrics["max_error"])
    p95, lo, hi = quantile_ci(worst, 0.95, confidence)
    return {
        "success_rate": n_success / result.n_scenarios,
        "success_ci": list(wilson(n_success, result.n_scenarios, confidence)),
        "p95_max_error": p95,
        "p95_max_error_ci": [lo, hi],
        "n_diverged": int(result.diverged.sum()),
    }


def format_success(h):
    """A :func:`headline`'s success rate with its interval, ``"95.4% [93.2%, 96.9%]"``."""
    lo, hi = h["success_ci"]
    return f"{h['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]"


def summarize(result, confidence=0.95, alpha=0.95, max_indices=1000):
    """A study's summary (JSON-ready): counts, success rate with its Wilson interval, the
    first ``max_indices`` failure indices, and :func:`describe` of every metric."""
    n_success = int(result.success.sum())
    failures = result.failures
    return {
        "n_scenarios": result.n_scenarios,
        "seed": result.seed,
        "success_rate": n_success / result.n_scenarios,
        "success_ci": list(wilson(n_success, result.n_scenarios, confidence)),
        "confidence": confidence,
        "cvar_alpha": alpha,
        "n_failures": int(failures.size),
        "n_diverged": int(result.diverged.sum()),
        "failure_indices": failures[:max_indices].tolist(),
        "failure_indices_truncated": bool(failures.size > max_indices),
        "criteria": result.criteria._asdict(),
        "metrics": {f: describe(result.metrics[f], alpha) for f in METRICS},
    }


def _paired(diff, z):
    diff = np.asarray(diff, float)
    diff = diff[np.isfinite(diff)]
    if diff.size == 0:
        return {"mean": None, "ci": [None, None], "n_pairs": 0}
    mean = float(diff.mean())
    half = z * float(diff.std(ddof=1)) / math.sqrt(diff.size) if diff.size > 1 else math.inf
    return {"mean": mean, "ci": [mean - half, mean + half], "n_pairs": int(diff.size)}


def paired_comparison(a, b, confidence=0.95):
    """Compare two :class:`Result` s of the same scenarios (same set-up, spec, seed, n):
    per-scenario differences ``b − a`` with normal confidence intervals of their mean.

    Returns:
        dict with ``a`` and ``b`` (each's :func:`headline`), ``success`` (rates, difference,
        CI, discordant counts) and ``metrics`` (metric → mean of a, of b, difference and CI
        over the scenarios finite in both).
    """
    if (a.n_scenarios, a.seed) != (b.n_scenarios, b.seed):
        raise ValueError("a paired comparison needs results of the same scenarios (n, seed)")
    z = _z(confidence)
    sa, sb = a.success.astype(float), b.success.astype(float)
    success = _paired(sb - sa, z) | {
        "rate_a": float(sa.mean()),
        "rate_b": float(sb.mean()),
        "only_a": int(np.sum(a.success & ~b.success)),
        "only_b": int(np.sum(b.success & ~a.success)),
    }
    metrics = {}
    for f in METRICS:
        both = np.isfinite(a.metrics[f]) & np.isfinite(b.metrics[f])
        metrics[f] = {
            "mean_a": float(a.metrics[f][both].mean()) if both.any() else None,
            "mean_b": float(b.metrics[f][both].mean()) if both.any() else None,
        } | _paired(b.metrics[f][both] - a.metrics[f][both], z)
    return {
        "confidence": confidence,
        "a": headline(a, confidence),
        "b": headline(b, confidence),
        "success": success,
        "metrics": metrics,
    }


def regressions(comparison, a="the first gains", b="the second gains"):
    """Plain-words sentences, one per headline metric in which ``b`` is worse than ``a``
    in a :func:`paired_comparison` (empty when it is worse in none): a lower success rate,
    a 95th-percentile error beyond ``a``'s interval, more diverged scenarios."""
    ha, hb = comparison["a"], comparison["b"]
    out = []
    diff = comparison["success"]
    if hb["success_rate"] < ha["success_rate"]:
        lo, hi = diff["ci"]
        sure = "significantly" if hi is not None and hi < 0 else "not significantly"
        out.append(
            f"lower success rate with {b} than with {a}: {hb['success_rate']:.1%} vs "
            f"{ha['success_rate']:.1%} ({sure}: the difference's "
            f"{comparison['confidence']:.0%} interval is [{_pct(lo)}, {_pct(hi)}])"
        )
    if hb["p95_max_error"] > ha["p95_max_error_ci"][1]:
        out.append(
            f"larger 95th-percentile error with {b} than with {a}: "
            f"{hb['p95_max_error']:.4g} m vs {ha['p95_max_error']:.4g} m (beyond its interval)"
        )
    if hb["n_diverged"] > ha["n_diverged"]:
        out.append(
            f"more diverged scenarios with {b} than with {a}: {hb['n_diverged']} vs "
            f"{ha['n_diverged']}"
        )
    return out


def _pct(x):
    return "?" if x is None else f"{x:+.1%}"
