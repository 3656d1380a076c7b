"""Does an identified model fit its logs? Residual tests and a σ that holds under misfit.

- Whiteness: the Ljung–Box statistic ``Q = n (n + 2) Σ_{k=1..h} ρ_k² / (n − k)`` of each
  residual channel (x, y, heading), χ²(h) for white residuals (Ljung & Box 1978).
- Independence of the inputs: the cross-correlations ``ρ_eu(k) = corr(e_{t+k}, u_t)``,
  ``k = 1 … h``, of each residual channel with each command channel;
  ``n ρᵀ T⁻¹ ρ`` is χ²(h) for white residuals, ``T`` the Toeplitz matrix of the input's own
  autocorrelations (Ljung, *System Identification*, 2nd ed. 1999, §16.6).
  Statistics and degrees of freedom add up over logs (independent runs); a test fails
  below the level :data:`LEVEL` / (number of tests) (Bonferroni).
- A noise σ read off the logs alone, without any model: the robust spread of normalised
  third divided differences (white noise's σ; the path's own, of order ``Ts³`` × jerk, are
  small and sparse, and the median ignores them).
- The sandwich covariance ``H⁻¹ S H⁻¹`` (Huber–White) of the least-squares estimate,
  ``H = JᵀJ``, ``S`` the Newey–West (1987) long-run covariance of the scores ``g_t = J_tᵀ r_t``
  over lags (Bartlett weights) with Andrews' (1991) AR(1) plug-in bandwidth; it holds when
  the residuals are correlated in time or with the regressors, where the Laplace
  ``s² H⁻¹`` does not.
"""

from __future__ import annotations

import numpy as np
from scipy.special import gammaincc

LEVEL = 0.01
"""Family-wise false-alarm rate of the residual tests (a correct model warns 1 time in 100)."""
MAX_LAGS = 20
"""Lags ``h`` of the tests (fewer for short logs: at most a fifth of the shortest log)."""
RESOLUTION = (1e-6, 1e-6)
"""Residual rms (m, rad) below which the tests are not run: integration and rounding error."""
SINGULAR = 1e-10
"""Least eigenvalue of the normalised ``JᵀJ`` of identifiable parameters."""
POOR_FIT = 5.0
"""A fit fails when a channel's rms residual exceeds this many times the logs' noise σ."""


def chi2_sf(x, dof):
    """``P(χ²(dof) > x)``, the upper tail of the chi-square distribution."""
    return float(gammaincc(0.5 * dof, 0.5 * x)) if dof > 0 else 1.0


def autocorrelation(e, lags):
    """Sample autocorrelations ``ρ_1 … ρ_lags`` of ``e`` (n,) (mean removed, biased form)."""
    e = np.asarray(e, float) - np.mean(e)
    c0 = e @ e
    if c0 == 0:  # a constant channel: no correlation to measure
        return np.zeros(lags)
    return np.array([e[:-k] @ e[k:] / c0 for k in range(1, lags + 1)])


def ljung_box(e, lags):
    """The Ljung–Box statistic ``n (n + 2) Σ_{k=1..lags} ρ_k² / (n − k)`` of ``e`` (n,)."""
    n = len(e)
    k = np.arange(1, lags + 1)
    return float(n * (n + 2) * np.sum(autocorrelation(e, lags) ** 2 / (n - k)))


def cross_correlation(e, u, lags):
    """``ρ_eu(k) = corr(e_{t+k}, u_t)``, ``k = 1 … lags``, of ``e`` and ``u`` (n,) each."""
    e = np.asarray(e, float) - np.mean(e)
    u = np.asarray(u, float) - np.mean(u)
    scale = np.sqrt((e @ e) * (u @ u))
    if scale == 0:
        return np.zeros(lags)
    return np.array([e[k:] @ u[:-k] / scale for k in range(1, lags + 1)])


def cross_statistic(e, u, lags):
    """``(n ρᵀ T⁻¹ ρ, dof)`` of :func:`cross_correlation`; directions of ``T`` below 10⁻⁶
    of its largest eigenvalue (a very smooth input) are left out, with their degrees of
    freedom. ``(0, 0)``: a constant input, nothing to test."""
    if np.ptp(u) == 0:
        return 0.0, 0
    rho_u = np.r_[1.0, autocorrelation(u, lags - 1)] if lags > 1 else np.ones(1)
    toeplitz = rho_u[np.abs(np.subtract.outer(np.arange(lags), np.arange(lags)))]
    w, v = np.linalg.eigh(toeplitz)
    keep = w > 1e-6 * w[-1]
    z = v[:, keep].T @ cross_correlation(e, u, lags)
    return float(len(e) * np.sum(z**2 / w[keep])), int(np.sum(keep))


def log_noise(logs):
    """Noise σ (position per axis m, heading rad) of logged runs (``t`` (n,), ``q`` (n, 3)
    each; heading unwrapped), read off the logs alone: the robust spread (1.4826 MAD) of
    normalised third divided differences ``Σ c_i q_i / ‖c‖`` of every four consecutive
    samples, ``c_i = 1 / Π_{j≠i} (t_i − t_j)`` (zero on any quadratic path, σ of white
    noise; ``Δ³q / √20`` for even sampling)."""
    d3 = []
    for log in logs:
        t = np.asarray(log.t, float)
        q = np.c_[log.q[:, :2], np.unwrap(log.q[:, 2])]
        window = np.lib.stride_tricks.sliding_window_view(t, 4)
        gaps = window[:, :, None] - window[:, None, :] + np.eye(4)
        c = 1 / np.prod(gaps, axis=2)
        c /= np.linalg.norm(c, axis=1, keepdims=True)
        d3.append(
            np.einsum(
                "wi,wic->wc",
                c,
                np.lib.stride_tricks.sliding_window_view(q, 4, 0).transpose(0, 2, 1),
            )
        )
    d3 = np.concatenate(d3)

    def sigma(x):
        return float(1.4826 * np.median(np.abs(x - np.median(x))))

    return sigma(d3[:, :2].ravel()), sigma(d3[:, 2])


def tests(errors, inputs, input_names):
    """Whiteness and input cross-correlation tests of the residuals ``errors`` (a list of
    (n, 3): x, y m, heading rad, one per log) against the commands ``inputs`` (a list of
    (n, 2), named ``input_names``). Returns a JSON-ready dict: ``lags``, ``level``,
    ``whiteness`` and ``cross_correlation`` (each test's ``statistic``, ``dof``, ``p``),
    ``autocorrelation`` (ρ_1 … ρ_h per channel, pooled over logs), ``failed`` (the names of
    the tests below the Bonferroni level) and ``passed``."""
    lags = max(1, min(MAX_LAGS, min(len(e) for e in errors) // 5))
    channels = ("x", "y", "heading")
    white, cross, acf = {}, {}, {}
    for c, name in enumerate(channels):
        q = sum(ljung_box(e[:, c], lags) for e in errors)
        white[name] = _test(q, lags * len(errors))
        weights = np.array([len(e) for e in errors], float)
        rho = sum(w * autocorrelation(e[:, c], lags) for w, e in zip(weights, errors))
        acf[name] = (rho / weights.sum()).tolist()
        for j, u_name in enumerate(input_names):
            parts = [cross_statistic(e[:, c], u[:, j], lags) for e, u in zip(errors, inputs)]
            cross[f"{name}~{u_name}"] = _test(sum(p[0] for p in parts), sum(p[1] for p in parts))
    every = {**white, **cross}
    threshold = LEVEL / len(every)
    failed = [name for name, t in every.items() if t["p"] < threshold]
    return {
        "lags": lags,
        "level": LEVEL,
        "whiteness": white,
        "cross_correlation": cross,
        "autocorrelation": acf,
        "failed": failed,
        "passed": not failed,
    }


def _test(statistic, dof):
    return {"statistic": float(statistic), "dof": int(dof), "p": chi2_sf(statistic, dof)}


def inverse_hessian(jac, labels):
    """``(JᵀJ)⁻¹`` (the Laplace covariance is ``s²`` times it); ValueError naming the
    parameters the logs cannot tell apart (a near-null direction of the scaled ``JᵀJ``)."""
    h = np.asarray(jac.T @ jac)
    d = np.sqrt(np.diag(h))
    if np.any(d == 0):
        raise ValueError(
            f"the logs do not depend on {[labels[i] for i in np.flatnonzero(d == 0)]}"
            ": fix them (leave them out of free)"
        )
    c = h / np.outer(d, d)
    w, v = np.linalg.eigh(c)
    if w[0] < SINGULAR:
        involved = [labels[i] for i in np.flatnonzero(np.abs(v[:, 0]) > 0.2)]
        raise ValueError(
            f"these logs cannot tell apart the free parameters {involved}: fix "
            "some of them or add runs that excite them"
        )
    return np.linalg.inv(c) / np.outer(d, d)


def hac_covariance(jac, r, inverse, n_logs):
    """The sandwich covariance ``H⁻¹ S H⁻¹ · N/(N − p)`` of the weighted least-squares
    estimate, and its bandwidth (samples).

    ``jac`` (N, p) and ``r`` (N,): the weighted residuals' Jacobian and values, rows ordered
    (log, sample, channel) over ``n_logs`` logs padded to one length with zero rows;
    ``inverse``: ``H⁻¹``. ``S = Σ_logs Σ_|l|<b (1 − |l|/b) Σ_t g_t g_{t−l}ᵀ`` of the scores of
    each sample, ``b`` Andrews' bandwidth ``1.1447 (α n)^{1/3}`` of AR(1) fits to each
    (standardised) score, at most a quarter of a log.
    """
    jac, r = np.asarray(jac), np.asarray(r)
    big_n, p = jac.shape
    g = np.einsum("mncp,mnc->mnp", jac.reshape(n_logs, -1, 3, p), r.reshape(n_logs, -1, 3))
    n = g.shape[1]
    lead, lag = g[:, 1:].reshape(-1, p), g[:, :-1].reshape(-1, p)
    rho = np.einsum("ip,ip->p", lead, lag) / np.maximum(np.einsum("ip,ip->p", lag, lag), 1e-300)
    rho = np.clip(rho, -0.97, 0.97)
    alpha = np.sum(4 * rho**2 / ((1 - rho) ** 6 * (1 + rho) ** 2)) / np.sum(1 / (1 - rho) ** 4)
    bandwidth = float(min(1.1447 * (alpha * n) ** (1 / 3), max(n / 4, 1.0)))
    s = np.tensordot(g, g, ([0, 1], [0, 1]))
    for lag_ in range(1, int(np.ceil(bandwidth))):  # at most 11.7 n^{1/3} (|ρ| ≤ 0.97)
        gamma = np.tensordot(g[:, lag_:], g[:, :-lag_], ([0, 1], [0, 1]))
        s += (1 - lag_ / bandwidth) * (gamma + gamma.T)
    return inverse @ s @ inverse * big_n / max(big_n - p, 1), bandwidth


def assess(tested, rms, noise, delay, max_delay, delay_free):
    """Plain-words ``(warnings, failures)`` of a fit: ``tested`` of :func:`tests` (or None:
    residuals at :data:`RESOLUTION`), ``rms`` (position m, heading rad) of the residuals,
    ``noise`` of :func:`log_noise`, the fitted ``delay`` and its search bound."""
    warnings, failures = [], []
    if tested is not None and not tested["passed"]:
        every = {**tested["whiteness"], **tested["cross_correlation"]}
        worst = min(every.items(), key=lambda kt: kt[1]["p"])
        warnings.append(
            f"the residuals are not white noise (failed: {', '.join(tested['failed'])}; "
            f"{worst[0]} p = {worst[1]['p']:.2g}): the model's structure does not fit these "
            "logs (an unmodelled lag, delay, slip or wheel saturation, or the wrong lag model "
            "--lag). σ (std) "
            "is widened to the sandwich σ, which allows for correlated residuals but not for "
            "the bias a wrong model gives: the estimates may be off by more than any σ"
        )
    expected = (np.sqrt(2) * noise[0], noise[1])
    for what, unit, scale, got, want, floor in zip(
        ("position", "heading"), ("mm", "mrad"), (1e3, 1e3), rms, expected, RESOLUTION
    ):
        if got > floor and got > POOR_FIT * want:
            failures.append(
                f"the rms {what} residual {scale * got:.3g} {unit} is {got / max(want, 1e-300):.3g}"
                f" × the noise the logs show ({scale * want:.3g} {unit}): the model does not "
                "reproduce the logs (check that t is in seconds, the units of the poses and "
                "commands, and the nominal model)"
            )
    if delay_free and max_delay > 0 and delay > max_delay - 0.25:
        failures.append(
            f"the fitted delay {delay:.3g} samples sits at its search bound (max delay "
            f"{max_delay} steps): "
            "the delay is not found; raise --max-delay or check the logs' time stamps"
        )
    return warnings, failures
