"""Statistics of Monte Carlo results: Wilson intervals, quantile intervals, summaries and the
paired comparison of two gain sets on the same scenarios.

Every statistic is computed from blocks of the per-scenario arrays
(:func:`diffwmr.mapped.blocks`), in memory bounded by a block whatever the number of
scenarios, so that arrays kept on disk are never read whole: counts and sums stream (the
blocks' sums added exactly, ``math.fsum``; a standard deviation takes a second pass over the
deviations from the mean), and order statistics come from a radix selection on the values'
bit patterns (:func:`order_statistics`). The same code serves results in memory and on disk,
and the blocks do not depend on the study's chunks, so a summary is the same, bit for bit,
however its study ran: in memory or on disk, in one go or resumed, in chunks of any size.
"""

from __future__ import annotations

import math
import statistics

import numpy as np

from diffwmr.mapped import blocks
from diffwmr.metrics import METRICS, REVERSED_HEADING, tail_count, tail_mean
from diffwmr.validation import check_range

DIGIT = 16  # bits of the values' keys that one pass of the selection resolves
COLLECT = 1 << 16  # a bucket of at most this many values is read whole and sorted
_SIGN = np.uint64(1 << 63)
_NAN_KEY = np.uint64(2**64 - 1)


def _z(confidence):
    check_range("confidence", confidence, 0.0, 1.0, open_low=True, open_high=True)
    return statistics.NormalDist().inv_cdf(0.5 + confidence / 2)


def wilson(successes, n, confidence=0.95):
    """Wilson score interval ``(lo, hi)`` of a binomial proportion ``successes / n``.

    ``(p̂ + z²/2n ± z √(p̂(1−p̂)/n + z²/4n²)) / (1 + z²/n)`` with ``z`` the normal quantile.
    """
    check_range("n", n, 0, open_low=True)
    z = _z(confidence)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    return lo, 1.0 if successes == n else min(1.0, centre + half)


# ---- streaming building blocks: a "source" is a function returning an iterator of float64
# blocks, called once per pass


def _values(values):
    """The source of the (n,) array ``values``, as float64."""
    return lambda: (np.asarray(block, float) for _, block in blocks(values))


def _finite(values):
    """The source of the finite ``values``."""
    return lambda: (block[np.isfinite(block)] for block in _values(values)())


def _count(flags):
    """How many of the (n,) bool ``flags`` are True."""
    return sum(int(np.count_nonzero(block)) for _, block in blocks(flags))


def _sums(source):
    """``(count, mean, min, max)`` of the values of ``source`` in one pass (``None`` for the
    last three when there is none); the blocks' sums are added exactly."""
    count, sums, lo, hi = 0, [], math.inf, -math.inf
    for block in source():
        if block.size:
            count += block.size
            sums.append(float(np.sum(block)))
            lo, hi = min(lo, float(block.min())), max(hi, float(block.max()))
    if count == 0:
        return 0, None, None, None
    return count, math.fsum(sums) / count, lo, hi


def _std(source, count, mean):
    """The sample standard deviation (``ddof=1``; 0.0 for one value) of the ``count`` values
    of ``source`` whose mean is ``mean``: a pass over the squared deviations."""
    if count < 2:
        return 0.0
    return math.sqrt(math.fsum(float(np.sum((b - mean) ** 2)) for b in source()) / (count - 1))


def _keys(values):
    """uint64 keys of float64 ``values`` that sort as ``np.sort`` sorts them: ``-0.0`` as
    ``0.0``, every NaN last."""
    bits = (values + 0.0).view(np.uint64)
    keys = np.where(bits >= _SIGN, ~bits, bits | _SIGN)
    keys[np.isnan(values)] = _NAN_KEY
    return keys


def _value(key):
    """The float64 of a :func:`_keys` key."""
    bits = np.uint64(key) ^ _SIGN if key >= 1 << 63 else ~np.uint64(key)
    return float(np.asarray(bits).view(np.float64))


def order_statistics(source, count, ranks):
    """``{rank: value}``: the values at the 0-based ``ranks`` of the ``count`` values of
    ``source`` in ascending order (NaN last), exactly, in bounded memory.

    A radix selection on the values' bit patterns (:func:`_keys`): each pass counts, among the
    values sharing a rank's known leading bits (its bucket), the next :data:`DIGIT` bits
    (``np.bincount``), which narrows the bucket, until it holds at most :data:`COLLECT` values;
    those are read and sorted. Ranks that share a bucket share its work; at most four passes.
    """
    # each rank's bucket (its known leading bits, how many, its size) and rank inside it
    pending = {r: (0, 0, count, r) for r in set(ranks)}
    found = {}
    while pending:
        buckets = {(prefix, known): size for prefix, known, size, _ in pending.values()}
        seen = {
            b: [] if size <= COLLECT else np.zeros(1 << DIGIT, np.int64)
            for b, size in buckets.items()
        }
        for block in source():
            keys = _keys(block)
            for (prefix, known), size in buckets.items():
                inside = keys[keys >> np.uint64(64 - known) == prefix] if known else keys
                if size <= COLLECT:
                    seen[prefix, known].append(inside)
                else:
                    digits = (inside >> np.uint64(64 - known - DIGIT)) & np.uint64(2**DIGIT - 1)
                    seen[prefix, known] += np.bincount(digits.astype(np.intp), minlength=1 << DIGIT)
        for r, (prefix, known, size, rank) in list(pending.items()):
            held = seen[prefix, known]  # the bucket's keys, or the counts of its next digits
            del pending[r]
            if size <= COLLECT:
                found[r] = _value(np.sort(np.concatenate(held))[rank])
                continue
            below = np.cumsum(held)
            digit = int(np.searchsorted(below, rank, side="right"))
            rank -= int(below[digit - 1]) if digit else 0
            prefix, known = (prefix << DIGIT) | digit, known + DIGIT
            if known == 64:  # every value in the bucket has this key
                found[r] = _value(prefix)
            else:
                pending[r] = (prefix, known, int(held[digit]), rank)
    return found


def _linear(count, q):
    """Ranks ``(j, k)`` and weight ``γ`` of NumPy's default (linear) ``q`` quantile of
    ``count`` sorted values: virtual index ``h = (count − 1) q``, ``j = ⌊h⌋``, ``k = j + 1``,
    ``γ = h − j`` — the last value twice (and ``γ = h + 1``, as NumPy has it) when ``h``
    reaches the last index."""
    h = (count - 1) * q
    if h >= count - 1:
        return count - 1, count - 1, h + 1
    j = math.floor(h)
    return j, j + 1, h - j


def _lerp(a, b, t):
    """NumPy's linear interpolation between the order statistics ``a`` and ``b``."""
    diff = b - a
    return b - diff * (1 - t) if t >= 0.5 else a + diff * t


def _interpolate(a, b, t):
    """:func:`_lerp` of the order statistics ``a ≤ b``, except beside an infinite one: that
    infinity, where NumPy's formula computes inf − inf = NaN (a diverged scenario's error is
    infinite, and a study with ≥ 5 % of them reported its p95 as NaN)."""
    if not (math.isinf(a) or math.isinf(b)):
        return _lerp(a, b, t)
    if a == b or t == 0:
        return a
    if a == -math.inf:
        return math.nan if b == math.inf else a
    return b


def _quantile_ci(source, count, q, confidence):
    """:func:`quantile_ci` of the ``count`` values of ``source``."""
    if count == 0:
        return math.nan, math.nan, math.nan
    z = _z(confidence)
    half = z * math.sqrt(count * q * (1 - q))
    lo = int(min(max(math.floor(count * q - half), 0), count - 1))
    hi = int(min(max(math.ceil(count * q + half), 0), count - 1))
    j, k, g = _linear(count, q)
    order = order_statistics(source, count, [j, k, lo, hi, count - 1])
    # as np.quantile: NaN when any value is NaN (they sort last)
    estimate = math.nan if math.isnan(order[count - 1]) else _interpolate(order[j], order[k], g)
    return estimate, order[lo], order[hi]


def quantile_ci(values, q, confidence=0.95):
    """The ``q`` quantile of ``values`` and its distribution-free confidence interval
    ``(estimate, lo, hi)``: order statistics at ranks ``n q ∓ z √(n q (1 − q))`` (the normal
    approximation of the binomial count of values below the quantile). The estimate is
    ``np.quantile``'s (linear interpolation; NaN when a value is NaN); NaN when empty."""
    values = np.asarray(values)
    return _quantile_ci(_values(values), values.size, q, confidence)


def describe(values, alpha=0.95):
    """mean, std, p50/p95/p99 (as ``np.percentile``), CVaR_α (the mean of the largest
    :func:`~diffwmr.metrics.tail_count` values, :func:`~diffwmr.metrics.tail_mean`: as
    :func:`~diffwmr.metrics.cvar` of them, bit for bit), min, max of the finite ``values``;
    non-finite ones (diverged runs, never-settled settling times) are counted in
    ``n_nonfinite``."""
    values = np.asarray(values)
    finite = _finite(values)
    count, mean, lo, hi = _sums(finite)
    stats = {"n_nonfinite": values.size - count}
    if count == 0:
        return {k: None for k in ("mean", "std", "p50", "p95", "p99", "cvar", "min", "max")} | stats
    interpolations = [_linear(count, q) for q in (0.5, 0.95, 0.99)]
    k = tail_count(count, alpha)
    ranks = [r for j, j1, _ in interpolations for r in (j, j1)]
    order = order_statistics(finite, count, [*ranks, count - k])
    p50, p95, p99 = (_lerp(order[j], order[j1], g) for j, j1, g in interpolations)
    return {
        "mean": mean,
        "std": _std(finite, count, mean),
        "p50": p50,
        "p95": p95,
        "p99": p99,
        "cvar": tail_mean(finite, k, order[count - k]),
        "min": lo,
        "max": hi,
    } | stats


def failure_indices(success, limit=None):
    """``(indices, count)``: the first ``limit`` (all when None) indices where the (n,) bool
    ``success`` is False, ascending, and how many there are."""
    found, count = [], 0
    for start, block in blocks(success):
        failed = np.flatnonzero(~block)
        if limit is None or count < limit:
            found.append(start + failed)
        count += failed.size
    indices = np.concatenate(found) if found else np.zeros(0, np.int64)
    return indices[:limit], count


def histogram(values, bins):
    """``(counts, edges)`` of the finite ``values`` in ``bins`` equal bins from their min to
    their max (as ``np.histogram``), counted block by block; ``None`` when none is finite."""
    finite = _finite(values)
    count, _, lo, hi = _sums(finite)
    if count == 0:
        return None
    counts = sum(np.histogram(b, bins, (lo, hi))[0] for b in finite())
    return counts, np.histogram_bin_edges(np.zeros(0), bins, (lo, hi))


def _worst_first(result, field):
    """A block source of ``field``, diverged runs counted as infinitely far."""
    return lambda: (
        np.where(d, np.inf, np.asarray(m, float))
        for _, d, m in blocks(result.diverged, result.metrics[field])
    )


def headline(result, confidence=0.95):
    """The numbers a study is judged by, each with its interval where it has one:

    - ``success_rate`` (Wilson interval) and ``n_diverged``;
    - ``p95_late_error`` and ``p99_late_error``: percentiles of the largest position error
      from the settle time on (m; diverged runs count as infinitely far), the headline
      error — what success judges;
    - ``rms_late_error``: the root-mean-square late position error over the regular runs (m);
    - ``settling_p50``, ``settling_p95``: percentiles of the settling time (s; ``inf`` when
      more than that share never settles);
    - ``n_reversed``: regular runs that end tracking in reverse (final ``|e_φ| > π/2``);
    - ``p95_max_error``: the whole run's largest error (kept; it mostly measures the start).
    """
    n = result.n_scenarios
    n_success = _count(result.success)
    out = {"success_rate": n_success / n, "success_ci": list(wilson(n_success, n, confidence))}
    for q in (0.95, 0.99):
        value, lo, hi = _quantile_ci(_worst_first(result, "late_max_error"), n, q, confidence)
        out[f"p{round(q * 100)}_late_error"] = value
        out[f"p{round(q * 100)}_late_error_ci"] = [lo, hi]
    regular = lambda f: (
        np.asarray(m, float)[~d] for _, d, m in blocks(result.diverged, result.metrics[f])
    )
    count, mean_square, _, _ = _sums(lambda: (x * x for x in regular("late_rms_error")))
    out["rms_late_error"] = math.sqrt(mean_square) if count else None
    for q in (0.5, 0.95):
        settle = lambda: (np.where(np.isnan(x), np.inf, x) for x in regular("settling_time"))
        value = _quantile_ci(settle, count, q, confidence)[0] if count else math.nan
        out[f"settling_p{round(q * 100)}"] = value
    out["n_reversed"] = sum(
        int(np.count_nonzero(x > REVERSED_HEADING)) for x in regular("final_heading_error")
    )
    p95, lo, hi = _quantile_ci(_worst_first(result, "max_error"), n, 0.95, confidence)
    return out | {
        "p95_max_error": p95,
        "p95_max_error_ci": [lo, hi],
        "n_diverged": _count(result.diverged),
    }


def format_success(h):
    """A :func:`headline`'s success rate with its interval, ``"95.4% [93.2%, 96.9%]"``."""
    lo, hi = h["success_ci"]
    return f"{h['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]"


def summarize(result, confidence=0.95, alpha=0.95, max_indices=1000):
    """A study's summary (JSON-ready): counts, success rate with its Wilson interval, the
    first ``max_indices`` failure indices, and :func:`describe` of every metric."""
    n_success = _count(result.success)
    failures, n_failures = failure_indices(result.success, max_indices)
    return {
        "n_scenarios": result.n_scenarios,
        "seed": result.seed,
        "success_rate": n_success / result.n_scenarios,
        "success_ci": list(wilson(n_success, result.n_scenarios, confidence)),
        "confidence": confidence,
        "cvar_alpha": alpha,
        "n_failures": n_failures,
        "n_diverged": _count(result.diverged),
        "failure_indices": failures.tolist(),
        "failure_indices_truncated": n_failures > max_indices,
        "criteria": result.criteria._asdict(),
        "metrics": {f: describe(result.metrics[f], alpha) for f in METRICS},
    }


def _paired(diffs, z):
    """Mean of the finite differences of the source ``diffs`` and its normal interval."""
    finite = lambda: (d[np.isfinite(d)] for d in diffs())
    count, mean, _, _ = _sums(finite)
    if count == 0:
        return {"mean": None, "ci": [None, None], "n_pairs": 0}
    half = z * _std(finite, count, mean) / math.sqrt(count) if count > 1 else math.inf
    return {"mean": mean, "ci": [mean - half, mean + half], "n_pairs": count}


def paired_comparison(a, b, confidence=0.95):
    """Compare two :class:`Result` s of the same scenarios (same set-up, spec, seed, n):
    per-scenario differences ``b − a`` with normal confidence intervals of their mean.

    Returns:
        dict with ``a`` and ``b`` (each's :func:`headline`), ``success`` (rates, difference,
        CI, discordant counts), ``p95_late_error`` (the paired bootstrap interval of the
        difference of the 95th percentiles, :mod:`~diffwmr.montecarlo.paired_quantile`) and
        ``metrics`` (metric → mean of a, of b, difference and CI
        over the scenarios finite in both).
    """
    if (a.n_scenarios, a.seed) != (b.n_scenarios, b.seed):
        raise ValueError("a paired comparison needs results of the same scenarios (n, seed)")
    z = _z(confidence)
    flags = lambda: blocks(a.success, b.success)
    success = _paired(lambda: (y.astype(float) - x.astype(float) for _, x, y in flags()), z)
    success |= {
        "rate_a": _count(a.success) / a.n_scenarios,
        "rate_b": _count(b.success) / b.n_scenarios,
        "only_a": sum(int(np.count_nonzero(x & ~y)) for _, x, y in flags()),
        "only_b": sum(int(np.count_nonzero(y & ~x)) for _, x, y in flags()),
    }
    metrics = {}
    for f in METRICS:

        def both(f=f):
            for _, x, y in blocks(a.metrics[f], b.metrics[f]):
                x, y = np.asarray(x, float), np.asarray(y, float)
                kept = np.isfinite(x) & np.isfinite(y)
                yield x[kept], y[kept]

        metrics[f] = {
            "mean_a": _sums(lambda: (x for x, _ in both()))[1],
            "mean_b": _sums(lambda: (y for _, y in both()))[1],
        } | _paired(lambda: (y - x for x, y in both()), z)
    from diffwmr.montecarlo.paired_quantile import paired_quantile_difference

    return {
        "confidence": confidence,
        "a": headline(a, confidence),
        "b": headline(b, confidence),
        "success": success,
        "p95_late_error": paired_quantile_difference(a, b, 0.95, confidence),
        "metrics": metrics,
    }


def significance(lo, hi):
    """``"significant"`` when the interval ``[lo, hi]`` of a difference excludes 0, else
    ``"not significant: the interval spans 0"``."""
    if lo is not None and hi is not None and (lo > 0 or hi < 0):
        return "significant"
    return "not significant: the interval spans 0"


def regressions(comparison, a="the first gains", b="the second gains"):
    """Plain-words sentences, one per headline metric in which ``b`` is worse than ``a``
    in a :func:`paired_comparison` (empty when it is worse in none): a lower success rate,
    a 95th-percentile late error beyond ``a``'s interval, more diverged scenarios."""
    ha, hb = comparison["a"], comparison["b"]
    out = []
    diff = comparison["success"]
    if hb["success_rate"] < ha["success_rate"]:
        lo, hi = diff["ci"]
        out.append(
            f"lower success rate with {b} than with {a}: {hb['success_rate']:.1%} vs "
            f"{ha['success_rate']:.1%} ({significance(*diff['ci'])}: the difference's "
            f"{comparison['confidence']:.0%} interval is [{_pct(lo)}, {_pct(hi)}])"
        )
    if significantly_larger_late_error(comparison):
        out.append(
            f"larger 95th-percentile late error with {b} than with {a}: "
            f"{hb['p95_late_error']:.4g} m vs {ha['p95_late_error']:.4g} m (beyond its interval)"
        )
    if hb["n_diverged"] > ha["n_diverged"]:
        out.append(
            f"more diverged scenarios with {b} than with {a}: {hb['n_diverged']} vs "
            f"{ha['n_diverged']}"
        )
    return out


def significantly_larger_late_error(comparison):
    """Whether ``b``'s 95th-percentile late error lies beyond ``a``'s interval."""
    ha, hb = comparison["a"], comparison["b"]
    return hb["p95_late_error"] > ha["p95_late_error_ci"][1]


def significant_regression(comparison):
    """Whether ``b`` is significantly worse than ``a`` in a headline metric: a success
    difference whose interval lies below 0, a 95th-percentile late error beyond ``a``'s
    interval, or more diverged scenarios."""
    hi = comparison["success"]["ci"][1]
    return (
        (hi is not None and hi < 0)
        or significantly_larger_late_error(comparison)
        or comparison["b"]["n_diverged"] > comparison["a"]["n_diverged"]
    )


def _pct(x):
    return "?" if x is None else f"{x:+.1%}"
