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

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from diffwmr import scenario_actuator
from diffwmr._memo import memoised, value_key
from diffwmr.models import WheelMismatch  # noqa: F401 (re-exported: a scenario's plant)
from diffwmr.scenario_fields import FIELDS, field_keys, spec_type
from diffwmr.simulate import Noise

ScenarioSpec = spec_type(
    FIELDS,
    "ScenarioSpec",
    "How scenarios vary about the nominal set-up (every spread defaults to none); its fields "
    "are the declarations :data:`diffwmr.scenario_fields.FIELDS`.",
    __name__,
)


class Scenario(NamedTuple):
    """One scenario: start ``q0`` (3,), the plant ``model``, its ``noise`` and noise ``key``,
    the ``reference`` and ``actuator`` (``None``: the set-up's)."""

    q0: Any
    model: Any
    noise: Noise
    key: Any
    reference: Any = None
    actuator: Any = None


def check(spec, setup):
    """Raise ValueError naming the first entry of ``spec`` that ``setup`` cannot take (each
    field's declared check, in order; then the fields that exclude each other)."""
    for field in spec._declared:
        field.check(getattr(spec, field.name), setup)
    scenario_actuator.check_exclusive(spec)


def resolve(spec, setup):
    """``spec`` checked against ``setup`` (:func:`check`), in the form :func:`draw` takes:
    every spread a float array, ``mismatch`` and ``reference`` as ``{field: h}`` of the
    fields they perturb (each field's declared resolve). Its float arrays may be traced:
    compiled studies take them as inputs (:func:`spreads`), so that studies that differ only
    in their spreads share one program."""
    check(spec, setup)
    return spec._replace(
        **{f.name: f.resolve(getattr(spec, f.name), setup) for f in spec._declared}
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
    """:func:`sample_one` of a spec already :func:`resolve`-d (whose spreads may be traced):
    the nominal scenario (the set-up's start and plant, no noise) as each field's declared
    draw changes it in turn, each from its own key of ``fold_in(key(seed), index)``
    (:func:`~diffwmr.scenario_fields.field_keys`).

    A spec's ``actuator`` replaces the set-up's, its delay included; a spec's ``delay``
    range replaces that delay."""
    key = jax.random.fold_in(jax.random.key(seed), index)
    noise_key, keys = field_keys(key, spec._fields)
    q0 = jnp.asarray(setup.q0, jnp.result_type(float))
    scenario = Scenario(q0, setup.model, Noise(), noise_key)
    for field in spec._declared:
        value = getattr(spec, field.name)
        if value is not None:
            scenario = field.draw(value, setup, keys[field.name], scenario)
    return scenario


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
