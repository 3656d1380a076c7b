"""Monte Carlo studies: chunking, sharding, reproducibility, failures, statistics, CLI."""

import json
import math
import textwrap
from typing import NamedTuple

import diffwmr_cli as cli
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book
from diffwmr import montecarlo as mc
from diffwmr.controllers.base import Controller
from diffwmr.metrics import Criteria
from diffwmr.scenarios import ScenarioSpec, sample, scenario_sharding

SETUP = book.example("3.9")._replace(steps=40)
SPEC = ScenarioSpec(
    q0_box=(0.1, 0.1, 0.5),
    measurement_std=(0.01, 0.01, 0.02),
    slip_std=(0.05, 0.05),
    mismatch={"L": 0.1, "r": 0.05},
    delay=(0, 2),
    actuator=dw.Actuator(u_max=(0.8, 10.0)),
)
CRIT = Criteria(tolerance=0.008, settle_time=1.2, bound=2.0)


def _same(a, b):
    np.testing.assert_array_equal(a.success, b.success)
    np.testing.assert_array_equal(a.diverged, b.diverged)
    for f in mc.METRICS:
        np.testing.assert_array_equal(a.metrics[f], b.metrics[f])


def test_chunked_equals_unchunked_and_scenario_i_is_fixed():
    whole = mc.run(SETUP, SPEC, n=37, seed=5, criteria=CRIT, chunk_size=64)
    chunked = mc.run(SETUP, SPEC, n=37, seed=5, criteria=CRIT, chunk_size=8)
    _same(whole, chunked)
    assert 0 < whole.success.sum() < 37  # the study discriminates
    rollout, err = mc.rollouts(SETUP, SPEC, [3, 30], seed=5)  # re-simulated alone
    np.testing.assert_allclose(err.max(axis=1), whole.metrics["max_error"][[3, 30]], rtol=1e-12)
    assert whole.summary() == chunked.summary()  # same seed, same summary
    other = mc.run(SETUP, SPEC, n=37, seed=6, criteria=CRIT, chunk_size=64)
    assert other.summary()["metrics"] != whole.summary()["metrics"]


class _Mode(NamedTuple):
    mode: jax.Array


def _flaky_controller():
    """Feedforward that blows up (NaN) when started right of x = 1.13 and runs away when
    started left of x = 1.07: those scenarios must be reported as diverged failures."""

    def init(gains, q0, reference):
        del gains, reference
        return _Mode(jnp.where(q0[0] > 1.13, 2, jnp.where(q0[0] < 1.07, 1, 0)))

    def step(gains, state, q, reference, t):
        del gains
        ref = reference.sample(t)
        v = jnp.where(state.mode == 2, jnp.nan, jnp.where(state.mode == 1, 5.0, ref.v))
        return jnp.stack([v, jnp.where(state.mode == 0, ref.omega, 0.0)]), state

    return Controller(init, step, ())


def test_diverging_scenarios_are_counted_and_indexed_never_dropped():
    phi0 = float(SETUP.reference.sample(0.0).phi)  # start on the reference
    setup = SETUP._replace(controller=_flaky_controller(), gains=(), q0=(1.1, 0.9, phi0))
    spec = ScenarioSpec(q0_box=(0.05, 0.0, 0.0))
    result = mc.run(
        setup,
        spec,
        n=50,
        seed=0,
        criteria=Criteria(tolerance=0.2, settle_time=0.0, bound=1.0),
        chunk_size=16,
    )
    x0 = np.asarray(sample(spec, setup, 0, 50).q0[:, 0])
    expected = np.flatnonzero((x0 > 1.13) | (x0 < 1.07))
    assert 5 < expected.size < 45
    np.testing.assert_array_equal(result.failures, expected)
    np.testing.assert_array_equal(np.flatnonzero(result.diverged), expected)
    summary = result.summary()
    assert summary["n_failures"] == summary["n_diverged"] == expected.size
    assert summary["failure_indices"] == expected.tolist()
    assert summary["metrics"]["rms_error"]["n_nonfinite"] == int(np.sum(x0 > 1.13))
    assert summary["success_rate"] == 1 - expected.size / 50


def test_wilson_interval_matches_a_hand_computation():
    z = 1.959963984540054
    p, n = 7 / 20, 20
    centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z / (1 + z**2 / n) * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2))
    lo, hi = mc.wilson(7, 20)
    np.testing.assert_allclose([lo, hi], [centre - half, centre + half], rtol=1e-12)
    np.testing.assert_allclose([lo, hi], [0.1811918241, 0.5671457233], rtol=1e-9)  # scipy's
    assert mc.wilson(20, 20)[1] == 1.0 and mc.wilson(0, 20)[0] == 0.0
    assert mc.wilson(20, 20)[0] == pytest.approx(1 / (1 + z**2 / 20))


def test_describe_and_cvar_closed_form():
    values = np.arange(1.0, 101.0)
    d = mc.describe(np.append(values, [np.nan, np.inf]), alpha=0.95)
    assert d["n_nonfinite"] == 2 and d["mean"] == 50.5 and d["p50"] == 50.5
    assert d["cvar"] == np.mean([96, 97, 98, 99, 100])
    np.testing.assert_allclose(d["p95"], np.percentile(values, 95))
    np.testing.assert_allclose(d["std"], values.std(ddof=1))


def test_paired_comparison_of_two_gain_sets_on_the_same_scenarios():
    weak = SETUP.gains._replace(g=5.0)
    a, b, cmp = mc.compare(SETUP, SPEC, SETUP.gains, weak, n=24, seed=3, criteria=CRIT)
    d = b.metrics["rms_error"] - a.metrics["rms_error"]
    m = cmp["metrics"]["rms_error"]
    np.testing.assert_allclose(m["mean"], d.mean(), rtol=1e-12)
    half = 1.959963984540054 * d.std(ddof=1) / np.sqrt(24)
    np.testing.assert_allclose(m["ci"], [d.mean() - half, d.mean() + half], rtol=1e-9)
    assert cmp["success"]["rate_a"] == a.success.mean()
    assert np.all(b.metrics["max_error"] > a.metrics["max_error"])  # g = 5 tracks worse
    assert m["ci"][0] > 0
    self_cmp = mc.paired_comparison(a, a)
    assert self_cmp["metrics"]["max_error"]["ci"] == [0.0, 0.0]


@pytest.fixture(scope="module")
def study():
    return mc.Study(SETUP, SPEC, 8, 3, CRIT, 64, None)


def test_gains_wherever_they_live_share_the_compiled_study(study):
    """Book gains (host numbers) and tuned ones (device arrays committed to the tuner's
    scenario mesh, as `diffwmr tune` hands them to its validation study) run one program."""
    mesh = scenario_sharding().mesh
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    committed = jax.device_put(SETUP.gains._replace(g=60.0), replicated)
    host = SETUP.gains._replace(zeta=np.float64(0.7))
    results = [study(g) for g in (None, committed, host)]
    assert study.fn._cache_size() == 1
    assert not np.array_equal(results[0].metrics["rms_error"], results[1].metrics["rms_error"])


def test_equal_set_ups_and_spreads_of_one_structure_share_the_compiled_study(study):
    """The spreads are inputs of the compiled study, not constants in it, and the study's
    function is kept by the values its set-up holds (diffwmr._memo): a sweep over noise
    levels or mismatch, or the same example built again, traces and compiles once."""
    program = lambda s: s.fn.lower(s.gains(), s.spreads, jnp.uint32(0), 0).as_text()
    wider = SPEC._replace(
        q0_box=(0.3, 0.2, 1.0), measurement_std=(0.03, 0.03, 0.05), mismatch={"L": 0.3, "r": 0.1}
    )
    other_delays = SPEC._replace(delay=(0, 4))  # the command buffer is sized by the delay
    again = book.example("3.9")._replace(steps=40)  # equal values, other objects
    moved = SETUP._replace(reference=SETUP.reference._replace(x0=1.2))
    b, c, d = (
        mc.Study(setup, spec, 8, 3, CRIT, 64, None)
        for setup, spec in ((again, wider), (SETUP, other_delays), (moved, SPEC))
    )
    assert b.fn is study.fn and c.fn is not study.fn and d.fn is not study.fn
    assert program(study) == program(b) != program(c)
    rms = [s().metrics["rms_error"] for s in (study, b, d)]
    assert not np.array_equal(rms[0], rms[1]) and not np.array_equal(rms[0], rms[2])


SHARD_SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert jax.device_count() == 4, jax.devices()
    from tests.test_montecarlo import SETUP, SPEC, CRIT, mc
    r = mc.run(SETUP, SPEC, n=37, seed=5, criteria=CRIT, chunk_size=16)
    np.savez(OUT, success=r.success, diverged=r.diverged, **r.metrics)
    """
)


def test_four_devices_give_the_numbers_of_one(tmp_path, on_cpu_devices):
    out = tmp_path / "four.npz"
    on_cpu_devices(SHARD_SCRIPT.replace("OUT", repr(str(out))), 4)
    four = np.load(out)
    one = mc.run(SETUP, SPEC, n=37, seed=5, criteria=CRIT, chunk_size=16, devices=jax.devices()[:1])
    np.testing.assert_array_equal(four["success"], one.success)
    np.testing.assert_array_equal(four["diverged"], one.diverged)
    # each scenario keeps its own numbers; XLA compiles the per-device programs separately and
    # may round a sum of products (cos φ_ref cos φ + sin φ_ref sin φ) 1 ulp apart
    for f in mc.METRICS:  # (the margin, normalised and 0 at the limit: to 1e-12 of its scale 1)
        atol = 1e-12 if f == "margin" else 1e-14
        np.testing.assert_allclose(four[f], one.metrics[f], rtol=1e-12, atol=atol)


def _write(path, text):
    path.write_text(textwrap.dedent(text))
    return str(path)


# a run's legend label holds its gains file's path: a long one must not squeeze the panels
@pytest.mark.filterwarnings("error:Tight layout not applied")
def test_cli_writes_summary_and_plots_and_reads_tuned_gains(tmp_path, capsys):
    config = _write(
        tmp_path / "mc.toml",
        """
        [study]
        example = "3.9"
        n_scenarios = 24
        seed = 2
        [scenarios]
        q0_box = [0.1, 0.1, 0.3]
        mismatch = {L = 0.1}
        delay = [0, 1]
        [actuator]
        u_max = [1.0, 15.0]
        [criteria]
        tolerance = 0.05
        settle_time = 5.0
    """,
    )
    gains = tmp_path / ("a_long_directory_name_" * 3) / "tuned.json"
    gains.parent.mkdir()
    gains.write_text(json.dumps({"controller": "linear_tracking", "gains": {"g": 60.0}}))
    out = tmp_path / "out"
    args = ["montecarlo", "--config", config, "--gains", str(gains), "--out", str(out)]
    assert cli.main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_scenarios"] == 24 and summary["gains"] == {"zeta": 0.9, "g": 60.0}
    assert 0 <= summary["success_ci"][0] <= summary["success_rate"] <= summary["success_ci"][1]
    assert set(summary["metrics"]["rms_error"]) >= {"mean", "std", "p50", "p95", "p99"}
    assert (out / "fan.png").stat().st_size > 0 and (out / "metrics.png").stat().st_size > 0
    assert np.load(out / "metrics.npz")["rms_error"].shape == (24,)


@pytest.mark.parametrize(
    "toml, gains, match",
    [
        ("[scenarios]\nq0_boxx = [0.1, 0.1, 0.1]\n", None, "unknown config key scenarios.q0_boxx"),
        ("[scenarios]\ndelay = [0.5, 2]\n", None, r"scenarios.delay must be \[lo, hi\] integers"),
        ("[criteria]\ntolerance = 'tight'\n", None, "criteria.tolerance must be a number"),
        ("[sim]\nn = 3\n", None, r"unknown config section \[sim\]"),
        ("[scenarios]\nmismatch = {d = 0.1}\n", None, "mismatch parameter 'd' is not one of"),
        (
            "[study]\ncontroller = 'linear_tracking'\n",
            {"controller": "nonlinear_tracking", "gains": {"g": 1.0}},
            "controller is 'linear",
        ),
        ("", {"controller": "linear_tracking", "gains": {"K": 1.0}}, r"unknown gains \['K'\]"),
    ],
)
def test_cli_refuses_bad_configs_and_gains_with_one_line(tmp_path, capsys, toml, gains, match):
    args = ["montecarlo", "--config", _write(tmp_path / "c.toml", toml), "--out", str(tmp_path)]
    if gains is not None:
        (tmp_path / "g.json").write_text(json.dumps(gains))
        args += ["--gains", str(tmp_path / "g.json")]
    assert cli.main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("diffwmr montecarlo: error:")
    assert __import__("re").search(match, err), err


def test_presets_are_valid_and_sized():
    assert mc.study_from_config(mc.PRESETS["quick"]).n >= 1000
    study = mc.study_from_config(mc.PRESETS["default"])
    assert study.n == 100_000 and study.controller_name == "linear_tracking"
