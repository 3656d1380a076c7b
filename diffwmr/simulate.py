"""The rollout: one ``lax.scan`` of measure → control → actuate → integrate (the contract of
:class:`~diffwmr.controllers.Controller`, book ch. 3's simulation loop)."""

from __future__ import annotations

import numbers
import warnings
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr import _adjoint, _noise, _tiles, actuators, models, plant
from diffwmr._math import wrap_angle
from diffwmr.controllers.base import POSES, Controller, soa_step
from diffwmr.layout import Command, Posture
from diffwmr.validation import (
    check_accumulator,
    check_close,
    check_commands,
    check_delay_within,
    check_gains_like,
    check_model,
    check_needs,
    check_option_choice,
    check_option_int,
    check_pose,
    check_real_finite,
    check_scalar_positive,
    is_concrete,
)


class Rollout(NamedTuple):
    """A simulated run.

    Attributes:
        t: (steps+1,) sample times ``k·dt`` (s).
        q: (steps+1, 3) poses; ``q[k]`` is the pose at ``t[k]``.
        u: (steps, 2) commands the plant applied over ``[t[k], t[k+1])``: ``(v, ω)`` for a
            differential drive, ``(v, α)`` for an Ackermann drive (``"exact"`` with a lag:
            the lag's output at ``t[k+1]``).
    """

    t: Any
    q: Any
    u: Any


class Summary(NamedTuple):
    """A run reduced inside the scan (``simulate(..., accumulate=...)``): no trajectory kept.

    Attributes:
        q: (3,) final pose ``q[steps]``.
        value: the accumulator's result (any pytree).
    """

    q: Any
    value: Any


class Noise(NamedTuple):
    """Disturbances, each ``None`` (absent) or an array of standard deviations.

    Attributes:
        measurement: (3,) additive Gaussian noise on the measured pose (m, m, rad).
        slip: (2,) relative (multiplicative) Gaussian noise on the applied command, e.g. wheel
            slip: the plant moves with ``u (1 + slip ξ)``, ``ξ ~ N(0, 1)``.
        process: (3,) intensity of an additive Brownian disturbance of the pose (m/√s, m/√s,
            rad/√s): each step adds ``process √dt ξ``, so its effect does not depend on ``dt``.
    """

    measurement: Any = None
    slip: Any = None
    process: Any = None


def _check_args(
    model, controller_model, controller, gains, q0, reference, dt, steps, integrator, noise, key
):
    if not isinstance(controller, Controller):
        raise TypeError(f"controller must be a diffwmr Controller, got {type(controller).__name__}")
    check_option_choice("integrator", integrator, plant.NAMES)
    check_option_choice("Controller.pose", controller.pose, POSES)
    check_option_int("steps", steps)
    check_scalar_positive("dt", dt, "s")
    if controller.dt is not None:
        what = f"the sampling time dt={controller.dt} the controller was built for"
        check_close("dt", dt, controller.dt, what)
    check_pose("q0", q0)
    check_gains_like(gains, controller.default_gains)
    if not callable(getattr(reference, "sample", None)):
        raise TypeError(
            f"reference must have a sample(t) method (see diffwmr.references), got "
            f"{type(reference).__name__}"
        )
    plants = {"model": model, "controller_model": controller_model}
    plants = {k: m for k, m in plants.items() if m is not None or k == "model"}
    for name, m in plants.items():
        if not all(callable(getattr(m, f, None)) for f in ("derivative", "limit", "from_unicycle")):
            raise TypeError(
                f"{name} must be a diffwmr model (DiffDrive, Ackermann), got {type(m).__name__}"
            )
    check_commands(controller, model, controller_model)
    if is_concrete(gains) and controller.check is not None:
        controller.check(gains)
    for name, tree in {**plants, "reference": reference}.items():
        check_real_finite(name, tree, numbers_only=True)
    for name, m in plants.items():
        check_model(name, m)
    needs_key = noise is not None and any(x is not None for x in noise)
    check_needs(
        "noise", "a PRNG key: pass key=jax.random.key(seed)", not needs_key or key is not None
    )


def _plant_command(command, controller_model, u):
    """Turn the controller's command into the plant's (book: structural equivalence)."""
    if command == "unicycle":
        return controller_model.from_unicycle(u)
    return u


@jax.custom_jvp
def _tied(x, anchor):
    return jnp.where(anchor == anchor, x, x)  # x, batched wherever anchor is


@_tied.defjvp
def _tied_jvp(primals, tangents):
    x, anchor = primals
    dx, d_anchor = tangents
    # x's tangent, batched wherever the anchor or its tangent is (forward mode vmaps the
    # tangents); selects, not 0 · d_anchor, so that reverse mode sends the anchor an exact
    # zero, never a NaN
    return _tied(x, anchor), _tied(dx + jnp.where(True, jnp.zeros_like(dx), d_anchor), anchor)


def _tie_to_inputs(carry, inputs):
    """``carry`` unchanged in value, but batched (under ``vmap``) and with a tangent (under
    ``jvp``/``grad``) wherever any inexact leaf of ``inputs`` has one.

    Tracing cost, not run time: the rules of ``vmap`` and ``jvp`` for ``lax.scan`` trace the
    whole step again for every carry that starts unbatched (or with a zero tangent) and
    becomes batched (or gets a tangent) inside the loop — once per link of a chain such as
    the actuator's delay queue, one slot per step of delay. A carry that starts batched and
    differentiated makes both fixed points converge at once: a vmapped tuning cost with a
    6-step delay traced in 0.4 s instead of 2.0 s, its forward-mode gradient in 1.0 s
    instead of 3.7 s. XLA removes the selects; the anchor's own tangent is dropped, so no
    cotangent flows through it (an exact zero, never a NaN).
    """
    leaves = jax.tree_util.tree_leaves(inputs)
    anchor = sum(jnp.sum(x) for x in leaves if jnp.issubdtype(jnp.result_type(x), jnp.inexact))

    def tie(x):
        if not jnp.issubdtype(jnp.result_type(x), jnp.inexact):
            return jnp.where(anchor == anchor, x, x)
        return _tied(x, anchor)

    return jax.tree_util.tree_map(tie, carry)


@partial(
    jax.jit,
    static_argnames=(
        "init",
        "step",
        "pose",
        "command",
        "steps",
        "integrator",
        "substeps",
        "wrap_heading",
        "checkpoint_every",
        "accumulate",
        "adjoint",
        "truncate",
    ),
)
def _rollout(
    model,
    controller_model,
    gains,
    q0,
    reference,
    actuator,
    noise,
    key,
    dt,
    *,
    init,
    step,
    pose,
    command,
    steps,
    integrator,
    substeps,
    wrap_heading,
    checkpoint_every,
    accumulate,
    adjoint,
    truncate,
):
    q0 = jnp.asarray(q0, dtype=jnp.result_type(float))
    dtype = q0.dtype
    zeros2 = jnp.zeros(2, dtype)
    # The pose travels through the scan and the integrator as three scalars (the layout rule
    # of diffwmr._xla): a step stays one multi-output loop.
    carry0 = (Posture(*q0), init(gains, q0, reference), actuators.init(actuator, zeros2))
    if accumulate is not None:
        # The update of step k runs at the start of step k+1, on the carried q[k+1] and u[k]:
        # fed from the loop's own outputs, XLA:CPU (no multi-output fusion) would re-evaluate
        # the whole control law inside every accumulated quantity.
        acc0 = accumulate.init(reference, jnp.zeros((), dtype), q0)
        carry0 += (acc0, Command(zeros2[0], zeros2[1]))
    params = (model, controller_model, gains, reference, actuator, noise, key, dt)
    carry0 = _tie_to_inputs(carry0, (q0, params))
    step = soa_step(step, pose)

    def accumulated(acc, reference, dt, k, pose, u):
        """The accumulator after step ``k`` (``pose = q[k+1]``, ``u = u[k]`` as scalars)."""
        t_next = (k + 1).astype(dtype) * dt
        if getattr(accumulate, "pose", "array") != "soa":  # the old contract: arrays
            pose, u = jnp.stack(pose), jnp.stack(u)
        return accumulate.update(acc, reference, k, t_next, pose, u)

    def body(params, carry, k):
        model, controller_model, gains, reference, actuator, noise, key, dt = params
        pose, ctrl_state, act_state = carry[:3]
        if truncate is not None:  # truncated back-propagation: a window starts every truncate
            cut = lambda x: jnp.where(k % truncate == 0, jax.lax.stop_gradient(x), x)
            pose, ctrl_state, act_state = jax.tree_util.tree_map(cut, (pose, ctrl_state, act_state))
        if accumulate is not None:
            acc, u_prev = carry[3:]
            updated = accumulated(acc, reference, dt, k - 1, pose, u_prev)
            acc = jax.tree_util.tree_map(lambda a, b: jnp.where(k > 0, a, b), updated, acc)
        t = k.astype(dtype) * dt
        noise = Noise() if noise is None else noise  # the draws: diffwmr._noise
        q_meas = _noise.measured(noise.measurement, key, k, pose)
        slip = _noise.slip(noise.slip, key, k, dtype)
        u, ctrl_state = step(gains, ctrl_state, q_meas, reference, t)
        u = Command(*(jnp.asarray(c, dtype) for c in u))
        u = _plant_command(command, controller_model, u)
        parts = (model, controller_model, actuator, act_state, pose, u, slip, dt, substeps)
        (x, y, phi), u, act_state = plant.advance(integrator, *parts)
        x, y, phi = _noise.kicked(noise.process, key, k, dt, (x, y, phi))
        pose = Posture(x, y, wrap_angle(phi) if wrap_heading else phi)
        if accumulate is None:
            return (pose, ctrl_state, act_state), (pose, jnp.stack(u))
        return (pose, ctrl_state, act_state, acc, u), None

    carry, outputs = _adjoint.scan(
        body, params, carry0, steps, adjoint=adjoint, block=checkpoint_every
    )
    if accumulate is not None:
        pose, acc, u_last = carry[0], carry[3], carry[4]
        acc = accumulated(acc, reference, dt, jnp.asarray(steps - 1), pose, u_last)
        return Summary(jnp.stack(pose), accumulate.result(acc, dt))
    poses, us = outputs
    t = jnp.arange(steps + 1, dtype=dtype) * dt
    return Rollout(t, jnp.concatenate([q0[None], jnp.stack(poses, axis=-1)]), us)


def _run_one(params, q0, static):
    """One rollout from ``q0`` (3,): ``params`` the arrays of :func:`simulate`'s arguments,
    ``static`` the rest as ``(name, value)`` pairs."""
    model, controller_model, gains, arrays = params
    return _rollout(model, controller_model, gains, q0, **arrays, **dict(static))


def simulate(
    model,
    controller,
    gains,
    q0,
    reference,
    *,
    dt,
    steps,
    integrator="euler",
    substeps=None,
    actuator=None,
    controller_model=None,
    noise=None,
    key=None,
    wrap_heading=True,
    checkpoint_every=None,
    accumulate=None,
    adjoint="autodiff",
    truncate=None,
):
    """Simulate one robot under one controller (book: Euler at ``Ts``, heading wrapped).

    Each step ``k``: measure ``q[k]`` (plus measurement noise), compute the command at
    ``t[k] = k dt``, convert it to the plant's input, pass it through the actuator and the
    plant's limits, and integrate over ``[t[k], t[k+1])`` with the command held.

    Args:
        model: the plant, :class:`~diffwmr.DiffDrive` or :class:`~diffwmr.Ackermann`.
        controller: a :class:`~diffwmr.controllers.Controller`.
        gains: the controller's gains pytree (e.g. ``controller.default_gains``).
        q0: (3,) initial pose ``(x, y, φ)`` (m, m, rad), each within ±1e6
            (:data:`~diffwmr.validation.POSE_BOUND`); (..., 3) simulates a batch.
        reference: a reference pytree with ``sample(t)`` (see :mod:`diffwmr.references`).
        dt: sampling time (s), positive.
        steps: number of control steps, a positive integer.
        integrator: ``"euler"`` (the book's), ``"rk4"``, or ``"exact"``: the plant in
            continuous time under the zero-order-hold controller (:mod:`diffwmr.plant`).
        substeps: ``"exact"`` with a lag: RK4 substeps per hold (default
            :data:`diffwmr.plant.SUBSTEPS`).
        actuator: optional :class:`~diffwmr.actuators.Actuator` (delay, limits, lag).
        controller_model: the model the controller believes in, of the plant's kind. A
            differential drive's turns the command ``(v, ω)`` into wheel rates, which the
            plant's wheels (``r_right``, ``r_left``, ``L``) turn into its motion
            (:func:`diffwmr.models.commanded`), so gradients in the plant's parameters are
            its real sensitivities; an Ackermann's turns ``(v, ω)`` into ``(v, α)``.
            ``None``: the controller believes in the plant (note: a :class:`DiffDrive`'s
            ``L`` and ``r`` then cannot influence the run, their gradient is 0 — physics).
        noise: optional :class:`Noise`; needs ``key``.
        key: a JAX PRNG key for the noise; step ``k``'s draws are a hash of the key and
            ``k`` (:mod:`diffwmr._noise`). A σ of exactly zero draws nothing.
        wrap_heading: wrap the robot's heading to ``[-π, π)`` after every step.
        checkpoint_every: if set, rematerialise the rollout in blocks of this many steps
            for reverse-mode gradients of long horizons (memory O(steps/block + block)).
        accumulate: an accumulator (``init``, ``update``, ``result``, hashable; e.g.
            :class:`diffwmr.running.Running`) reduced inside the scan, no trajectory kept;
            ``update`` gets the pose and command as (3,) and (2,) arrays, or as a
            :class:`~diffwmr.layout.Posture` and a ``Command`` if its class sets ``pose = "soa"``.
        adjoint: how reverse mode (``jax.grad``, ``jax.vjp``) differentiates the rollout;
            both give the same gradient (to rounding) at about the same cost
            (experiments/bench/rollout.md). ``"autodiff"`` (default): JAX's own adjoint of
            the scan with every step rematerialised (``jax.checkpoint``): it stores each
            step's carry and recomputes the step backwards; forward mode (``jax.jvp``,
            ``jacfwd``, the tuner's ``gradient="auto"``) works too. ``"recompute"``: a
            custom adjoint (``jax.custom_vjp``) that stores the same carries and runs its
            own reverse scan, applying each recomputed step's vjp; forward mode through it
            raises a ``TypeError``. With ``checkpoint_every`` either stores the carry once
            a block.
        truncate: every ``truncate`` steps the plant, law and actuator states are cut from
            the gradient (truncated back-propagation through time); values unchanged.

    Returns:
        :class:`Rollout` with ``t`` (steps+1,), ``q`` (steps+1, 3), ``u`` (steps, 2); batched
        ``q0`` adds its leading axes to ``q`` and ``u``. With ``accumulate``: a
        :class:`Summary` ``(q, value)`` of the final pose and the accumulated result (a batch of
        8192 or more runs tile by tile, for the cache: :mod:`diffwmr._tiles`).
        Poses computed outside a trace that hold NaN or inf come with a ``RuntimeWarning``.
        Concrete model parameters are checked (:data:`~diffwmr.validation.PARAMETER_RANGES`).
    """
    _check_args(
        model, controller_model, controller, gains, q0, reference, dt, steps, integrator, noise, key
    )
    if actuator is not None and isinstance(steps, numbers.Integral):
        check_delay_within("actuator", actuator.delay, steps)
    plant.check(integrator, actuator, models.commanded(model, controller_model), substeps)
    check_option_int("checkpoint_every", checkpoint_every, none_ok=True)
    check_option_choice("adjoint", adjoint, _adjoint.ADJOINTS)
    check_option_int("truncate", truncate, none_ok=True)
    check_accumulator(accumulate)
    params = (
        models.commanded(model, controller_model),
        model if controller_model is None else controller_model,
        gains,
        dict(
            reference=reference,
            actuator=actuators.resolve(actuator),
            noise=_noise.resolve(noise),
            key=_noise.key_words(key),
            dt=dt,
        ),
    )
    static = (
        ("init", controller.init),
        ("step", controller.step),
        ("pose", controller.pose),
        ("command", controller.command),
        ("steps", int(steps)),
        ("integrator", integrator),
        ("substeps", substeps),
        ("wrap_heading", bool(wrap_heading)),
        ("checkpoint_every", None if checkpoint_every is None else int(checkpoint_every)),
        ("accumulate", accumulate),
        ("adjoint", adjoint),
        ("truncate", None if truncate is None else int(truncate)),
    )
    out = _tiles.batched(
        _run_one,
        static,
        params,
        jnp.asarray(q0),
        reduced=accumulate is not None,
        out_axes=Rollout(None, 0, 0) if accumulate is None else 0,
        forward_mode=adjoint == "autodiff",
    )
    _report_non_finite(out, dt)
    return out


def _report_non_finite(out, dt):
    """A ``RuntimeWarning`` when a concrete rollout (not one under a trace) holds NaN or inf:
    its closed loop left the float range, which a NaN alone would not say."""
    if not is_concrete((out, dt)):
        return
    q = np.asarray(out.q)  # the poses (a Summary's value may hold an infinite settling time)
    poses = q.shape[-2] if isinstance(out, Rollout) else 1
    finite = np.isfinite(q).all(-1).reshape(-1, poses)  # (runs, poses)
    bad = ~finite.all(-1)
    if bad.any():
        step = int(np.argmin(finite[bad], axis=-1).min())
        where = f" at step {step} (t = {step * float(dt):.4g} s)" if poses > 1 else ""
        warnings.warn(
            f"simulate: {int(bad.sum())} of {bad.size} rollouts became non-finite{where}: the "
            "closed loop left the float range (gains, start or plant beyond what it can "
            "follow); the result holds NaN or inf",
            RuntimeWarning,
            stacklevel=3,
        )


class Setup(NamedTuple):
    """Everything one rollout needs; ``run()`` simulates it.

    ``options`` holds the further keyword arguments of :func:`diffwmr.simulate`
    (``integrator``, ``actuator``, ``controller_model``, ``wrap_heading`` …).
    """

    name: str
    title: str
    model: Any
    controller: Any
    gains: Any
    q0: Any
    reference: Any
    dt: float
    steps: int
    options: dict

    def run(self, gains=None, q0=None, **overrides):
        """Simulate the set-up (optionally with other gains, start or simulate options)."""
        options = {**self.options, **overrides}
        return simulate(
            options.pop("model", self.model),
            self.controller,
            self.gains if gains is None else gains,
            self.q0 if q0 is None else q0,
            options.pop("reference", self.reference),
            dt=self.dt,
            steps=self.steps,
            **options,
        )
