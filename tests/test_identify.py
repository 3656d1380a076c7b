"""System identification (tuning.identify) and identified plants (diffwmr.identified)."""

import argparse
import contextlib
import functools
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import actuators, book, identified, scenarios
from diffwmr.controllers import make
from diffwmr.references import Pose
from tuning import identify, identify_cli

NOMINAL = dw.DiffDrive()
TRUTH = {"r_right": 0.0306, "r_left": 0.0297, "L": 0.21, "tau": 0.12, "delay": 2}
FREE = ("r_right", "r_left", "L", "tau", "delay", "pose")
STARTS = [(0.1, 0.2, 0.3), (-0.5, 1.0, -2.0)]
NOISE = np.array([1e-3, 1e-3, 2e-3])


def _commands(n, seed):
    """Uneven sample times and an exciting (v, ω) command sequence."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(np.r_[0.0, 0.05 * (1 + 0.3 * rng.uniform(-1, 1, n - 1))])
    u = np.stack([0.25 + 0.1 * np.sin(0.9 * t + seed), 1.5 * np.sin(1.3 * t + 2 * seed)], 1)
    return t, u


def _truth_log(name, n, seed, truth=TRUTH, model="diff_drive", nominal=NOMINAL, q0=None):
    t, u = _commands(n, seed)
    plant, act = identified.plant(model, truth, nominal)
    q0 = jnp.asarray(STARTS[seed % 2] if q0 is None else q0)
    q = identify.replay(plant, actuators.resolve(act), q0, jnp.asarray(u[:-1]), jnp.diff(t))
    return identify.Log(name, t, np.asarray(q), u)


@functools.cache
def logs():
    """The two noiseless logs (simulated once, by the first test that reads them, not at
    collection: every pytest-xdist worker collects every file)."""
    return [_truth_log("a", 70, 0), _truth_log("b", 55, 1)]


def _noisy(logs, seed):
    key = jax.random.key(seed)
    return [
        log._replace(
            q=log.q + NOISE * np.asarray(jax.random.normal(jax.random.fold_in(key, i), log.q.shape))
        )
        for i, log in enumerate(logs)
    ]


@pytest.fixture(scope="module")
def noiseless_fit():
    return identify.fit(logs(), free=FREE, max_delay=3)


def test_noiseless_logs_give_the_parameters_to_1e_6(noiseless_fit):
    fit = noiseless_fit
    for name in ("r_right", "r_left", "L", "tau"):
        assert abs(fit.params[name] / TRUTH[name] - 1) < 1e-6, (name, fit.params[name])
    np.testing.assert_allclose(fit.q0, STARTS, atol=1e-8)
    assert fit.rms_position < 1e-8 and fit.rms_heading < 1e-8


def test_the_delay_is_recovered(noiseless_fit):
    assert noiseless_fit.params["delay"] == 2 and noiseless_fit.std["delay"] is None
    costs = noiseless_fit.delay_cost
    assert set(costs) == {0, 1, 2, 3}
    assert all(costs[d] > 1e6 * costs[2] for d in (0, 1, 3))
    no_delay = {**TRUTH, "delay": 0}
    logs = [_truth_log("c", 70, 0, no_delay), _truth_log("d", 55, 1, no_delay)]
    fit = identify.fit(logs, free=FREE, max_delay=3)  # the same problem: compiled once
    assert fit.params["delay"] == 0 and abs(fit.params["tau"] / TRUTH["tau"] - 1) < 1e-6


def _noise_study(seeds):
    fits = [identify.fit(_noisy(logs(), s), free=FREE, max_delay=3) for s in seeds]
    names = ("r_right", "r_left", "L", "tau")
    est = np.array([[f.params[n] for n in names] for f in fits])
    std = np.array([[f.std[n] for n in names] for f in fits])
    truth = np.array([TRUTH[n] for n in names])
    assert np.all(np.abs(est - truth) < 3 * std), (est - truth) / std
    assert all(f.params["delay"] == 2 for f in fits)
    return est, std, truth


def test_noisy_logs_within_3_sigma_and_sigma_matches_the_error():
    est, std, truth = _noise_study(range(3))
    # 3 seeds × 4 parameters: the pooled normalised error is about 1
    ratio = np.sqrt(np.mean(((est - truth) / std) ** 2))
    assert 0.5 < ratio < 2.0, ratio
    # σ scales with the noise: the noise σ estimates recover the injected ones
    fit = identify.fit(_noisy(logs(), 7), free=FREE, max_delay=3)
    np.testing.assert_allclose(fit.sigma, NOISE[1:], rtol=0.15)


@pytest.mark.slow
def test_sigma_agrees_with_the_spread_over_20_noise_seeds():
    est, std, _ = _noise_study(range(20))
    spread = est.std(axis=0, ddof=1)
    assert np.all((spread / std.mean(0) > 1 / 1.5) & (spread / std.mean(0) < 1.5)), spread / std


def _write_csv(path, cols):
    names = list(cols)
    rows = np.stack([np.asarray(cols[n], float) for n in names], 1)
    np.savetxt(path, rows, delimiter=",", header=",".join(names), comments="")


def _columns(log):
    return {
        "t": log.t,
        "x": log.q[:, 0],
        "y": log.q[:, 1],
        "phi": log.q[:, 2],
        "v": log.u[:, 0],
        "omega": log.u[:, 1],
    }


def test_csv_and_npz_read_the_same_run(tmp_path):
    log = logs()[0]
    _write_csv(tmp_path / "run.csv", _columns(log))
    w_right, w_left = NOMINAL.wheel_rates(log.u[:, 0], log.u[:, 1])
    cols = {k: v for k, v in _columns(log).items() if k not in ("v", "omega")}
    np.savez(tmp_path / "run.npz", **cols, wheel_right=w_right, wheel_left=w_left)
    a = identify.read_log(tmp_path / "run.csv")
    b = identify.read_log(tmp_path / "run.npz")
    for x, y in zip(a[1:], b[1:]):
        np.testing.assert_allclose(x, y, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(a.u, log.u, rtol=1e-15)
    assert (a.name, b.name) == ("run.csv", "run.npz")


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c: c.pop("phi"), "missing columns"),
        (lambda c: c.pop("omega"), "missing columns"),
        (lambda c: c["x"].__setitem__(5, np.nan), "column x has NaN"),
        (lambda c: c["t"].__setitem__(4, c["t"][3]), "t must increase"),
        (lambda c: c.update({k: v[:4] for k, v in c.items()}), "at least 5"),
    ],
)
def test_bad_logs_are_refused_naming_the_file(tmp_path, change, message):
    cols = {k: np.array(v) for k, v in _columns(logs()[0]).items()}
    change(cols)
    _write_csv(tmp_path / "bad.csv", cols)
    with pytest.raises(ValueError, match=message) as err:
        identify.read_log(tmp_path / "bad.csv")
    assert "bad.csv" in str(err.value)


def test_unreadable_and_unknown_inputs_are_refused(tmp_path):
    (tmp_path / "text.csv").write_text("t,x,y,phi,v,omega\n0,1,2,3,four,5\n")
    with pytest.raises(ValueError, match="text.csv: line 2, column v: 'four' is not a number"):
        identify.read_log(tmp_path / "text.csv")
    with pytest.raises(ValueError, match="cannot read"):
        identify.read_log(tmp_path / "absent.csv")
    with pytest.raises(ValueError, match="free must name"):
        identify.fit(logs(), free=("r_right", "wheelbase"))
    with pytest.raises(ValueError, match="model must be one of"):
        identify.read_log(tmp_path / "text.csv", model="tank")


def test_model_json_round_trips_into_a_setup_that_simulates(noiseless_fit, tmp_path):
    identify_cli.write(noiseless_fit, logs(), tmp_path)
    assert (tmp_path / "fit.png").stat().st_size > 10_000
    data = json.loads((tmp_path / "model.json").read_text())
    assert set(data) >= {"model", "params", "std", "nominal", "rms_position", "rms_heading", "logs"}
    plant = identified.load_model(tmp_path / "model.json")
    assert plant.params == noiseless_fit.params and plant.params["delay"] == 2
    ctrl = make("constant")
    gains = ctrl.default_gains._replace(v=0.3, omega=0.5)
    setup = dw.Setup(
        "c",
        "constant",
        NOMINAL,
        ctrl,
        gains,
        (0.0, 0.0, 0.0),
        Pose(),
        0.05,
        60,
        {"integrator": "rk4"},
    )
    tuned = identified.apply(setup, plant)
    run = tuned.run()
    # the same as the plant built by hand: nominal conversion, real wheels, lag and delay
    p = noiseless_fit.params
    real = NOMINAL._replace(L=p["L"], r_right=p["r_right"], r_left=p["r_left"])
    by_hand = dw.simulate(
        dw.models.WheelMismatch(NOMINAL, real),
        ctrl,
        gains,
        jnp.zeros(3),
        Pose(),
        dt=0.05,
        steps=60,
        actuator=dw.Actuator(tau=p["tau"], delay=2),
        controller_model=NOMINAL,
        integrator="rk4",
    )
    np.testing.assert_allclose(run.q, by_hand.q, rtol=0, atol=1e-12)
    # and the fit's replay at one RK4 step per sample is simulate's rollout
    actuator = actuators.resolve(tuned.options["actuator"])
    commands = jnp.broadcast_to(jnp.asarray([0.3, 0.5]), (60, 2))
    replayed = identify.replay(tuned.model, actuator, jnp.zeros(3), commands, jnp.full(60, 0.05), 1)
    np.testing.assert_allclose(run.q[:, :2], replayed[:, :2], rtol=0, atol=1e-12)
    assert not np.allclose(run.q, setup.run().q, atol=1e-2)
    # σ → a Monte Carlo mismatch about the identified plant
    spec = scenarios.ScenarioSpec(mismatch=identified.mismatch_from_std(plant, 1e4))
    batch = scenarios.sample(spec, tuned, seed=0, n=16)
    rel = np.asarray(batch.model.plant.r_right) / p["r_right"] - 1
    assert 0 < np.abs(rel).max() <= 1e4 * plant.std["r_right"] / p["r_right"]
    np.testing.assert_array_equal(batch.model.nominal.L, NOMINAL.L)
    out = jax.vmap(lambda s: scenarios.simulate_scenario(tuned, tuned.gains, s))(batch)
    assert np.all(np.isfinite(out.q))


def test_load_model_refuses_bad_files(tmp_path, noiseless_fit):
    identify_cli.write(noiseless_fit, logs(), tmp_path)
    good = json.loads((tmp_path / "model.json").read_text())
    for change, message in [
        (lambda d: d.update(model="tank"), "model must be one of"),
        (lambda d: d["params"].update(L=-1.0), "must be > 0"),
        (lambda d: d["params"].update(delay=1.5), "integer"),
        (lambda d: d["params"].update(wheelbase=1.0), "unknown params"),
        (lambda d: d["nominal"].update(r=float("nan")), "finite"),
    ]:
        data = json.loads(json.dumps(good))
        change(data)
        (tmp_path / "bad.json").write_text(json.dumps(data))
        with pytest.raises(ValueError, match=message):
            identified.load_model(tmp_path / "bad.json")
    car = book.example("3.9")._replace(model=dw.Ackermann())
    with pytest.raises(ValueError, match="identified model is a diff_drive"):
        identified.apply(car, identified.load_model(tmp_path / "model.json"))


def test_ackermann_parameters_from_noiseless_logs():
    nominal = dw.Ackermann(d=0.3)
    truth = {
        "d": 0.33,
        "speed_scale": 0.97,
        "steer_gain": 1.1,
        "steer_offset": 0.02,
        "tau": 0.0,
        "delay": 0,
    }
    logs = []
    for seed in (0, 1):
        t, u = _commands(60, seed)
        alpha = np.asarray(jax.vmap(nominal.steering)(u[:, 0], u[:, 1]))
        plant, act = identified.plant("ackermann", truth, nominal)
        q = identify.replay(
            plant,
            actuators.resolve(act),
            jnp.asarray(STARTS[seed]),
            jnp.stack([u[:-1, 0], alpha[:-1]], 1),
            jnp.diff(t),
        )
        logs.append(identify.Log(str(seed), t, np.asarray(q), np.stack([u[:, 0], alpha], 1)))
    free = ("d", "speed_scale", "steer_gain", "steer_offset", "pose")
    fit = identify.fit(logs, model="ackermann", nominal=nominal, free=free)
    for name in free[:-1]:
        assert abs(fit.params[name] / truth[name] - 1) < 1e-6, (name, fit.params[name])


def test_cli_demo_flags_and_errors(tmp_path):
    parser = argparse.ArgumentParser()
    identify_cli.configure(parser)
    args = parser.parse_args(["--out", str(tmp_path), "--free", "r_right,L"])
    with pytest.raises(ValueError, match="at least one --log"):
        identify_cli.main(args)
    args = parser.parse_args(["--out", str(tmp_path), "--log", "x.csv", "--nominal", "L"])
    with pytest.raises(ValueError, match="name=value"):
        identify_cli.main(args)


@pytest.mark.parametrize(
    "truth, e_d, e_b",
    [
        ({"r_right": 0.03003, "r_left": 0.02997}, 0.03003 / 0.02997, 1.0),
        ({"L": 0.202}, 1.0, 1.01),
    ],
)
def test_umbmark_closed_form_recovers_small_systematic_errors(truth, e_d, e_b):
    """Borenstein & Feng's correction from simulated end errors (no lag, no noise): within
    a few % of the wheel-diameter and track-width errors, each alone (first order)."""
    nominal = dw.DiffDrive()
    plant, _ = identified.plant("diff_drive", truth, nominal)
    ctrl = make("line_segments")
    gains = ctrl.default_gains._replace(K1=5.0, K2=3.0, V0=0.3)
    ends = []
    for clockwise in (True, False):
        ref = dw.references.Waypoints(identify_cli._square(clockwise))
        run = dw.simulate(
            nominal, ctrl, gains, jnp.zeros(3), ref, dt=0.05, steps=1300, integrator="rk4"
        )
        k = 650 + int(np.argmin(np.hypot(*np.asarray(run.q[650:, :2]).T)))
        q = identify.replay(plant, None, jnp.zeros(3), run.u[:k], jnp.full(k, 0.05), 10)
        ends.append(np.asarray(q[-1, :2] - run.q[k, :2]))
    c = identify_cli.umbmark(ends[0], ends[1], nominal)
    # first order: each error alone is recovered; the other picks up a little cross-talk
    # (the law turns its corners while moving)
    for got, want in ((c["E_d"], e_d), (c["E_b"], e_b)):
        if want == 1.0:
            assert abs(got - 1) < 2e-3
        else:
            assert got - 1 == pytest.approx(want - 1, rel=0.02)
    assert c["r_right"] / c["r_left"] == pytest.approx(c["E_d"], rel=1e-12)


def test_identified_plant_without_mismatch_is_the_nominal_one():
    plant, act = identified.plant("diff_drive", {}, NOMINAL)
    ctrl = make("constant")
    run = lambda m, a: (
        dw.simulate(
            m, ctrl, ctrl.default_gains, jnp.zeros(3), Pose(), dt=0.1, steps=20, actuator=a
        ).q
    )
    np.testing.assert_allclose(run(plant, act), run(NOMINAL, None), rtol=1e-14, atol=1e-15)


def test_model_json_reaches_tune_and_montecarlo_through_the_command(noiseless_fit, tmp_path):
    """log → identify → tune → study: the identified plant is the nominal plant of both, and
    its σ sets the study's mismatch (--mismatch-from-std)."""
    from diffwmr import montecarlo as mc
    from tuning import cli
    from tuning import config as tuning_config
    from tuning import problem as tuning_problem

    identify_cli.write(noiseless_fit, logs(), tmp_path)
    path = tmp_path / "model.json"
    plant = identified.load_model(path)
    # tune: the model's contents become part of the config (a resume needs no file)
    config = tuning_config.load_config(preset="quick")
    config = tuning_config.resolve({**config, "model": json.loads(path.read_text())})
    settings = tuning_problem.prepare(config)
    assert isinstance(settings.setup.model, dw.models.WheelMismatch)
    np.testing.assert_allclose(settings.setup.model.plant.r_right, plant.params["r_right"])
    assert settings.setup.options["actuator"].tau == pytest.approx(plant.params["tau"])
    # the standard mismatch perturbs each wheel of an identified plant
    assert set(settings.spec.mismatch) == {"L", "r_right", "r_left"}
    study = mc.study_from_config(mc.PRESETS["quick"], model=plant, mismatch_from_std=3.0)
    assert study.spec.mismatch == identified.mismatch_from_std(plant, 3.0)
    assert study.setup.model == settings.setup.model
    with pytest.raises(ValueError, match="needs --model"):
        mc.study_from_config(mc.PRESETS["quick"], mismatch_from_std=3.0)
    # the command line: one small study of the identified plant
    out = tmp_path / "mc"
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = cli.main(
            [
                "montecarlo",
                "--preset",
                "quick",
                "--n",
                "8",
                "--model",
                str(path),
                "--mismatch-from-std",
                "3",
                "--no-plots",
                "--out",
                str(out),
            ]
        )
    assert code == 0, err.getvalue()
    assert json.loads((out / "summary.json").read_text())["n_scenarios"] == 8
