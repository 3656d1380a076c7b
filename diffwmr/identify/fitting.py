"""System identification: fit the plant (wheel radii, track width or wheelbase and steering,
actuator lag and delay, initial poses) to a robot's logged runs.

Every log is replayed open-loop (:func:`replay`): its commands pass through the actuator's
delay and first-order lag — by default the lag's exact continuous-time response inside each
sample, so ``tau`` is the physical time constant — and drive the identified plant
(:func:`diffwmr.identified.plant`), integrated by RK4 over ``substeps`` sub-steps of each
(possibly uneven) sample interval. The estimate minimises the
weighted squared pose residuals (heading wrapped) of all logs at once — runs padded to one
length with zero-length steps and masked, vmapped — by Levenberg–Marquardt on ``jacfwd``
Jacobians, from a small grid of starts. The integer delay is searched over ``0 … max_delay``
(every candidate fitted, vmapped alongside the starts; the least cost wins). Each channel's
noise σ (position, heading) is estimated from the first fit's residuals and the fit repeated
with those weights; σ of the parameters is the Laplace approximation
``cov = s² (JᵀJ)⁻¹`` at the optimum (``s²`` the residual variance per degree of freedom),
beside the sandwich σ that holds under misfit; the residuals are tested for whiteness and
for correlation with the commands, and where they fail the larger σ is reported, with a
warning (:mod:`diffwmr.identify.residuals`). A fit that does not reproduce the logs, or whose delay
sits at its search bound, is a failure (:attr:`Fit.failures`).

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

from diffwmr import actuators, identified
from diffwmr._math import wrap_angle
from diffwmr.actuators import Delay
from diffwmr.bounded import Free, parametrize
from diffwmr.identified import LAGS
from diffwmr.integrators import rk4

from . import residuals
from .logs import COMMANDS, MIN_SAMPLES, POSE, Log  # noqa: F401 - re-exported
from .reading import read_log  # noqa: F401 - re-exported

BOUNDS = {  # each parameter's bounds (diffwmr.bounded): positive, or unbounded (None)
    **dict.fromkeys(("r_right", "r_left", "L", "d", "speed_scale", "tau"), Free(lo=0.0)),
    **dict.fromkeys(("steer_gain", "steer_offset", "pose"), None),
}
_FLOOR = 1e-9  # least noise σ used as a weight (m, rad): noiseless logs stay well-posed


def replay(model, actuator, q0, u, dt, substeps=4, lag="continuous"):
    """Poses (n+1, 3) of the plant driven open-loop from ``q0`` by the commands ``u`` (n, 2),
    each held over ``dt`` (n,) s (a zero ``dt`` holds the state: padding), from rest.

    The actuator's delay acts once per interval. Its lag ``τ u̇* + u* = u`` (book 3.2.2),
    ``lag`` one of :data:`~diffwmr.identified.LAGS`: ``"continuous"``, its exact response
    inside each interval — for the delayed command ``c`` held over ``[t_k, t_k + h)`` the
    applied command is ``u*(t) = c + (u*_k − c) exp(−(t − t_k)/τ)``, evaluated by each of the
    ``substeps`` RK4 sub-steps at its stage times, so ``τ`` is the physical time constant;
    ``"discrete"``, the simulator's actuator (:func:`diffwmr.actuators.apply`), the filter's
    output updated once per interval and held over it (the ``τ`` it fits to a continuous
    robot is about ``τ + h/2``)."""
    if lag not in LAGS:
        raise ValueError(f"lag must be one of {LAGS}, got {lag!r}")
    if lag == "discrete" or actuator is None or actuator.tau is None:
        return _replay_held(model, actuator, q0, u, dt, substeps)
    if actuator.u_max is not None or actuator.rate_max is not None:
        raise ValueError("the continuous-lag replay models an actuator's delay and lag only")
    tau = jnp.broadcast_to(jnp.asarray(actuator.tau, q0.dtype), (2,))
    active = tau > 0
    rate = jnp.where(active, 1 / jnp.where(active, tau, 1.0), 0.0)  # 1/τ, 0: pass-through
    delay_only = actuator._replace(tau=None)
    state0 = (actuators.init(delay_only, jnp.zeros(2, q0.dtype)), jnp.zeros(2, q0.dtype))

    def step(carry, inputs):
        q, (state, start) = carry
        command, h = inputs
        held, state = actuators.apply(delay_only, state, command, h)
        sub = h / substeps
        half = jnp.where(active, jnp.exp(-0.5 * sub * rate), 0.0)  # decay over half a sub-step
        at = lambda decay: model.limit(held + (start - held) * decay)

        def rk4(_, carry):  # one sub-step; decay: exp(−(s − t_k)/τ) at its start s
            q, decay = carry
            mid, end = decay * half, decay * half * half
            k1 = model.derivative(q, at(decay))
            k2 = model.derivative(q + 0.5 * sub * k1, at(mid))
            k3 = model.derivative(q + 0.5 * sub * k2, at(mid))
            k4 = model.derivative(q + sub * k3, at(end))
            return q + sub / 6 * (k1 + 2 * k2 + 2 * k3 + k4), end

        q, decay = jax.lax.fori_loop(0, substeps, rk4, (q, active.astype(q0.dtype)))
        return (q, (state, held + (start - held) * decay)), q

    _, poses = jax.lax.scan(step, (q0, state0), (u, dt))
    return jnp.concatenate([q0[None], poses])


def _replay_held(model, actuator, q0, u, dt, substeps):
    """:func:`replay` with the actuator's output held over each interval (``"discrete"``)."""
    state0 = actuators.init(actuator, jnp.zeros(2, q0.dtype))

    def step(carry, inputs):
        q, state = carry
        command, h = inputs
        applied, state = actuators.apply(actuator, state, command, h)
        applied = model.limit(applied)
        q = jax.lax.fori_loop(
            0, substeps, lambda _, q: rk4(model.derivative, q, applied, h / substeps), q
        )
        return (q, state), q

    _, poses = jax.lax.scan(step, (q0, state0), (u, dt))
    return jnp.concatenate([q0[None], poses])


class Batch(NamedTuple):
    """Logs padded to one length: ``q`` (m, n, 3), ``u`` (m, n, 2), ``dt`` (m, n−1) with
    zeros past a log's end, ``mask`` (m, n) of its samples."""

    q: Any
    u: Any
    dt: Any
    mask: Any


def batch(logs):
    """Stack ``logs`` into a :class:`Batch`."""
    n = max(len(log.t) for log in logs)

    def pad(x, length):
        return np.concatenate([x, np.repeat(x[-1:], length - len(x), axis=0)])

    q = np.stack([pad(log.q, n) for log in logs])
    u = np.stack([pad(log.u, n) for log in logs])
    dt = np.stack([np.pad(np.diff(log.t), (0, n - len(log.t))) for log in logs])
    mask = np.stack([np.arange(n) < len(log.t) for log in logs])
    return Batch(*(jnp.asarray(x) for x in (q, u[:, :-1], dt)), jnp.asarray(mask, float))


def free_names(model, free):
    """The free parameters (validated); ``"pose"``: the logs' initial poses."""
    allowed = identified.PARAMETERS[model] + ("pose",)
    free = tuple(dict.fromkeys(free))
    unknown = [f for f in free if f not in allowed]
    if unknown or not free:
        raise ValueError(f"free must name some of {list(allowed)} for {model}, got {list(free)}")
    return free


class Fit(NamedTuple):
    """An identification: ``params`` (every parameter), ``std`` (σ of the free ones: the
    Laplace σ, or where the residual tests fail the larger of it and the sandwich σ),
    ``q0``/``q0_std`` (m, 3) initial poses, ``predicted`` (m, n, 3) replayed poses,
    ``rms_position``/``rms_heading`` and per log, ``sigma`` the noise σ (position m,
    heading rad) used as weights, ``delay_cost`` delay → least weighted cost, ``lag`` the
    lag model (:data:`LAGS`), ``std_laplace`` and ``std_hac`` (sandwich, over
    ``hac_bandwidth`` samples) the two σ, ``tests`` the residual tests
    (:func:`.residuals.tests`; None: residuals at the logs' resolution), ``log_noise``
    the noise σ the logs show (:func:`.residuals.log_noise`), ``warnings`` (the
    model's structure does not fit) and ``failures`` (the fit is wrong), in plain words."""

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


def _residuals(model, nominal, data, unknowns, fixed, delay, max_delay, weights, substeps, lag):
    """Weighted residuals (m·n·3,) of the unknowns (a NamedTuple) with delay ``delay``."""
    values = {**fixed, **{k: v for k, v in unknowns._asdict().items() if k != "pose"}}
    values["delay"] = Delay(delay, max_delay)
    plant, actuator = identified.plant(model, values, nominal)
    pose = unknowns.pose if "pose" in unknowns._fields else fixed["pose"]
    predicted = jax.vmap(lambda q0, u, dt: replay(plant, actuator, q0, u, dt, substeps, lag))(
        pose, data.u, data.dt
    )
    error = jnp.concatenate(
        [predicted[..., :2] - data.q[..., :2], wrap_angle(predicted[..., 2:] - data.q[..., 2:])],
        axis=-1,
    )
    weighted = error * data.mask[..., None] / jnp.asarray(weights)
    return jnp.ravel(weighted), predicted


def _levenberg_marquardt(residual, theta, iterations):
    """``iterations`` Levenberg–Marquardt steps (Marquardt's diagonal scaling) from
    ``theta``. Each iteration evaluates the residuals and their ``jacfwd`` Jacobian once, at
    the trial point; a trial whose cost is not lower (or not finite) is refused (λ × 4) and
    the next step taken from the best point (λ / 3 on success)."""

    def step(state, _):
        trial, best, lam, best_cost, best_jac, best_r = state
        jac, r = jax.jacfwd(lambda th: (residual(th),) * 2, has_aux=True)(trial)
        cost = 0.5 * jnp.sum(r * r)
        ok = jnp.isfinite(cost) & jnp.all(jnp.isfinite(jac)) & (cost < best_cost)
        best = jnp.where(ok, trial, best)
        best_cost = jnp.where(ok, cost, best_cost)
        best_jac = jnp.where(ok, jac, best_jac)
        best_r = jnp.where(ok, r, best_r)
        lam = jnp.where(ok, lam / 3, lam * 4)
        h = best_jac.T @ best_jac
        damped = h + lam * jnp.diag(jnp.diag(h) + 1e-30)
        trial = best - jnp.linalg.solve(damped, best_jac.T @ best_r)
        return (trial, best, lam, best_cost, best_jac, best_r), None

    m = jax.eval_shape(residual, theta).shape[0]
    inf = jnp.asarray(jnp.inf, theta.dtype)
    init = (
        theta,
        theta,
        jnp.asarray(1e-3, theta.dtype),
        inf,
        jnp.zeros((m, theta.size), theta.dtype),
        jnp.zeros(m, theta.dtype),
    )
    (_, best, _, cost, _, _), _ = jax.lax.scan(step, init, None, length=iterations)
    return best, cost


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
):
    """Identify the plant from ``logs`` (:class:`Log`, e.g. from :func:`read_log`).

    Args:
        model: ``"diff_drive"`` or ``"ackermann"``; nominal: its nominal model (the one the
            commands were computed with; default ``DiffDrive()``/``Ackermann()``).
        free: the parameters to fit (default: all of :data:`identified.PARAMETERS` and
            ``"pose"``); the others keep their nominal values (``tau = 0``, ``delay = 0``).
        max_delay: the delay is searched over ``0 … max_delay`` steps.
        substeps: RK4 sub-steps per sample interval.
        iterations: Levenberg–Marquardt iterations per pass (two passes).
        starts: list of ``{name: value}`` start points (default: a grid over ``tau`` and
            ``L``/``d``).
        known: ``{name: value}`` of fixed parameters other than nominal (e.g. a measured
            ``tau``); ``"pose"``: (m, 3) known initial poses (default: the first samples).
        lag: the lag model of the replay (:data:`LAGS`).

    Raises:
        ValueError: bad arguments, or free parameters these logs cannot tell apart.
    """
    if not logs:
        raise ValueError("fit needs at least one log")
    if lag not in LAGS:
        raise ValueError(f"lag must be one of {LAGS}, got {lag!r}")
    nominal = identified.nominal_model(model, {}) if nominal is None else nominal
    free = free_names(model, identified.PARAMETERS[model] + ("pose",) if free is None else free)
    if not (isinstance(max_delay, int) and max_delay >= 0):
        raise ValueError(f"max_delay must be an integer ≥ 0 (steps), got {max_delay!r}")
    known = dict(known or {})
    unknown = sorted(set(known) - set(identified.PARAMETERS[model]) - {"pose"})
    if unknown:
        raise ValueError(f"known names no parameters {unknown} of {model}")
    continuous = [f for f in free if f != "delay"]
    if not continuous:
        raise ValueError("free must name a continuous parameter besides delay")
    data = batch(logs)
    dtype = data.q.dtype
    fixed = {"pose": data.q[:, 0], **identified.defaults(model, nominal), **known}
    fixed = {k: jnp.asarray(v, dtype) for k, v in fixed.items() if k != "delay"}
    names = tuple(f for f in (*identified.PARAMETERS[model], "pose") if f in continuous)
    if "delay" in free:
        delays = jnp.arange(max_delay + 1)
    else:
        max_delay = int(known.get("delay", 0))
        delays = jnp.asarray([max_delay])
    prog = _program(model, names, len(logs), max_delay, substeps, iterations, lag)
    size = "L" if model == "diff_drive" else "d"
    grid = starts or [
        {"tau": tau, size: scale * float(fixed[size])}
        for tau in (0.03, 0.3)
        for scale in (0.95, 1.05)
    ]
    grid = list({tuple((k, float(v)) for k, v in s.items() if k in names): None for s in grid})
    points = [{**{f: fixed[f] for f in names}, **dict(s)} for s in grid]
    stacked = prog.unknowns(*(jnp.stack([jnp.asarray(p[f], dtype) for p in points]) for f in names))
    thetas = jnp.broadcast_to(prog.to_theta(stacked), (len(delays), len(grid), prog.size))
    args = (nominal, fixed, data)
    weights = jnp.full(3, 0.01, dtype)  # first pass: 1 cm ≙ 0.01 rad
    for _ in range(2):  # then weights from the first pass's noise σ
        thetas, cost = prog.solve(thetas, delays, weights, *args)
        best = _best(cost)
        unknowns, predicted, noise, jac, r = prog.evaluate(
            thetas[best], delays[best[0]], weights, *args
        )
        sigma = tuple(max(float(x), _FLOOR) for x in noise)
        weights = jnp.asarray([sigma[0], sigma[0], sigma[1]], dtype)
    delay = int(delays[best[0]])
    delay_cost = {int(d): float(c) for d, c in zip(delays, jnp.min(cost, axis=1))}
    err = np.array(predicted - data.q)
    err[..., 2] = np.asarray(wrap_angle(err[..., 2]))
    mask = np.asarray(data.mask, bool)
    errors = [err[i][mask[i]] for i in range(len(logs))]
    total = _rms(err[mask])
    at_resolution = all(x <= f for x, f in zip(total, residuals.RESOLUTION))
    tested = (
        None if at_resolution else residuals.tests(errors, [g.u for g in logs], COMMANDS[model][0])
    )
    noise = residuals.log_noise(logs)
    warnings, failures = residuals.assess(tested, total, noise, delay, max_delay, "delay" in free)
    try:
        inverse = residuals.inverse_hessian(jac, _labels(unknowns, len(logs)))
    except ValueError as err:  # a failed fit's own reason comes first
        raise ValueError("; ".join([*failures, str(err)])) from None
    dof = 3 * float(jnp.sum(data.mask)) - jac.shape[1]
    laplace = float(jnp.sum(r * r)) / max(dof, 1.0) * inverse
    hac, bandwidth = residuals.hac_covariance(jac, r, inverse, len(logs))
    unravel = ravel_pytree(unknowns)[1]
    sd_laplace = unravel(jnp.sqrt(jnp.diag(jnp.asarray(laplace))))
    sd_hac = unravel(jnp.sqrt(jnp.diag(jnp.asarray(hac))))
    widen = tested is not None and not tested["passed"]
    std = jax.tree_util.tree_map(jnp.maximum, sd_laplace, sd_hac) if widen else sd_laplace
    params = {k: float(v) for k, v in fixed.items() if k != "pose"}
    params.update({k: float(v) for k, v in unknowns._asdict().items() if k != "pose"})
    params["delay"] = delay
    named = lambda sd: {k: float(v) for k, v in sd._asdict().items() if k != "pose"}
    sd = {**named(std), **({"delay": None} if "delay" in free else {})}
    q0 = np.asarray(unknowns.pose if "pose" in names else fixed["pose"])
    q0_std = np.asarray(std.pose) if "pose" in names else np.zeros_like(q0)
    return Fit(
        model,
        nominal,
        free,
        params,
        sd,
        q0,
        q0_std,
        np.asarray(predicted),
        *total,
        [_rms(e) for e in errors],
        sigma,
        delay_cost,
        lag,
        named(sd_laplace),
        named(sd_hac),
        bandwidth,
        tested,
        noise,
        warnings,
        failures,
    )


def _rms(e):
    """RMS position (m) and heading (rad) error of residuals (n, 3)."""
    return float(np.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))), float(
        np.sqrt(np.mean(e[:, 2] ** 2))
    )


class _Program(NamedTuple):
    unknowns: Any
    size: int
    to_theta: Any
    solve: Any
    evaluate: Any


@functools.lru_cache(maxsize=16)
def _program(model, names, n_logs, max_delay, substeps, iterations, lag):
    """The jitted steps of :func:`fit` for one problem structure (shared between fits)."""
    unknowns = NamedTuple("Unknowns", [(f, Any) for f in names])
    shapes = {f: (n_logs, 3) if f == "pose" else () for f in names}
    template = unknowns(*(np.zeros(shapes[f]) for f in names))
    param = parametrize(template, {f: BOUNDS[f] for f in names})

    def residual(values, delay, weights, nominal, fixed, data):
        return _residuals(
            model, nominal, data, values, fixed, delay, max_delay, weights, substeps, lag
        )

    def one(theta, delay, weights, *args):
        return _levenberg_marquardt(
            lambda th: residual(param.gains(th), delay, weights, *args)[0], theta, iterations
        )

    def evaluate(theta, delay, weights, *args):
        """The unknowns, replayed poses, noise σ and the Jacobian of the residuals with
        respect to the unknowns' values (not ``theta``) at ``theta``."""
        values = param.gains(theta)
        flat, unravel = ravel_pytree(values)
        jac, (r, predicted) = jax.jacfwd(
            lambda x: (lambda out: (out[0], out))(residual(unravel(x), delay, weights, *args)),
            has_aux=True,
        )(flat)
        return values, predicted, _noise(predicted, args[2]), jac, r

    nested = jax.vmap(jax.vmap(one, (0, None, None, None, None, None)), (0, 0) + (None,) * 4)
    return _Program(
        unknowns, param.size, jax.jit(jax.vmap(param.theta)), jax.jit(nested), jax.jit(evaluate)
    )


def _labels(unknowns, n_logs):
    out = []
    for name in unknowns._fields:
        if name == "pose":
            out += [f"{c}0[{i}]" for i in range(n_logs) for c in ("x", "y", "phi")]
        else:
            out.append(name)
    return out


def _best(cost):
    flat = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
    index = np.unravel_index(int(jnp.argmin(flat)), cost.shape)
    if not np.isfinite(float(flat[index])):
        raise ValueError("every replay of the logs diverged: check the logs' units and model")
    return index


def _noise(predicted, data):
    """Noise σ of the residuals: position per axis (m), heading (rad)."""
    n = jnp.sum(data.mask)
    e = predicted - data.q
    pos = jnp.sqrt(jnp.sum((e[..., :2] ** 2) * data.mask[..., None]) / (2 * n))
    return pos, jnp.sqrt(jnp.sum(wrap_angle(e[..., 2]) ** 2 * data.mask) / n)
