"""The rollout's noise generator (diffwmr._noise): the hash is JAX's Threefry-2x32 bit for bit,
its normals are N(0, 1) and uncorrelated across steps, scenarios, components and seeds, a
scenario's draws are its own, and a σ of zero draws nothing."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend.random import threefry_2x32
from scipy import stats

import diffwmr as dw
from diffwmr import _noise, book
from diffwmr.scenarios import ScenarioSpec, resolve

SCENARIOS, STEPS, COMPONENTS = 64, 400, 5


def test_the_hash_is_jax_threefry_2x32_bit_for_bit():
    rng = np.random.default_rng(0)
    for _ in range(3):
        key = jnp.asarray(rng.integers(0, 2**32, 2, dtype=np.uint32))
        counts = jnp.asarray(rng.integers(0, 2**32, 64, dtype=np.uint32))
        expected = np.asarray(threefry_2x32(key, counts))
        x0, x1 = _noise.threefry2x32(key[0], key[1], counts[:32], counts[32:])
        np.testing.assert_array_equal(np.concatenate([x0, x1]), expected)


def test_key_words_are_the_key_data_of_typed_and_raw_keys():
    key = jax.random.fold_in(jax.random.key(7), 3)
    data = np.asarray(jax.random.key_data(key))
    assert [int(w) for w in _noise.key_words(key)] == list(data)
    assert [int(w) for w in _noise.key_words(jnp.asarray(data))] == list(data)


def _draws(dtype, seed=0, scenarios=SCENARIOS, steps=STEPS):
    """(scenarios, steps, components) normals of scenario keys ``fold_in(key(seed), i)``."""

    def scenario(i):
        words = _noise.key_words(jax.random.fold_in(jax.random.key(seed), i))
        per_step = lambda k: jnp.stack(_noise.normals(words, k, 0, COMPONENTS, dtype))
        return jax.vmap(per_step)(jnp.arange(steps))

    return np.asarray(jax.jit(jax.vmap(scenario))(jnp.arange(scenarios)), np.float64)


@pytest.fixture(scope="module", params=["float32", "float64"])
def draws(request):
    return _draws(request.param)


def test_moments_and_kolmogorov_smirnov_against_the_normal(draws):
    z = draws.ravel()  # 128 000 draws
    n = z.size
    assert abs(z.mean()) < 4 / np.sqrt(n)
    assert abs(z.var() - 1) < 4 * np.sqrt(2 / n)
    assert abs(stats.skew(z)) < 4 * np.sqrt(6 / n)
    assert abs(stats.kurtosis(z)) < 4 * np.sqrt(24 / n)
    assert stats.kstest(z, "norm").pvalue > 1e-3
    for c in range(COMPONENTS):  # every component on its own
        assert stats.kstest(draws[..., c].ravel(), "norm").pvalue > 1e-4


def _max_correlation(a, b):
    a, b = a - a.mean(), b - b.mean()
    return abs((a * b).mean() / (a.std() * b.std()))


def test_no_correlation_across_steps_scenarios_components_or_seeds(draws):
    bound = 4.5 / np.sqrt(draws[:, 1:].size / COMPONENTS)
    for lag in (1, 2):  # neighbouring steps of one scenario
        assert _max_correlation(draws[:, lag:], draws[:, :-lag]) < bound
    assert _max_correlation(draws[1:], draws[:-1]) < bound  # neighbouring scenarios
    per_component = 4.5 / np.sqrt(draws[..., 0].size)
    for i in range(COMPONENTS):  # the components of one step (a pair's cos and sin too)
        for j in range(i):
            assert _max_correlation(draws[..., i], draws[..., j]) < per_component
    other_seed = _draws("float64", seed=1)  # neighbouring seeds, scenario by scenario
    assert _max_correlation(draws, other_seed) < 4.5 / np.sqrt(draws.size)
    # squares too: a Box–Muller pair shares its radius, yet its squares are independent
    assert _max_correlation(draws[..., 0] ** 2, draws[..., 1] ** 2) < per_component


@pytest.fixture(scope="module")
def setup():
    return book.example("3.9")._replace(steps=60)


MEASUREMENT, SLIP = jnp.array([0.01, 0.01, 0.02]), jnp.array([0.05, 0.05])


def test_a_scenario_draws_the_same_alone_as_in_a_batch_jitted_or_not(setup):
    noise = dw.Noise(measurement=MEASUREMENT, slip=SLIP)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(3))
    q0 = jnp.asarray(setup.q0) + jnp.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.3], [0.0, -0.2, 1.0]])
    run = lambda q, k: setup.run(q0=q, noise=noise, key=k).q
    batch = jax.jit(jax.vmap(run))(q0, keys)
    assert not np.array_equal(batch[0], batch[1])
    for i in range(3):  # eager and alone: the same draws (the arithmetic to an ulp)
        np.testing.assert_allclose(run(q0[i], keys[i]), batch[i], rtol=1e-13, atol=1e-13)


def _generator_ops(fn, *args):
    return len(re.findall(r" xor\(", jax.jit(fn).lower(*args).compile().as_text()))


def test_a_zero_sigma_draws_nothing_and_equals_the_noise_free_run(setup):
    key = jax.random.key(3)
    zero = dw.Noise(measurement=np.zeros(3), slip=[0.0, 0.0])
    free = setup.run(q0=setup.q0)
    np.testing.assert_array_equal(setup.run(noise=zero, key=key).q, free.q)
    run = lambda noise: (lambda k: setup.run(noise=noise, key=k).q)
    assert _generator_ops(run(zero), key) == 0
    assert _generator_ops(run(dw.Noise(measurement=MEASUREMENT)), key) > 0
    # a study's zero σ is an absent stage of the scenario, not a σ of zeros
    spec = resolve(ScenarioSpec(measurement_std=(0, 0, 0), slip_std=(0.0, 0.0)), setup)
    assert spec.measurement_std is None and spec.slip_std is None
