"""Scenario distributions around a nominal set-up: bad starts, noise, plant/model mismatch,
actuator delay and limits, reference perturbation.

A :class:`ScenarioSpec` declares the distribution; :func:`sample_one` draws scenario
``index`` of the study ``(spec, setup, seed)`` from ``fold_in(key(seed), index)`` alone, so a
scenario is the same whatever the batch, chunk or device it is run on.

Example:
    >>> spec = ScenarioSpec(q0_box=(0.1, 0.1, 0.3), measurement_std=(0.01, 0.01, 0.02),
    ...                     mismatch={"L": 0.1, "r": 0.05}, delay=(0, 3))
    >>> batch = sample(spec, setup, seed=0, n=1000)          # Scenario with leading axis 1000
    >>> rollouts = jax.vmap(lambda s: simulate_scenario(setup, setup.gains, s))(batch)
"""

from __future__ import annotations

import numbers
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from diffwmr._memo import memoised, value_key
from diffwmr.actuators import Actuator, Delay
from diffwmr.models import DiffDrive, WheelMismatch
from diffwmr.simulate import Noise
from diffwmr.validation import (
    check_at_most,
    check_delay_within,
    check_instance,
    check_known,
    check_needs,
    check_option_int,
    check_range,
    check_vector,
)


class ScenarioSpec(NamedTuple):
    """How scenarios vary about the nominal set-up (every spread defaults to none).

    Attributes:
        q0_box: (3,) half-widths of a uniform box about the nominal start (m, m, rad).
        q0_std: (3,) standard deviations of a Gaussian about the nominal start (m, m, rad).
        measurement_std: (3,) measurement noise σ per pose component, or ``None``.
        slip_std: (2,) relative wheel-slip σ on the applied ``(v, ω)``, or ``None``.
        mismatch: plant parameters off the controller's nominal model, each by a uniform
            relative factor ``1 ± h``: a float ``h`` for every parameter, or a dict
            ``{parameter: h}`` such as ``{"L": 0.1, "r": 0.05}`` (±10 % track width, ±5 %
            wheel radius of a :class:`~diffwmr.DiffDrive`) or ``{"d": 0.1}`` (wheelbase of an
            :class:`~diffwmr.Ackermann`); on a plant with each wheel's radius set (an
            identified one) ``r`` is their common factor and scales both. The controller
            keeps the nominal model; a
            differential drive's commands reach the plant through its wheels
            (:class:`WheelMismatch`).
        process_std: (3,) intensity of the Brownian pose disturbance (m/√s, m/√s, rad/√s;
            :class:`~diffwmr.Noise` ``process``), or ``None``.
        delay: ``(lo, hi)`` actuator delay in control steps, uniform over the integers
            ``lo … hi``, or ``None``.
        actuator: an :class:`~diffwmr.Actuator` (saturation, rate limit, command filter,
            delay) for every scenario, replacing the set-up's (a ``delay`` range replaces its
            delay); ``None`` keeps the set-up's.
        reference: ``{field: h}`` uniform absolute offsets ``± h`` of the reference's fields,
            e.g. ``{"x0": 0.05, "ax": 0.1}`` for a :class:`~diffwmr.references.FigureEight`.
    """

    q0_box: Any = (0.0, 0.0, 0.0)
    q0_std: Any = (0.0, 0.0, 0.0)
    measurement_std: Any = None
    slip_std: Any = None
    mismatch: Any = 0.0
    process_std: Any = None
    delay: Any = None
    actuator: Any = None
    reference: Any = None


class Scenario(NamedTuple):
    """One scenario: start ``q0`` (3,), the plant ``model``, its ``noise`` and noise ``key``,
    the ``reference`` and ``actuator`` (``None``: the set-up's)."""

    q0: Any
    model: Any
    noise: Noise
    key: Any
    reference: Any = None
    actuator: Any = None


def _fields_of(tree, what):
    check_needs(what, "NamedTuple fields to perturb them by name", hasattr(tree, "_fields"))
    return tree._fields


def _perturbed_fields(model):
    """The plant's parameters a mismatch may perturb: its fields that are set (an identified
    :class:`WheelMismatch` plant: those of its ``plant``)."""
    model = model.plant if isinstance(model, WheelMismatch) else model
    return [f for f in _fields_of(model, "the model") if getattr(model, f) is not None]


def _mismatch(spec, model):
    """``{field: h}`` of the plant parameters to perturb (validated)."""
    fields = _perturbed_fields(model)
    check_instance("mismatch", spec.mismatch, (numbers.Real, dict), "a number or a dict")
    if isinstance(spec.mismatch, numbers.Real):
        # (a plant with both wheels' radii set: ``r`` is their common factor, not perturbed
        # once more by a spread meant for every parameter)
        own = {"r_right", "r_left"} <= set(fields)
        spreads = dict.fromkeys([f for f in fields if not (own and f == "r")], float(spec.mismatch))
    else:
        spreads = dict(spec.mismatch)
    for name, h in spreads.items():
        check_known("mismatch parameter", name, fields)
        check_range(f"mismatch[{name!r}]", h, 0.0, 1.0, open_high=True)
    return {name: h for name, h in spreads.items() if h > 0}


def _reference_offsets(spec, reference):
    if not spec.reference:
        return {}
    fields = _fields_of(reference, "the reference")
    for name, h in spec.reference.items():
        numeric = [f for f in fields if not isinstance(getattr(reference, f), bool)]
        check_known("reference field", name, numeric)
        check_range(f"reference[{name!r}]", h, 0.0, open_high=True)
    return dict(spec.reference)


def _delay_range(spec):
    if spec.delay is None:
        return None
    lo, hi = spec.delay
    return check_option_int("delay", lo, 0), check_option_int("delay", hi, lo)


def check(spec, setup):
    """Raise ValueError naming the first entry of ``spec`` that ``setup`` cannot take."""
    check_vector("q0_box", spec.q0_box, 3, noun="finite numbers", batched=False)
    check_vector("q0_std", spec.q0_std, 3, noun="finite numbers", batched=False)
    for name, n in (("measurement_std", 3), ("slip_std", 2), ("process_std", 3)):
        if getattr(spec, name) is not None:
            check_vector(name, getattr(spec, name), n, noun="finite numbers", batched=False)
    _mismatch(spec, setup.model)
    _reference_offsets(spec, setup.reference)
    delays = _delay_range(spec)
    if delays is not None:
        # a longer delay never acts within the run, and its command buffer is sized by it
        check_at_most("delay", delays[1], setup.steps, f"the {setup.steps} steps of the run")
    if spec.actuator is not None:
        check_instance("actuator", spec.actuator, Actuator, "a diffwmr.Actuator")
    for where, actuator in (
        ("actuator", spec.actuator),
        ("the set-up's actuator", setup.options.get("actuator")),
    ):
        if actuator is not None:
            check_delay_within(where, actuator.delay, setup.steps)


def resolve(spec, setup):
    """``spec`` checked against ``setup`` (:func:`check`), in the form :func:`draw` takes:
    every spread a float array, ``mismatch`` and ``reference`` as ``{field: h}`` of the
    fields they perturb. Its float arrays may be traced: compiled studies take them as
    inputs (:func:`spreads`), so that studies that differ only in their spreads share one
    program."""
    check(spec, setup)
    floats = lambda x: None if x is None else np.asarray(x, float)
    actuator = spec.actuator
    if actuator is not None:  # its delay (an int or a Delay) shapes the program: kept as is
        actuator = Actuator(*(floats(x) for x in actuator[:3]), actuator.delay)
    return spec._replace(
        q0_box=floats(spec.q0_box),
        q0_std=floats(spec.q0_std),
        measurement_std=floats(spec.measurement_std),
        slip_std=floats(spec.slip_std),
        process_std=floats(spec.process_std),
        mismatch={f: floats(h) for f, h in _mismatch(spec, setup.model).items()},
        reference={f: floats(h) for f, h in _reference_offsets(spec, setup.reference).items()},
        actuator=actuator,
    )


def spreads(spec, setup):
    """``(numbers, rebuild, structure)``: the float arrays of :func:`resolve`'s spec, the
    function that puts (possibly traced) ``numbers`` back into it, and a
    :func:`~diffwmr._memo.value_key` of everything else (which spreads are set, their
    shapes, the delays): what shapes the program, so equal structures share one."""
    leaves, treedef = jax.tree_util.tree_flatten(resolve(spec, setup))
    traced = [isinstance(x, np.ndarray) and x.dtype.kind == "f" for x in leaves]

    def rebuild(numbers):
        given = iter(numbers)
        return treedef.unflatten([next(given) if t else x for x, t in zip(leaves, traced)])

    shapes = [("spread", x.shape, x.dtype.str) if t else x for x, t in zip(leaves, traced)]
    structure = value_key((treedef, shapes))
    return [x for x, t in zip(leaves, traced) if t], rebuild, structure


def setup_key(setup):
    """The :func:`~diffwmr._memo.value_key` of a set-up without its gains (which the
    compiled studies, draws and replays take as arguments)."""
    return value_key(setup._replace(gains=None))


def sample_one(spec, setup, seed, index):
    """Scenario number ``index`` of the study ``(spec, setup, seed)``.

    Args:
        spec: a :class:`ScenarioSpec` (concrete: it shapes the computation).
        setup: the nominal :class:`~diffwmr.Setup`.
        seed: integer seed of the study.
        index: scenario index (an integer, may be traced).
    """
    return draw(resolve(spec, setup), setup, seed, index)


def draw(spec, setup, seed, index):
    """:func:`sample_one` of a spec already :func:`resolve`-d (whose spreads may be traced).

    A spec's ``actuator`` replaces the set-up's, its delay included; a spec's ``delay``
    range replaces that delay."""
    key = jax.random.fold_in(jax.random.key(seed), index)
    k_box, k_gauss, k_model, k_noise, k_delay, k_ref = jax.random.split(key, 6)
    dtype = jnp.result_type(float)
    q0 = jnp.asarray(setup.q0, dtype)
    q0 = q0 + jnp.asarray(spec.q0_box, dtype) * jax.random.uniform(k_box, (3,), dtype, -1.0, 1.0)
    q0 = q0 + jnp.asarray(spec.q0_std, dtype) * jax.random.normal(k_gauss, (3,), dtype)

    nominal = setup.model
    spreads = spec.mismatch
    model = nominal
    if spreads:
        identified = isinstance(nominal, WheelMismatch)
        base = nominal.plant if identified else nominal
        fields = _perturbed_fields(base)
        draws = jax.random.uniform(k_model, (len(fields),), dtype, -1.0, 1.0)
        factors = {f: 1.0 + spreads.get(f, 0.0) * draw for f, draw in zip(fields, draws)}
        if "r" in spreads:  # the common radius: it scales each wheel's own radius too
            for f in ("r_right", "r_left"):
                if f in factors:
                    factors[f] = factors[f] * factors["r"]
        model = base._replace(
            **{f: jnp.asarray(getattr(base, f), dtype) * factors[f] for f in fields}
        )
        if identified:
            model = WheelMismatch(nominal.nominal, model)
        elif isinstance(nominal, DiffDrive):
            model = WheelMismatch(nominal, model)

    reference = None
    offsets = spec.reference
    if offsets:
        fields = setup.reference._fields
        draws = jax.random.uniform(k_ref, (len(fields),), dtype, -1.0, 1.0)
        reference = setup.reference._replace(
            **{
                f: getattr(setup.reference, f) + h * draws[fields.index(f)]
                for f, h in offsets.items()
            }
        )

    actuator = spec.actuator
    if actuator is not None:
        actuator = Actuator(
            *(None if x is None else jnp.asarray(x, dtype) for x in actuator[:3]), actuator.delay
        )
    delays = _delay_range(spec)
    if delays is not None:
        base = actuator or setup.options.get("actuator") or Actuator()
        steps = jax.random.randint(k_delay, (), delays[0], delays[1] + 1)
        actuator = base._replace(delay=Delay(steps, delays[1]))

    as_array = lambda x: None if x is None else jnp.asarray(x, dtype)
    noise = Noise(
        measurement=as_array(spec.measurement_std),
        slip=as_array(spec.slip_std),
        process=as_array(spec.process_std),
    )
    return Scenario(q0, model, noise, k_noise, reference, actuator)


def sample(spec, setup, seed, n, start=0):
    """Scenarios ``start … start+n−1`` as one batched :class:`Scenario` (leading axis n)."""
    return sample_at(spec, setup, seed, jnp.arange(start, start + n))


def sample_at(spec, setup, seed, indices):
    """The scenarios ``indices`` (k,) of the study ``(spec, setup, seed)``, batched."""
    numbers, rebuild, structure = spreads(spec, setup)
    batch = memoised(
        ("sample_at", setup_key(setup), structure, value_key(seed)),
        lambda: jax.jit(
            jax.vmap(lambda numbers, i: draw(rebuild(numbers), setup, seed, i), (None, 0))
        ),
    )
    return batch(numbers, jnp.asarray(indices))


def replay(setup, gains, batch):
    """Re-simulate a batch of scenarios (e.g. a study's worst ones, for plots): the
    ``(Rollout, position errors (k, steps+1))`` of each, its errors measured against the
    scenario's own reference — exactly the runs a study or a tuning objective measured."""
    from diffwmr.metrics import errors

    def one(gains, scenario):
        rollout = simulate_scenario(setup, gains, scenario)
        reference = setup.reference if scenario.reference is None else scenario.reference
        return rollout, errors(rollout, reference).position

    run = memoised(("replay", setup_key(setup)), lambda: jax.jit(jax.vmap(one, in_axes=(None, 0))))
    return run(gains, batch)


def scenario_sharding(devices=None):
    """The sharding of a scenario batch along its leading axis over a 1-D mesh (axis
    ``"scenarios"``) of ``devices`` (default: ``jax.devices()``, every host's)."""
    devices = jax.devices() if devices is None else list(devices)
    return NamedSharding(Mesh(np.array(devices), ("scenarios",)), P("scenarios"))


def shard(batch, sharding):
    """``batch`` (a batched :class:`Scenario`: every leaf has the leading scenario axis)
    constrained to ``sharding`` inside a traced function: each device simulates its share of
    the scenarios. The leading axis need not divide evenly."""
    return jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, sharding), batch)


def simulate_scenario(setup, gains, scenario, accumulate=None):
    """Run ``setup`` with ``gains`` in one scenario: the plant is the scenario's model, the
    controller keeps the set-up's nominal model. Vmap over ``scenario`` for a batch.
    ``accumulate``: as in :func:`~diffwmr.simulate` (a :class:`~diffwmr.Summary` then)."""
    has_noise = any(x is not None for x in scenario.noise)
    overrides = {}
    if scenario.reference is not None:
        overrides["reference"] = scenario.reference
    if scenario.actuator is not None:
        overrides["actuator"] = scenario.actuator
    return setup.run(
        gains=gains,
        q0=scenario.q0,
        model=scenario.model,
        controller_model=setup.options.get("controller_model", setup.model),
        noise=scenario.noise if has_noise else None,
        key=scenario.key if has_noise else None,
        accumulate=accumulate,
        **overrides,
    )
