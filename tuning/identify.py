"""System identification: fit the plant (wheel radii, track width or wheelbase and steering,
actuator lag and delay, initial poses) to a robot's logged runs.

Every log is replayed open-loop: its commands pass through diffwmr's actuator
(:func:`diffwmr.actuators.apply`: delay, first-order lag) and drive the identified plant
(:func:`diffwmr.identified.plant`), integrated by :func:`diffwmr.integrators.rk4` over
``substeps`` sub-steps of each (possibly uneven) sample interval. The estimate minimises the
weighted squared pose residuals (heading wrapped) of all logs at once — runs padded to one
length with zero-length steps and masked, vmapped — by Levenberg–Marquardt on ``jacfwd``
Jacobians, from a small grid of starts. The integer delay is searched over ``0 … max_delay``
(every candidate fitted, vmapped alongside the starts; the least cost wins). Each channel's
noise σ (position, heading) is estimated from the first fit's residuals and the fit repeated
with those weights; σ of the parameters is the Laplace approximation
``cov = s² (JᵀJ)⁻¹`` at the optimum (``s²`` the residual variance per degree of freedom).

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
from diffwmr.integrators import rk4

from .logs import COMMANDS, MIN_SAMPLES, POSE, Log, read_log  # noqa: F401 - re-exported
from .parametrize import Free, parametrize

BOUNDS = {
    "r_right": Free(lo=0.0),
    "r_left": Free(lo=0.0),
    "L": Free(lo=0.0),
    "d": Free(lo=0.0),
    "speed_scale": Free(lo=0.0),
    "steer_gain": None,
    "steer_offset": None,
    "tau": Free(lo=0.0),
    "pose": None,
}
_FLOOR = 1e-9  # least noise σ used as a weight (m, rad): noiseless logs stay well-posed
_SINGULAR = 1e-10  # least eigenvalue of the normalised JᵀJ of identifiable parameters


def replay(model, actuator, q0, u, dt, substeps=4):
    """Poses (n+1, 3) of the plant driven open-loop from ``q0`` by the commands ``u`` (n, 2),
    each held over ``dt`` (n,) s (a zero ``dt`` holds the state: padding); the actuator
    acts once per interval, the plant is integrated by RK4 over ``substeps`` sub-steps."""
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
    """An identification: ``params`` (every parameter), ``std`` (σ of the free ones),
    ``q0``/``q0_std`` (m, 3) initial poses, ``predicted`` (m, n, 3) replayed poses,
    ``rms_position``/``rms_heading`` and per log, ``sigma`` the noise σ (position m,
    heading rad) used as weights, ``delay_cost`` delay → least weighted cost."""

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


def _residuals(model, nominal, data, unknowns, fixed, delay, max_delay, weights, substeps):
    """Weighted residuals (m·n·3,) of the unknowns (a NamedTuple) with delay ``delay``."""
    values = {**fixed, **{k: v for k, v in unknowns._asdict().items() if k != "pose"}}
    values["delay"] = Delay(delay, max_delay)
    plant, actuator = identified.plant(model, values, nominal)
    pose = unknowns.pose if "pose" in unknowns._fields else fixed["pose"]
    predicted = jax.vmap(lambda q0, u, dt: replay(plant, actuator, q0, u, dt, substeps))(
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

    Raises:
        ValueError: bad arguments, or free parameters these logs cannot tell apart.
    """
    if not logs:
        raise ValueError("fit needs at least one log")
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
    prog = _program(model, names, len(logs), max_delay, substeps, iterations)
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
    dof = 3 * float(jnp.sum(data.mask)) - jac.shape[1]
    cov = _covariance(jac, float(jnp.sum(r * r)) / max(dof, 1.0), _labels(unknowns, len(logs)))
    std = ravel_pytree(unknowns)[1](jnp.sqrt(jnp.diag(jnp.asarray(cov))))
    params = {k: float(v) for k, v in fixed.items() if k != "pose"}
    params.update({k: float(v) for k, v in unknowns._asdict().items() if k != "pose"})
    params["delay"] = delay
    sd = {k: float(v) for k, v in std._asdict().items() if k != "pose"}
    if "delay" in free:
        sd["delay"] = None
    q0 = np.asarray(unknowns.pose if "pose" in names else fixed["pose"])
    q0_std = np.asarray(std.pose) if "pose" in names else np.zeros_like(q0)
    err = np.array(predicted - data.q)
    err[..., 2] = np.asarray(wrap_angle(err[..., 2]))
    mask = np.asarray(data.mask, bool)
    rms = [_rms(err[i][mask[i]]) for i in range(len(logs))]
    return Fit(
        model,
        nominal,
        free,
        params,
        sd,
        q0,
        q0_std,
        np.asarray(predicted),
        *_rms(err[mask]),
        rms,
        sigma,
        delay_cost,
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
def _program(model, names, n_logs, max_delay, substeps, iterations):
    """The jitted steps of :func:`fit` for one problem structure (shared between fits)."""
    unknowns = NamedTuple("Unknowns", [(f, Any) for f in names])
    shapes = {f: (n_logs, 3) if f == "pose" else () for f in names}
    template = unknowns(*(np.zeros(shapes[f]) for f in names))
    param = parametrize(template, {f: BOUNDS[f] for f in names})

    def residual(values, delay, weights, nominal, fixed, data):
        return _residuals(model, nominal, data, values, fixed, delay, max_delay, weights, substeps)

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


def _covariance(jac, s2, labels):
    """Laplace covariance ``s² (JᵀJ)⁻¹``; ValueError naming the parameters the logs cannot
    tell apart (a near-null direction of the scaled ``JᵀJ``)."""
    h = np.asarray(jac.T @ jac)
    d = np.sqrt(np.diag(h))
    if np.any(d == 0):
        raise ValueError(
            f"the logs do not depend on {[labels[i] for i in np.flatnonzero(d == 0)]}"
            ": fix them (leave them out of free)"
        )
    c = h / np.outer(d, d)
    w, v = np.linalg.eigh(c)
    if w[0] < _SINGULAR:
        involved = [labels[i] for i in np.flatnonzero(np.abs(v[:, 0]) > 0.2)]
        raise ValueError(
            f"these logs cannot tell apart the free parameters {involved}: fix "
            "some of them or add runs that excite them"
        )
    return s2 * np.linalg.inv(c) / np.outer(d, d)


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
