"""The open-loop replay of a logged run: the commands, held from their own time stamps and
delayed by a transport delay in seconds, pass through the actuator's first-order lag and
drive the plant (RK4 over sub-steps of each pose interval).

:func:`delayed_inputs` turns a log's commands into the inputs of each sub-step: the
zero-order-held command signal ``u(s − D)``, split at its first switch inside the sub-step
(one switch a sub-step is exact; more are averaged, from the signal's running integral),
continuous in the delay ``D``, so the fit differentiates through a fractional delay.
:func:`replay_inputs` integrates those
inputs; :func:`replay` is the same replay of commands given at the pose times with an
integer delay of samples (the simulator's actuator), which makes truth logs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from diffwmr import actuators
from diffwmr.actuators import Actuator
from diffwmr.identified import LAGS
from diffwmr.integrators import rk4

FAR = 1e9
"""How far (s) past its last command a log's command signal is held (to the end of time)."""


def delayed_inputs(t, t_cmd, u_cmd, delay, substeps):
    """The delayed command over each of the ``substeps`` equal sub-steps of the pose
    intervals ``[t_k, t_{k+1})`` (``t`` (n,) s): the commands ``u_cmd`` (m, 2), each held
    from its time ``t_cmd`` (m,) s to the next (the last one for ever, none before the
    first: a robot at rest), delayed by ``delay`` s.

    Returns ``(before, after, split)``: the command held at each sub-step's start (n−1, S,
    2), the mean of the command over the rest of the sub-step after its first switch
    (n−1, S, 2; the held command itself when the sub-step has one switch at most), and the
    fraction (n−1, S) of the sub-step before that switch (1: none) — continuous in
    ``delay``, so a fractional delay differentiates."""
    dtype = jnp.result_type(t, u_cmd)
    knots = jnp.concatenate([t_cmd, t_cmd[-1:] + FAR])
    u = jnp.concatenate([u_cmd, u_cmd[-1:]])
    area = jnp.concatenate(
        [jnp.zeros((1, 2), dtype), jnp.cumsum(u[:-1] * jnp.diff(knots)[:, None], axis=0)]
    )
    running = lambda s: jnp.stack([jnp.interp(s, knots, area[:, c]) for c in range(2)], -1)
    fraction = jnp.arange(substeps + 1, dtype=dtype) / substeps
    edges = t[:-1, None] + jnp.diff(t)[:, None] * fraction - delay  # (n−1, S+1)
    start, end = edges[:, :-1], edges[:, 1:]
    width = end - start
    following = jnp.searchsorted(knots, start, side="right")  # the first knot after start
    before = jnp.where((following > 0)[..., None], u[jnp.maximum(following - 1, 0)], 0.0)
    switch = knots[jnp.minimum(following, len(knots) - 1)]
    safe = jnp.where(width > 0, width, 1.0)
    split = jnp.where(width > 0, jnp.clip((switch - start) / safe, 0.0, 1.0), 1.0)
    rest = ((1 - split) * width)[..., None]
    mean = (running(end) - running(start + split * width)) / jnp.where(rest > 0, rest, 1.0)
    return before, jnp.where(rest > 0, mean, before), split


def replay_inputs(model, tau, q0, inputs, h, frozen=None, lag="continuous", lagged0=None):
    """Poses (n+1, 3) of the plant from ``q0`` driven by ``inputs`` of
    :func:`delayed_inputs` over intervals of ``h`` (n,) s — in each of the S equal sub-steps
    the command ``before`` up to the fraction ``split``, then ``after`` — through the lag
    ``τ u̇* + u* = u`` (book 3.2.2; ``tau`` s per channel, 0 or None: none), from the lag's
    state ``lagged0`` (2,) (default: at rest). ``frozen`` (n,) marks intervals over which the
    actuator runs and the pose holds (a window's warm-up on its command history).

    ``lag`` (:data:`~diffwmr.identified.LAGS`): ``"continuous"``, the lag's exact response
    to each held piece, ``u*(s) = c + (u*_0 − c) exp(−(s − s_0)/τ)``, evaluated at the RK4
    stage times of one step per piece (``τ`` is the physical time constant);
    ``"discrete"``, the simulator's filter (:func:`diffwmr.actuators.apply`) of the
    interval's mean input, updated once per interval and held over it (its ``τ`` fitted to
    a continuous robot is about ``τ + h/2``)."""
    if lag not in LAGS:
        raise ValueError(f"lag must be one of {LAGS}, got {lag!r}")
    dtype = q0.dtype
    before, after, split = inputs
    substeps = before.shape[1]
    tau = jnp.broadcast_to(jnp.asarray(0.0 if tau is None else tau, dtype), (2,))
    frozen = jnp.zeros(h.shape, bool) if frozen is None else frozen
    lagged0 = jnp.zeros(2, dtype) if lagged0 is None else lagged0
    if lag == "discrete":
        mean = split[..., None] * before + (1 - split[..., None]) * after
        return _replay_filtered(model, tau, q0, mean, h, frozen, lagged0)
    active = tau > 0
    rate = jnp.where(active, 1 / jnp.where(active, tau, 1.0), 0.0)  # 1/τ, 0: pass-through
    one = active.astype(dtype)

    def piece(q, start, held, length):
        """One RK4 step of ``length`` s with ``held`` commanded, the lag from ``start``."""
        half = jnp.exp(-0.5 * length * rate) * one  # the lag's decay over half the piece
        at = lambda decay: model.limit(held + (start - held) * decay)
        k1 = model.derivative(q, at(one))
        k2 = model.derivative(q + 0.5 * length * k1, at(half))
        k3 = model.derivative(q + 0.5 * length * k2, at(half))
        k4 = model.derivative(q + length * k3, at(half * half))
        return q + length / 6 * (k1 + 2 * k2 + 2 * k3 + k4), held + (start - held) * half * half

    def step(carry, interval):
        q, lagged = carry
        first, rest, fraction, hk, still = interval
        sub = hk / substeps

        def sub_step(j, carry):
            q, start = piece(*carry, first[j], fraction[j] * sub)
            return piece(q, start, rest[j], (1 - fraction[j]) * sub)

        moved, lagged = jax.lax.fori_loop(0, substeps, sub_step, (q, lagged))
        q = jnp.where(still, q, moved)
        return (q, lagged), q

    _, poses = jax.lax.scan(step, (q0, lagged0), (before, after, split, h, frozen))
    return jnp.concatenate([q0[None], poses])


def _replay_filtered(model, tau, q0, c, h, frozen, lagged0):
    """:func:`replay_inputs` with the simulator's discrete filter (``"discrete"``) of the
    sub-steps' mean inputs ``c`` (n, S, 2)."""
    filtered = actuators.Actuator(tau=tau)
    substeps = c.shape[1]

    def step(carry, inputs):
        q, lagged = carry
        held_inputs, hk, still = inputs
        applied, state = actuators.apply(
            filtered, actuators.ActuatorState(filtered=(lagged[0], lagged[1])),
            jnp.mean(held_inputs, axis=0), hk,
        )
        applied = model.limit(applied)
        moved = jax.lax.fori_loop(
            0, substeps, lambda _, q: rk4(model.derivative, q, applied, hk / substeps), q
        )
        q = jnp.where(still, q, moved)
        return (q, jnp.stack(state.filtered)), q

    _, poses = jax.lax.scan(step, (q0, lagged0), (c, h, frozen))
    return jnp.concatenate([q0[None], poses])


def replay(model, actuator, q0, u, dt, substeps=4, lag="continuous"):
    """Poses (n+1, 3) of the plant driven open-loop from ``q0`` by the commands ``u`` (n, 2),
    each held over ``dt`` (n,) s (a zero ``dt`` holds the state: padding), from rest,
    through the simulator's actuator ``actuator`` (its delay in whole intervals: the
    command of interval k acts over interval ``k + delay``), its lag as
    :func:`replay_inputs` models it (``"discrete"`` also applies the actuator's rate limit
    and saturation)."""
    if lag not in LAGS:
        raise ValueError(f"lag must be one of {LAGS}, got {lag!r}")
    if lag == "discrete" or actuator is None or actuator.tau is None:
        return _replay_held(model, actuator, q0, u, dt, substeps)
    if actuator.u_max is not None or actuator.rate_max is not None:
        raise ValueError("the continuous-lag replay models an actuator's delay and lag only")
    delay_only = Actuator(delay=actuator.delay)
    state0 = actuators.init(delay_only, jnp.zeros(2, q0.dtype))
    def hold(state, command):
        held, state = actuators.apply(delay_only, state, command, 0.0)
        return state, held

    _, held = jax.lax.scan(hold, state0, u)
    c = jnp.broadcast_to(held[:, None], (len(u), substeps, 2))
    return replay_inputs(model, actuator.tau, q0, (c, c, jnp.ones(c.shape[:2], c.dtype)), dt)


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
