"""Each scenario field is declared once (:mod:`diffwmr.scenario_fields`): the draws of the
fields that predate the declarations are those of the old ``split(key, 6)`` code, bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr import book
from diffwmr import config as cfg
from diffwmr.models import WheelMismatch
from diffwmr.scenarios import sample

SETUP = book.example("3.9")
STANDARD = cfg.scenario_spec(cfg.resolve({}, cfg.SCENARIOS), SETUP)
# every legacy stream in use: the standard conditions with a Gaussian start and reference offsets
FULL = STANDARD._replace(
    q0_std=(0.01, 0.02, 0.03), process_std=(0.01, 0.01, 0.01), reference={"x0": 0.05, "ay": 0.1}
)

# --- the draws before the declarations ---------------------------------------------------------


def _old_draw(spreads, seed, index):
    """The scenario draw of diffwmr before the per-field declarations, for example 3.9 (a
    differential drive, a figure eight): one ``split(key, 6)`` shared by every field, the
    spreads traced as the compiled studies trace them."""
    key = jax.random.fold_in(jax.random.key(seed), index)
    k_box, k_gauss, k_model, k_noise, k_delay, k_ref = jax.random.split(key, 6)
    dtype = jnp.result_type(float)
    q0 = jnp.asarray(SETUP.q0, dtype)
    q0 = q0 + spreads["q0_box"] * jax.random.uniform(k_box, (3,), dtype, -1.0, 1.0)
    q0 = q0 + spreads["q0_std"] * jax.random.normal(k_gauss, (3,), dtype)
    base = SETUP.model
    fields = [f for f in base._fields if getattr(base, f) is not None]
    draws = jax.random.uniform(k_model, (len(fields),), dtype, -1.0, 1.0)
    factors = {f: 1.0 + spreads["mismatch"].get(f, 0.0) * d for f, d in zip(fields, draws)}
    plant = base._replace(**{f: jnp.asarray(getattr(base, f), dtype) * factors[f] for f in fields})
    ref_fields = SETUP.reference._fields
    draws = jax.random.uniform(k_ref, (len(ref_fields),), dtype, -1.0, 1.0)
    offsets = {
        f: getattr(SETUP.reference, f) + h * draws[ref_fields.index(f)]
        for f, h in spreads["reference"].items()
    }
    steps = jax.random.randint(k_delay, (), 0, 7)
    return q0, WheelMismatch(base, plant), k_noise, steps, offsets


def _old_sample(spec, seed, n):
    spreads = {
        "q0_box": np.asarray(spec.q0_box, float),
        "q0_std": np.asarray(spec.q0_std, float),
        "mismatch": {f: np.asarray(h, float) for f, h in spec.mismatch.items()},
        "reference": {f: np.asarray(h, float) for f, h in (spec.reference or {}).items()},
    }
    run = jax.jit(jax.vmap(lambda s, i: _old_draw(s, seed, i), (None, 0)))
    return run(spreads, jnp.arange(n))


# recorded from the code before the declarations (XLA:CPU, the default suite's fast compile;
# XLA's default optimisation rounds q0[1, 1] and full x0[3] one unit in the last place apart)
GOLDEN_Q0 = [
    [0.8954181504964277, 0.9933179984486197, 1.7452162118078371],
    [1.088759813355374, 0.5394937879627624, 1.1407602101812957],
    [1.342023312854265, 0.5804723625643622, 0.38824588773105084],
    [1.1452034805068756, 0.6035802194256514, -0.9048029257197516],
]
GOLDEN_KEY = [
    [4257973933, 3811338087],
    [2488719848, 3371676629],
    [2061185276, 1116525886],
    [831513028, 69952697],
]
GOLDEN_L = [0.19616930383595987, 0.21861301257476795, 0.21507607725792194, 0.18116649978714328]
GOLDEN_R = [0.028672967694953127, 0.029307926991645354, 0.030404269567871567, 0.030490035666295347]
GOLDEN_DELAY = [5, 2, 3, 5]
GOLDEN_FULL_Q0 = [
    [0.8998502480087294, 1.0072945824153714, 1.6996422891975198],
    [1.1014432837105366, 0.5380863974675179, 1.1589856839670072],
    [1.3438980242013365, 0.5741500682315012, 0.3563670986786485],
    [1.1604874050063618, 0.5913765365603417, -0.9038445507595314],
]
GOLDEN_X0 = [1.1340988012043327, 1.0746642784442286, 1.1161024587800579, 1.0671291924470894]
GOLDEN_AY = [0.7878879453525307, 0.7692517058518028, 0.6526271885108047, 0.6558039535129074]
ULP = 3e-16  # the rounding difference of another compile of the same program


def test_the_standard_draws_are_those_before_the_declarations():
    s = sample(STANDARD, SETUP, seed=0, n=4)
    np.testing.assert_allclose(s.q0, GOLDEN_Q0, rtol=0, atol=ULP)
    np.testing.assert_array_equal(jax.random.key_data(s.key), GOLDEN_KEY)
    np.testing.assert_allclose(s.model.plant.L, GOLDEN_L, rtol=0, atol=ULP)
    np.testing.assert_allclose(s.model.plant.r, GOLDEN_R, rtol=0, atol=ULP)
    np.testing.assert_array_equal(s.model.nominal.L, SETUP.model.L)
    np.testing.assert_array_equal(s.actuator.delay.steps, GOLDEN_DELAY)
    assert s.actuator.delay.max_steps == 6 and s.reference is None
    np.testing.assert_array_equal(s.actuator.u_max, [[0.6, 6.0]] * 4)
    np.testing.assert_array_equal(s.noise.measurement, [[0.01, 0.01, 0.02]] * 4)
    np.testing.assert_array_equal(s.noise.slip, [[0.05, 0.05]] * 4)
    assert s.noise.process is None

    full = sample(FULL, SETUP, seed=0, n=4)
    np.testing.assert_allclose(full.q0, GOLDEN_FULL_Q0, rtol=0, atol=ULP)
    np.testing.assert_allclose(full.reference.x0, GOLDEN_X0, rtol=0, atol=ULP)
    np.testing.assert_allclose(full.reference.ay, GOLDEN_AY, rtol=0, atol=ULP)
    np.testing.assert_array_equal(full.reference.ax, [0.7] * 4)
    np.testing.assert_array_equal(full.noise.process, [[0.01, 0.01, 0.01]] * 4)


@pytest.mark.parametrize("spec", [STANDARD, FULL], ids=["standard", "full"])
def test_the_draws_are_the_old_split_draws_bit_for_bit(spec):
    q0, model, key, steps, offsets = _old_sample(spec, 0, 4)
    s = sample(spec, SETUP, seed=0, n=4)
    np.testing.assert_array_equal(s.q0, q0)
    np.testing.assert_array_equal(jax.random.key_data(s.key), jax.random.key_data(key))
    for f in ("L", "r"):
        np.testing.assert_array_equal(getattr(s.model.plant, f), getattr(model.plant, f))
    np.testing.assert_array_equal(s.actuator.delay.steps, steps)
    for f, x in offsets.items():
        np.testing.assert_array_equal(getattr(s.reference, f), x)
