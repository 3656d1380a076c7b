"""System identification: fit the plant (wheel radii, track width or wheelbase and steering,
actuator lag and delay, the windows' start poses) to a robot's logged runs.

Every log is cut into windows (:mod:`.windows`: at frame jumps, and every ``window`` s),
each replayed open-loop from its own start pose (:mod:`.openloop`): its commands, held from
their own times and delayed by the input delay in seconds (continuous: a fractional sample),
pass through the actuator's first-order lag — by default the lag's exact continuous-time
response, so ``tau`` is the physical time constant — and drive the identified plant
(:func:`diffwmr.identified.plant`), integrated by RK4 over ``substeps`` sub-steps of each
(possibly uneven) sample interval. The estimate minimises the Huber loss of the weighted
pose residuals (heading wrapped) of all windows at once — padded to one length and masked,
vmapped — by Levenberg–Marquardt on ``jacfwd`` Jacobians (:mod:`.solver`: the start poses
eliminated block by block), from a small grid of starts over ``tau``, the track width and
every whole sample of delay (screened on the first windows, the best then fitted on all).
Each channel's noise σ (position, heading) is estimated robustly from the first pass's
residuals and the fit repeated with those weights; σ of the shared parameters is the
Laplace approximation ``cov = s² (J̃ᵀJ̃)⁻¹`` of the profiled Jacobian (the poses projected
out), beside the sandwich σ that holds under misfit; the residuals are tested for
whiteness and for correlation with the commands, pooled and per window, and where they
fail the larger σ is reported, with a warning (:mod:`.residuals`); :mod:`.diagnose` adds
the explained motion, a nominal moved far, saturation. A fit that does not reproduce the
logs, or whose delay sits at its search bound, is a failure (:attr:`Fit.failures`).

Command scales per channel (slip): a differential drive's per-wheel scales are its effective
rolling radii ``r_right``, ``r_left`` (slip included), and a ``(v, ω)`` scale would be the
mean radius and the track width again, so they are not separate parameters (they could not
be told apart); a car's are ``speed_scale`` and ``steer_gain``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from diffwmr import identified
from diffwmr._math import wrap_angle
from diffwmr.bounded import Free, parametrize
from diffwmr.identified import LAGS

from . import diagnose, openloop, residuals, solver, windows
from .logs import COMMANDS, MIN_SAMPLES, POSE, Log  # noqa: F401 - re-exported
from .openloop import replay  # noqa: F401 - re-exported
from .reading import read_log  # noqa: F401 - re-exported

BOUNDS = {  # each parameter's bounds (diffwmr.bounded): positive, or unbounded (None)
    **dict.fromkeys(("r_right", "r_left", "L", "d", "speed_scale", "tau"), Free(lo=0.0)),
    **dict.fromkeys(("steer_gain", "steer_offset", "pose"), None),
}
"""(The delay in seconds, ``delay_s``, is positive: its search bound ``max_delay`` is a
failure to reach, not a wall the fit could stick to.)"""
_FLOOR = 1e-9  # least noise σ used as a weight (m, rad): noiseless logs stay well-posed
SCREEN_SAMPLES = 3000
"""The starts are screened on the first windows up to this many samples (all of a short
log); the best is then fitted on every window."""


def free_names(model, free):
    """The free parameters (validated); ``"pose"``: the windows' start poses."""
    allowed = identified.PARAMETERS[model] + ("pose",)
    free = tuple(dict.fromkeys(free))
    unknown = [f for f in free if f not in allowed]
    if unknown or not free:
        raise ValueError(f"free must name some of {list(allowed)} for {model}, got {list(free)}")
    return free


def sample_time(logs):
    """The logs' mean sample time (s): their durations over their intervals (the unit of
    ``params["delay"]``, as :func:`diffwmr.identified.load_model` reads it back)."""
    return sum(float(g.t[-1] - g.t[0]) for g in logs) / sum(len(g.t) - 1 for g in logs)


class Fit(NamedTuple):
    """An identification: ``params`` (every parameter; ``delay`` in samples of
    :func:`sample_time`, fractional), ``std`` (σ of the free ones: the Laplace σ, or where
    the residual tests fail the larger of it and the sandwich σ), ``q0``/``q0_std`` (m, 3)
    each log's initial pose, ``predicted`` (m, n, 3) replayed poses (NaN where no window
    fitted), ``rms_position``/``rms_heading`` and per log, ``sigma`` the noise σ (position
    m, heading rad) used as weights, ``delay_cost`` delay start (samples) → least weighted
    cost, ``lag`` the lag model (:data:`LAGS`), ``std_laplace`` and ``std_hac`` (sandwich,
    over ``hac_bandwidth`` samples) the two σ, ``tests`` the residual tests
    (:func:`.residuals.tests`, pooled over the windows, and ``per_window``; None:
    residuals at the logs' resolution), ``log_noise`` the noise σ the logs show,
    ``warnings`` and ``failures`` in plain words, ``extra``: model.json's further entries
    (``delay_s``, ``delay_s_std``, ``sample_time``, ``windows``, ``explained_motion``)."""

    model: str
    nominal: Any
    free: tuple
    params: dict
    std: dict
    q0: Any
    q0_std: Any
    predicted: Any
    rms_position: float
    rms_heading: float
    rms_per_log: list
    sigma: tuple
    delay_cost: dict
    lag: str
    std_laplace: dict
    std_hac: dict
    hac_bandwidth: float
    tests: Any
    log_noise: tuple
    warnings: list
    failures: list
    extra: dict = {}


def _residual(model, shared, pose, series, fixed, weights, nominal, substeps, lag):
    """Huber residuals (k,) of one window (weighted, masked) and its replayed poses."""
    q, t, mask, frozen, t_cmd, u_cmd = series
    values = {**fixed, **shared}
    physical = {k: v for k, v in values.items() if k != "delay_s"}
    plant, actuator = identified.plant(model, physical, nominal)
    inputs = openloop.delayed_inputs(t, t_cmd, u_cmd, values["delay_s"], substeps)
    predicted = openloop.replay_inputs(plant, actuator.tau, pose, inputs, jnp.diff(t), frozen, lag)
    error = jnp.concatenate(
        [predicted[:, :2] - q[:, :2], wrap_angle(predicted[:, 2:] - q[:, 2:])], axis=-1
    )
    weighted = error * mask[:, None] / jnp.asarray(weights)
    return jnp.ravel(solver.huber(weighted)), predicted


class _Program(NamedTuple):
    shared: Any
    param: Any
    solve: Any
    evaluate: Any


@functools.lru_cache(maxsize=16)
def _program(model, names, pose_free, substeps, iterations, lag):
    """The jitted steps of :func:`fit` for one problem structure (shared between fits)."""
    shared = NamedTuple("Shared", [(f, Any) for f in names])
    bounds = {f: Free(lo=0.0) if f == "delay_s" else BOUNDS[f] for f in names}
    param = parametrize(shared(*(np.zeros(()) for _ in names)), bounds)

    def residual(values, pose, series, weights, nominal, fixed):
        args = (fixed, weights, nominal, substeps, lag)
        return _residual(model, values._asdict(), pose, series, *args)

    def one(theta, pose, weights, nominal, fixed, series, held):
        res = lambda th, pw, sw: residual(param.gains(th), pw, sw, weights, nominal, fixed)[0]
        args = (res, theta, pose, series, iterations, pose_free, held)
        return solver.levenberg_marquardt(*args)

    def evaluate(theta, pose, weights, nominal, fixed, series):
        """The shared values, replayed poses and the per-window Jacobians of the residuals
        with respect to the values (not ``theta``) and the poses."""
        values = param.gains(theta)
        flat, unravel = ravel_pytree(values)
        res = lambda x, pw, sw: residual(unravel(x), pw, sw, weights, nominal, fixed)[0]
        js, jp, r = solver.jacobians(res, flat, pose, series, pose_free)
        replayed = jax.vmap(lambda pw, sw: residual(values, pw, sw, weights, nominal, fixed)[1])
        return values, replayed(pose, series), js, jp, r

    starts = jax.vmap(one, (0, 0, None, None, None, None, None))
    return _Program(shared, param, jax.jit(starts), jax.jit(evaluate))


def fit(
    logs,
    model="diff_drive",
    nominal=None,
    free=None,
    max_delay=5,
    substeps=4,
    iterations=30,
    starts=None,
    known=None,
    lag="continuous",
    window=windows.DEFAULT_WINDOW,
    wheel_speed_max=None,
):
    """Identify the plant from ``logs`` (:class:`Log`, e.g. from :func:`read_log`).

    Args:
        model: ``"diff_drive"`` or ``"ackermann"``; nominal: its nominal model (the one the
            commands were computed with; default ``DiffDrive()``/``Ackermann()``).
        free: the parameters to fit (default: all of :data:`identified.PARAMETERS` and
            ``"pose"``); the others keep their nominal values (``tau = 0``, ``delay = 0``).
        max_delay: the delay (s, continuous) is searched over ``0 … max_delay`` samples of
            :func:`sample_time`, from a start at every whole sample.
        substeps: RK4 sub-steps per sample interval.
        iterations: Levenberg–Marquardt iterations per pass.
        starts: list of ``{name: value}`` start points (default: a grid over ``tau`` and
            ``L``/``d``).
        known: ``{name: value}`` of fixed parameters other than nominal (e.g. a measured
            ``tau``; ``delay`` in samples); ``"pose"``: (W, 3) known start poses of the
            windows (default: their first samples).
        lag: the lag model of the replay (:data:`LAGS`).
        window: the windows' length (s; :mod:`.windows`), None: one window a log.
        wheel_speed_max: the wheels' top speed (rad/s), if known: commands beyond it are
            reported (:mod:`.diagnose`) and it is kept in ``extra``.

    Raises:
        ValueError: bad arguments, a log that interleaves pose sources, or free parameters
        these logs cannot tell apart.
    """
    if not logs:
        raise ValueError("fit needs at least one log")
    if lag not in LAGS:
        raise ValueError(f"lag must be one of {LAGS}, got {lag!r}")
    if window is not None and not (isinstance(window, (int, float)) and window > 0):
        raise ValueError(f"window must be a duration > 0 (s) or None, got {window!r}")
    nominal = identified.nominal_model(model, {}) if nominal is None else nominal
    free = free_names(model, identified.PARAMETERS[model] + ("pose",) if free is None else free)
    if not (isinstance(max_delay, int) and max_delay >= 0):
        raise ValueError(f"max_delay must be an integer ≥ 0 (steps), got {max_delay!r}")
    known = dict(known or {})
    unknown = sorted(set(known) - set(identified.PARAMETERS[model]) - {"pose"})
    if unknown:
        raise ValueError(f"known names no parameters {unknown} of {model}")
    if not [f for f in free if f not in ("delay", "pose")]:
        raise ValueError("free must name a continuous parameter besides delay")
    ts = sample_time(logs)
    noise = [residuals.log_noise([g]) for g in logs]
    for g, sd in zip(logs, noise):
        windows.check_single_source(f"log {g.name}", g, sd, model)
    spans = [
        (i, a, b) for i, g in enumerate(logs) for a, b in windows.spans(g, noise[i], model, window)
    ]
    if not spans:
        raise ValueError(f"no piece of {MIN_SAMPLES} samples between the logs' frame jumps")
    searched = "delay" in free and max_delay > 0
    max_delay_s = (max_delay if searched else float(known.get("delay", 0))) * ts
    data = windows.batch(logs, spans, ts, max_delay_s + windows.WARMUP)
    series = (data.q, data.t, data.mask, data.frozen, data.t_cmd, data.u_cmd)
    dtype = data.q.dtype
    fixed = {**identified.defaults(model, nominal), **known}
    fixed["delay_s"] = float(fixed.pop("delay")) * ts
    pose0 = jnp.asarray(fixed.pop("pose", data.q[:, 0]), dtype)
    fixed = {k: jnp.asarray(v, dtype) for k, v in fixed.items()}
    names = tuple(f for f in identified.PARAMETERS[model] if f in free and f != "delay")
    names += ("delay_s",) if searched else ()
    pose_free = "pose" in free
    prog = _program(model, names, pose_free, substeps, iterations, lag)
    size = "L" if model == "diff_drive" else "d"
    grid = starts or [
        {"tau": tau, size: scale * float(fixed[size])}
        for tau in (0.03, 0.3)
        for scale in (0.95, 1.05)
    ]
    grid = list({tuple((k, float(v)) for k, v in s.items() if k in names): None for s in grid})
    delays = np.arange(max_delay + 1) if searched else np.zeros(1)
    inside = np.clip(delays, 0.25, max_delay - 0.25) * ts  # starts off the bounds
    points = [
        {**{f: fixed[f] for f in names}, **dict(s), **({"delay_s": d} if searched else {})}
        for d in inside
        for s in grid
    ]
    thetas = jax.vmap(prog.param.theta)(
        prog.shared(*(jnp.stack([jnp.asarray(p[f], dtype) for p in points]) for f in names))
    )
    lengths = np.cumsum(np.asarray(data.mask).sum(1))
    screen = max(1, int(np.searchsorted(lengths, SCREEN_SAMPLES, side="right")))
    part = lambda x: jax.tree_util.tree_map(lambda a: a[:screen], x)
    poses = jnp.broadcast_to(pose0[:screen], (len(points), screen, 3))
    weights = jnp.full(3, 0.01, dtype)  # first pass: 1 cm ≙ 0.01 rad
    delay = np.asarray([f == "delay_s" for f in names])  # θ: one entry per name
    for held in (delay, ~delay & delay):  # then weights from the first pass's noise σ
        args = (weights, nominal, fixed, part(series), held)
        thetas, poses, cost = prog.solve(thetas, poses, *args)
        best = _best(cost)
        args = (weights, nominal, fixed, part(series))
        _, predicted, *_ = prog.evaluate(thetas[best], poses[best], *args)
        sigma = _noise(predicted, part(series))
        weights = jnp.asarray([sigma[0], sigma[0], sigma[1]], dtype)
    delay_cost = {}
    for d, c in zip(np.repeat(delays, len(grid)), np.asarray(cost)):
        delay_cost[int(d)] = min(float(c), delay_cost.get(int(d), np.inf))
    theta, pose = thetas[best], jnp.concatenate([poses[best], pose0[screen:]])
    if screen < len(spans):  # the best start, on every window
        args = (weights, nominal, fixed, series, ~delay & delay)
        theta, pose, cost = prog.solve(theta[None], pose[None], *args)
        theta, pose = theta[0], pose[0]
    values, predicted, js, jp, r = prog.evaluate(theta, pose, weights, nominal, fixed, series)
    sigma = _noise(predicted, series)
    return _assemble(
        logs, model, nominal, free, names, fixed, data, values, pose, predicted, (js, jp), r,
        sigma, delay_cost, lag, ts, max_delay, wheel_speed_max,
    )


def _assemble(
    logs,
    model,
    nominal,
    free,
    names,
    fixed,
    data,
    values,
    pose,
    predicted,
    jac,
    r,
    sigma,
    delay_cost,
    lag,
    ts,
    max_delay,
    wheel_speed_max,
):
    """The :class:`Fit` of the fitted ``values`` and window ``pose`` (σ, tests, warnings)."""
    js, jp = jac
    pose_free = "pose" in free
    predicted, mask = np.asarray(predicted), np.asarray(data.mask, bool)
    err = predicted - np.asarray(data.q)
    err[..., 2] = np.asarray(wrap_angle(err[..., 2]))
    errors = [err[w][mask[w]] for w in range(len(mask))]
    total = _rms(np.concatenate(errors))
    replayed = windows.per_log(predicted, data, logs)
    t_cmd, u_cmd = np.asarray(data.t_cmd), np.asarray(data.u_cmd)
    inputs = []
    for w in range(len(mask)):
        k = np.searchsorted(t_cmd[w], np.asarray(data.t)[w][mask[w]], side="right") - 1
        inputs.append(u_cmd[w][np.maximum(k, 0)])
    at_resolution = all(x <= f for x, f in zip(total, residuals.RESOLUTION))
    names_in = COMMANDS[model][0]
    tested = None if at_resolution else residuals.tests(errors, inputs, names_in)
    if tested is not None and len(errors) > 1:
        tested["per_window"] = [
            {"log": logs[i].name, "t_start": float(logs[i].t[data.index[w][mask[w]][0]]),
             "failed": residuals.tests([errors[w]], [inputs[w]], names_in)["failed"]}
            for w, i in enumerate(data.log)
        ]
    pooled_noise = residuals.log_noise(logs)
    delay = float(values.delay_s) / ts if "delay_s" in names else float(fixed["delay_s"]) / ts
    args = (tested, total, pooled_noise, delay, max_delay, "delay" in free)
    warnings, failures = residuals.assess(*args)
    labels = ["delay" if n == "delay_s" else n for n in names]
    jac_s, b, hpp_inv = solver.profiled(js, jp, pose_free)
    try:
        inverse = residuals.inverse_hessian(jac_s, labels)
    except ValueError as err:
        if not failures:
            raise
        failures.append(str(err))  # a failed fit's own reasons first; σ of the pseudo-inverse
        inverse = np.linalg.pinv(jac_s.T @ jac_s)
    r = np.asarray(r).ravel()
    dof = 3 * float(mask.sum()) - len(names) - (3 * len(mask) if pose_free else 0)
    s2 = float(r @ r) / max(dof, 1.0)
    laplace = s2 * inverse
    hac, bandwidth = residuals.hac_covariance(jac_s, r, inverse, len(mask))
    sd_laplace, sd_hac = np.sqrt(np.diag(laplace)), np.sqrt(np.diag(hac))
    widen = tested is not None and not tested["passed"]
    sd = np.maximum(sd_laplace, sd_hac) if widen else sd_laplace
    scale = lambda n: 1 / ts if n == "delay_s" else 1.0
    named = lambda s: {lab: float(x * scale(n)) for lab, n, x in zip(labels, names, s)}
    params = {k: float(v) for k, v in fixed.items() if k != "delay_s"}
    params.update({n: float(v) for n, v in values._asdict().items() if n != "delay_s"})
    params["delay"] = delay
    pose_cov = s2 * (hpp_inv + b @ inverse @ np.swapaxes(b, 1, 2))
    first = [
        int(np.flatnonzero(data.log == i)[0]) if i in data.log else -1
        for i in range(len(logs))
    ]
    q0 = np.array([np.asarray(pose)[w] if w >= 0 else logs[i].q[0] for i, w in enumerate(first)])
    q0_std = np.array(
        [np.sqrt(np.diag(pose_cov[w])) if w >= 0 and pose_free else np.zeros(3) for w in first]
    )
    fit = Fit(model, nominal, free, params, named(sd), q0, q0_std, _padded(replayed), *total,
              [_rms(_wrapped(p - g.q)) for p, g in zip(replayed, logs)], sigma, delay_cost, lag,
              named(sd_laplace), named(sd_hac), bandwidth, tested, pooled_noise, warnings, failures)
    spans = [(logs[i].name, data.index[w][mask[w]][[0, -1]]) for w, i in enumerate(data.log)]
    extra = {
        "delay_s": delay * ts,
        "delay_s_std": float(sd[names.index("delay_s")]) if "delay_s" in names else None,
        "sample_time": ts,
        "windows": [{"log": n, "first": int(a), "last": int(b)} for n, (a, b) in spans],
    }
    return diagnose.review(fit._replace(extra=extra), logs, data, wheel_speed_max)


def _wrapped(e):
    e = np.array(e, float)
    e[..., 2] = np.asarray(wrap_angle(e[..., 2]))
    return e[np.all(np.isfinite(e), axis=-1)]


def _padded(per_log):
    n = max(len(p) for p in per_log)
    return np.stack([np.concatenate([p, np.full((n - len(p), 3), np.nan)]) for p in per_log])


def _rms(e):
    """RMS position (m) and heading (rad) error of residuals (n, 3)."""
    return float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))), float(
        np.sqrt(np.mean(e[:, 2] ** 2))
    )


def _best(cost):
    flat = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
    index = int(jnp.argmin(flat))
    if not np.isfinite(float(flat[index])):
        raise ValueError("every replay of the logs diverged: check the logs' units and model")
    return index


def _noise(predicted, series):
    """Robust noise σ of the residuals (1.4826 × median absolute residual): position per
    axis (m), heading (rad); isolated outliers do not inflate it."""
    q, mask = np.asarray(series[0]), np.asarray(series[2], bool)
    e = np.asarray(predicted) - q
    pos = np.abs(e[..., :2][mask]).ravel()
    head = np.abs(np.asarray(wrap_angle(e[..., 2]))[mask])
    return tuple(max(1.4826 * float(np.median(x)), _FLOOR) for x in (pos, head))
