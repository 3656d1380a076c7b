"""Each scenario field is declared once (:mod:`diffwmr.scenario_fields`): the draws of the
fields that predate the declarations are those of the old ``split(key, 6)`` code, bit for bit."""

import os
import pickle
import subprocess
import sys
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr import book
from diffwmr import config as cfg
from diffwmr import scenario_fields as fields
from diffwmr.models import WheelMismatch
from diffwmr.scenarios import ScenarioSpec, sample
from diffwmr.validation import check_range

ROOT = Path(__file__).resolve().parents[1]

SETUP = book.example("3.9")
STANDARD = cfg.scenario_spec(cfg.resolve({}, cfg.SCENARIOS), SETUP)
# every legacy stream in use: the standard conditions with a Gaussian start and reference offsets
FULL = STANDARD._replace(
    q0_std=(0.01, 0.02, 0.03), process_std=(0.01, 0.01, 0.01), reference={"x0": 0.05, "ay": 0.1}
)


def _leaves(tree):
    tree = tree._replace(key=jax.random.key_data(tree.key))
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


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


# --- one declaration, everywhere -----------------------------------------------------------------


def _check_bias(value, setup):
    if value is not None:
        check_range("heading_bias", value, 0.0)


def _draw_bias(h, setup, key, scenario):
    bias = h * jax.random.uniform(key, (), jnp.result_type(float), -1.0, 1.0)
    return scenario._replace(q0=scenario.q0.at[2].add(bias))


BIAS = fields.Field(
    "heading_bias",
    (),
    "rad",
    "half-width of a uniform bias of the start's heading",
    None,
    cfg.number(None, 0, unit="rad"),
    _check_bias,
    lambda value, setup: None if value is None else np.asarray(value, float),
    _draw_bias,
)
EXTENDED = fields.spec_type(fields.FIELDS + (BIAS,), "Extended", "A spec with one field more.")


def test_the_spec_is_the_namedtuple_it_was():
    assert ScenarioSpec._fields == (
        "q0_box",
        "q0_std",
        "measurement_std",
        "slip_std",
        "mismatch",
        "process_std",
        "delay",
        "actuator",
        "reference",
        "delay_time",
    )
    defaults = ((0.0,) * 3, (0.0,) * 3, None, None, 0.0, None, None, None, None, None)
    assert tuple(ScenarioSpec()) == defaults
    copy = pickle.loads(pickle.dumps(FULL))
    assert copy == FULL and type(copy) is ScenarioSpec
    assert type(FULL._replace(delay=(1, 2))) is ScenarioSpec
    assert "    mismatch: the plant's parameters off" in ScenarioSpec.__doc__
    assert (
        "q0_box: (3,) half-widths of a uniform box about the nominal start (m, m, rad)."
        in ScenarioSpec.__doc__
    )
    assert cfg.STANDARD_SCENARIOS == {
        "q0_box": [0.3, 0.3, 2.0],
        "measurement_std": [0.01, 0.01, 0.02],
        "slip_std": [0.05, 0.05],
        "delay": [0, 6],
        "actuator": {"u_max": [0.6, 6.0]},
    }
    assert list(cfg.SCENARIOS) == list(ScenarioSpec._fields)
    assert cfg.SCENARIOS["actuator"] is cfg.ACTUATOR


def test_a_field_declared_once_is_in_the_spec_the_config_the_draw_and_the_docs():
    assert EXTENDED._fields == ScenarioSpec._fields + ("heading_bias",)
    assert EXTENDED().heading_bias is None
    assert (
        "heading_bias: half-width of a uniform bias of the start's heading (rad)."
        in EXTENDED.__doc__
    )

    schema = cfg.scenario_schema(EXTENDED)
    assert schema["heading_bias"] is BIAS.schema and list(schema)[:-1] == list(cfg.SCENARIOS)
    table = cfg.resolve({"heading_bias": 0.5}, schema, "scenarios.")
    spec = cfg.scenario_spec(table, SETUP, EXTENDED)
    assert spec == EXTENDED(*STANDARD, heading_bias=0.5)
    with pytest.raises(
        ValueError, match=r"scenarios.heading_bias must be a finite number >= 0 \(rad\)"
    ):
        cfg.resolve({"heading_bias": -1}, schema, "scenarios.")
    with pytest.raises(ValueError, match="heading_bias"):
        sample(spec._replace(heading_bias=-1.0), SETUP, seed=0, n=4)

    s, base = sample(spec, SETUP, seed=0, n=4), sample(STANDARD, SETUP, seed=0, n=4)
    # the bias drawn from the field's own key, fold_in(scenario key, crc32(name))
    keys = [
        jax.random.fold_in(jax.random.fold_in(jax.random.key(0), i), zlib.crc32(b"heading_bias"))
        for i in range(4)
    ]
    u = np.array([jax.random.uniform(k, (), float, -1.0, 1.0) for k in keys])
    assert np.all(np.abs(u) > 0) and np.all(np.abs(u) < 1)
    np.testing.assert_allclose(s.q0[:, 2], base.q0[:, 2] + 0.5 * u, rtol=0, atol=1e-15)
    # every other draw is the standard spec's, bit for bit
    np.testing.assert_array_equal(s.q0[:, :2], base.q0[:, :2])
    for a, b in zip(_leaves(s._replace(q0=None)), _leaves(base._replace(q0=None))):
        np.testing.assert_array_equal(a, b)
    # and with the field absent the scenarios are the standard ones
    for a, b in zip(_leaves(sample(EXTENDED(*STANDARD), SETUP, 0, 4)), _leaves(base)):
        np.testing.assert_array_equal(a, b)

    rows = fields.docs_rows(EXTENDED._declared)
    assert rows[:-1] == fields.docs_rows()
    meaning = "half-width of a uniform bias of the start's heading (rad)"
    assert rows[-1] == f"| `[scenarios] heading_bias` | – | {meaning} |"


def test_removing_a_field_changes_no_other_draw():
    without = fields.spec_type([f for f in fields.FIELDS if f.name != "mismatch"], "Without", "")
    spec = without(**{f: v for f, v in STANDARD._asdict().items() if f != "mismatch"})
    s, base = sample(spec, SETUP, seed=0, n=4), sample(STANDARD, SETUP, seed=0, n=4)
    assert type(s.model) is type(SETUP.model)  # the nominal plant
    np.testing.assert_array_equal(s.model.L, [SETUP.model.L] * 4)
    for a, b in zip(_leaves(s._replace(model=None)), _leaves(base._replace(model=None))):
        np.testing.assert_array_equal(a, b)


def test_a_field_key_is_its_legacy_stream_or_a_fold_in_of_its_name():
    key = jax.random.fold_in(jax.random.key(7), 3)
    noise, keys = fields.field_keys(
        key, ["q0_box", "q0_std", "mismatch", "delay", "reference", "new"]
    )
    split = jax.random.key_data(jax.random.split(key, 6))
    data = {name: jax.random.key_data(k) for name, k in keys.items()}
    for i, name in enumerate(["q0_box", "q0_std", "mismatch", None, "delay", "reference"]):
        np.testing.assert_array_equal(
            split[i], jax.random.key_data(noise) if name is None else data[name]
        )
    own = jax.random.fold_in(key, zlib.crc32(b"new"))
    np.testing.assert_array_equal(data["new"], jax.random.key_data(own))


def test_the_committed_docs_table_is_the_rendered_one():
    lines = (ROOT / "docs" / "REFERENCE.md").read_text().splitlines()
    rows = fields.docs_rows()
    start = lines.index(rows[0])
    assert lines[start : start + len(rows)] == rows, "paste `python -m diffwmr.scenario_fields`"
    declared = [
        line for line in lines if line.startswith("| `[scenarios") and "n_train" not in line
    ]
    assert declared == rows  # no stale row of a field elsewhere


def test_the_declarations_import_first_too():
    """config builds its [scenarios] tables from the declarations, built with its constructors:
    on first use, so that neither import order meets a half-built module."""
    code = (
        "import diffwmr.scenario_fields as f, diffwmr.config as c\n"
        "print(list(c.SCENARIOS) == [x.name for x in f.FIELDS])"
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.stdout.split() == ["True"], out.stderr
