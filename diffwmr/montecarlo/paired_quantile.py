"""The paired interval of a difference of quantiles: the 95th-percentile late error of two
gain sets on the same scenarios, ``b − a``, with a paired bootstrap interval (the scenarios
resampled together, so the interval counts what the two sets share). It holds both sets' late
errors in memory (16 bytes a scenario) and resamples them in chunks of ~2²² indices."""

from __future__ import annotations

import numpy as np

RESAMPLES = 400
"""Bootstrap resamples (the interval's ends move by ~1/√400 of their spread between seeds)."""


def late_errors(result):
    """Every scenario's largest late position error (m), ``inf`` for a diverged run."""
    late = np.asarray(result.metrics["late_max_error"], dtype=float)
    return np.where(np.asarray(result.diverged, dtype=bool), np.inf, late)


def _quantile(x, q, axis=-1):
    """The ``q`` order statistic (``inverted_cdf``: a value of the sample, ``inf`` kept)."""
    return np.quantile(x, q, axis=axis, method="inverted_cdf")


def paired_quantile_difference(a, b, q=0.95, confidence=0.95, resamples=RESAMPLES, seed=0):
    """``{"difference", "ci"}``: ``b``'s ``q``-quantile of the late error minus ``a``'s
    (:class:`~diffwmr.montecarlo.Result` s of the same scenarios), and the percentile
    interval of its paired bootstrap; ``None`` entries where both quantiles are infinite
    (diverged runs) so that no difference exists."""
    x, y = late_errors(a), late_errors(b)
    n = x.size
    rng = np.random.default_rng(seed)
    diffs = []
    chunk = max(1, (1 << 22) // n)
    for start in range(0, resamples, chunk):  # (chunk, n) indices at a time
        idx = rng.integers(0, n, size=(min(chunk, resamples - start), n))
        with np.errstate(invalid="ignore"):
            diffs.append(_quantile(y[idx], q) - _quantile(x[idx], q))
    diffs = np.concatenate(diffs)
    with np.errstate(invalid="ignore"):
        point = float(_quantile(y, q) - _quantile(x, q))
    finite = lambda v: float(v) if np.isfinite(v) else None  # strict JSON: null, never inf
    if np.isnan(diffs).any():
        return {"difference": finite(point), "ci": [None, None]}
    tail = (1 - confidence) / 2
    lo, hi = np.quantile(diffs, [tail, 1 - tail])
    return {"difference": finite(point), "ci": [finite(lo), finite(hi)]}
