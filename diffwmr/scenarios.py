"""Scenario distributions around a nominal set-up: bad starts, noise, plant/model mismatch.

Scenario ``i`` of a study with seed ``s`` draws everything from
``fold_in(key(s), i)``, so a scenario is the same whatever the batch or chunk it is run in.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffwmr.simulate import Noise


class ScenarioSpec(NamedTuple):
    """How scenarios vary about the nominal set-up (all spreads default to none).

    Attributes:
        q0_box: (3,) half-widths of a uniform box about the nominal start (m, m, rad).
        q0_std: (3,) standard deviations of a Gaussian about the nominal start.
        measurement_std: (3,) measurement noise σ per pose component, or ``None``.
        slip_std: (2,) relative wheel-slip σ on the applied command, or ``None``.
        mismatch: relative ± half-width of a uniform perturbation of every plant parameter
            (e.g. 0.1 for ±10 % wheelbase); the controller keeps the nominal model.
    """

    q0_box: Any = (0.0, 0.0, 0.0)
    q0_std: Any = (0.0, 0.0, 0.0)
    measurement_std: Any = None
    slip_std: Any = None
    mismatch: Any = 0.0


class Scenario(NamedTuple):
    """One scenario: start ``q0`` (3,), the plant ``model``, its ``noise`` and noise ``key``."""

    q0: Any
    model: Any
    noise: Noise
    key: Any


def sample_one(spec, setup, seed, index):
    """Scenario number ``index`` of the study ``(spec, setup, seed)``."""
    key = jax.random.fold_in(jax.random.key(seed), index)
    k_box, k_gauss, k_model, k_noise = jax.random.split(key, 4)
    q0 = jnp.asarray(setup.q0, dtype=jnp.result_type(float))
    box = jnp.asarray(spec.q0_box, q0.dtype)
    q0 = q0 + box * jax.random.uniform(k_box, (3,), q0.dtype, -1.0, 1.0)
    q0 = q0 + jnp.asarray(spec.q0_std, q0.dtype) * jax.random.normal(k_gauss, (3,), q0.dtype)
    leaves, treedef = jax.tree_util.tree_flatten(setup.model)
    factors = 1.0 + spec.mismatch * jax.random.uniform(k_model, (len(leaves),), q0.dtype, -1.0, 1.0)
    model = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(leaf, q0.dtype) * f for leaf, f in zip(leaves, factors)]
    )
    noise = Noise(
        measurement=None if spec.measurement_std is None else jnp.asarray(spec.measurement_std),
        slip=None if spec.slip_std is None else jnp.asarray(spec.slip_std),
    )
    return Scenario(q0=q0, model=model, noise=noise, key=k_noise)


def sample(spec, setup, seed, n, start=0):
    """Scenarios ``start … start+n−1`` as one batched :class:`Scenario` (leading axis n)."""
    indices = jnp.arange(start, start + n)
    return jax.vmap(lambda i: sample_one(spec, setup, seed, i))(indices)


def simulate_scenario(setup, gains, scenario):
    """Run ``setup`` with ``gains`` in one scenario: the plant is the scenario's model, the
    controller keeps the set-up's nominal model. Vmap over ``scenario`` for a batch."""
    has_noise = any(x is not None for x in scenario.noise)
    return setup.run(
        gains=gains,
        q0=scenario.q0,
        model=scenario.model,
        controller_model=setup.options.get("controller_model", setup.model),
        noise=scenario.noise if has_noise else None,
        key=scenario.key if has_noise else None,
    )
