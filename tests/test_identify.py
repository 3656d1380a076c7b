"""System identification (diffwmr.identify) and identified plants (diffwmr.identified)."""

import argparse
import contextlib
import functools
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from diffwmr_cli.commands import identify as identify_command

import diffwmr as dw
from diffwmr import actuators, book, identified, scenarios
from diffwmr.controllers import make
from diffwmr.identify import demo, openloop, report, residuals
from diffwmr.identify import fitting as identify
from diffwmr.references import Pose
from experiments.identify import robot

NOMINAL = dw.DiffDrive()
TRUTH = {"r_right": 0.0306, "r_left": 0.0297, "L": 0.21, "tau": 0.12, "delay": 2}
DELAY_S = 0.1  # the truth's delay in seconds: 2 samples of 50 ms (the samples are uneven)
FREE = ("r_right", "r_left", "L", "tau", "delay", "pose")
STARTS = [(0.1, 0.2, 0.3), (-0.5, 1.0, -2.0)]
NOISE = np.array([1e-3, 1e-3, 2e-3])


def _commands(n, seed):
    """Uneven sample times and an exciting (v, ω) command sequence."""
    rng = np.random.default_rng(seed)
    t = np.cumsum(np.r_[0.0, 0.05 * (1 + 0.3 * rng.uniform(-1, 1, n - 1))])
    u = np.stack([0.25 + 0.1 * np.sin(0.9 * t + seed), 1.5 * np.sin(1.3 * t + 2 * seed)], 1)
    return t, u


def _replay(truth, t, u, q0, delay_s, t_u=None, nominal=NOMINAL):
    """The truth's poses at ``t``: the commands ``u`` held from ``t_u`` (default ``t``),
    delayed by ``delay_s`` s."""
    plant, _ = identified.plant("diff_drive", {**truth, "delay": 0}, nominal)
    t_u = t if t_u is None else t_u
    inputs = openloop.delayed_inputs(*map(jnp.asarray, (t, t_u, u)), delay_s, 4)
    return np.asarray(
        openloop.replay_inputs(plant, truth["tau"], jnp.asarray(q0), inputs, jnp.diff(t))
    )


def _truth_log(name, n, seed, truth=TRUTH, q0=None, delay_s=DELAY_S):
    t, u = _commands(n, seed)
    q = _replay(truth, t, u, STARTS[seed % 2] if q0 is None else q0, delay_s)
    return identify.Log(name, t, q, u)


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


def test_the_delay_is_recovered_in_seconds(noiseless_fit):
    fit = noiseless_fit
    assert abs(fit.extra["delay_s"] - DELAY_S) < 1e-9 and fit.std["delay"] < 1e-9
    assert fit.params["delay"] == pytest.approx(DELAY_S / identify.sample_time(logs()))
    costs = fit.delay_cost  # a start at every whole sample: each finds the continuous truth
    assert set(costs) == {0, 1, 2, 3} and max(costs.values()) < 1e-9
    logs_ = [_truth_log("c", 70, 0, delay_s=0.0), _truth_log("d", 55, 1, delay_s=0.0)]
    fit = identify.fit(logs_, free=FREE, max_delay=3)  # the same problem: compiled once
    # a delay on its bound 0 is approached through the positive map (within 0.1 ms in the
    # iterations given), τ taking up the rest
    assert fit.extra["delay_s"] < 1e-4 and abs(fit.params["tau"] / TRUTH["tau"] - 1) < 1e-3


def _noise_study(seeds):
    fits = [identify.fit(_noisy(logs(), s), free=FREE, max_delay=3) for s in seeds]
    names = ("r_right", "r_left", "L", "tau")
    est = np.array([[f.params[n] for n in names] for f in fits])
    std = np.array([[f.std[n] for n in names] for f in fits])
    truth = np.array([TRUTH[n] for n in names])
    assert np.all(np.abs(est - truth) < 3 * std), (est - truth) / std
    assert all(abs(f.extra["delay_s"] - DELAY_S) < 3 * f.extra["delay_s_std"] for f in fits)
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
    for x, y in zip(a[1:4], b[1:4]):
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
    report.write(noiseless_fit, logs(), tmp_path)
    assert (tmp_path / "fit.png").stat().st_size > 10_000
    data = json.loads((tmp_path / "model.json").read_text())
    assert set(data) >= {"model", "params", "std", "nominal", "rms_position", "rms_heading", "logs"}
    assert data["lag"] == "continuous" and data["failures"] == [] and "residual_tests" in data
    fitted = {"r_right", "r_left", "L", "tau", "delay"}
    assert set(data["std_laplace"]) == set(data["std_hac"]) == fitted
    plant = identified.load_model(tmp_path / "model.json")
    assert plant.params == noiseless_fit.params and round(plant.params["delay"]) == 2
    assert data["delay_s"] == pytest.approx(DELAY_S) and data["wheel_speed_max"] is None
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
    # the same as the plant built by hand: nominal conversion, real wheels, lag and delay,
    # the continuous lag handed to the simulator's discrete filter as dt / ln(1 + dt/τ)
    p = noiseless_fit.params
    tau = 0.05 / np.log1p(0.05 / p["tau"])
    assert tuned.options["actuator"].tau == pytest.approx(tau, rel=1e-12)
    real = NOMINAL._replace(L=p["L"], r_right=p["r_right"], r_left=p["r_left"])
    by_hand = dw.simulate(
        dw.models.WheelMismatch(NOMINAL, real),
        ctrl,
        gains,
        jnp.zeros(3),
        Pose(),
        dt=0.05,
        steps=60,
        actuator=dw.Actuator(tau=tau, delay=2),
        controller_model=NOMINAL,
        integrator="rk4",
    )
    np.testing.assert_allclose(run.q, by_hand.q, rtol=0, atol=1e-12)
    # and the fit's replay at one RK4 step per sample is simulate's rollout
    actuator = actuators.resolve(tuned.options["actuator"])
    commands = jnp.broadcast_to(jnp.asarray([0.3, 0.5]), (60, 2))
    replayed = identify.replay(
        tuned.model, actuator, jnp.zeros(3), commands, jnp.full(60, 0.05), 1, lag="discrete"
    )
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
    report.write(noiseless_fit, logs(), tmp_path)
    good = json.loads((tmp_path / "model.json").read_text())
    for change, message in [
        (lambda d: d.update(model="tank"), "model must be one of"),
        (lambda d: d["params"].update(L=-1.0), "must be > 0"),
        (lambda d: d["params"].update(delay=-1.5), r"delay.*\[0, 1000\]"),  # fractional: ok
        (lambda d: d["params"].update(wheelbase=1.0), "unknown params"),
        (lambda d: d["nominal"].update(r=float("nan")), "finite"),
        (lambda d: d["nominal"].update(r_left=0.0), r"nominal\['r_left'\] must be > 0"),
        (lambda d: d.update(lag="zoh"), "lag must be one of"),
    ]:
        data = json.loads(json.dumps(good))
        change(data)
        (tmp_path / "bad.json").write_text(json.dumps(data))
        with pytest.raises(ValueError, match=message):
            identified.load_model(tmp_path / "bad.json")
    old = {k: v for k, v in good.items() if k != "lag"}  # written before the lag was recorded
    assert (
        identified.from_dict(old).lag == "discrete"
        and identified.from_dict(good).lag == "continuous"
    )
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
    identify_command.configure(parser)
    args = parser.parse_args(["--out", str(tmp_path), "--free", "r_right,L"])
    with pytest.raises(ValueError, match="at least one --log"):
        identify_command.run(args)
    args = parser.parse_args(["--out", str(tmp_path), "--log", "x.csv", "--nominal", "L"])
    with pytest.raises(ValueError, match="name=value"):
        identify_command.run(args)
    args = parser.parse_args(["--out", str(tmp_path)])
    assert args.lag == "continuous" and not args.accept_poor_fit
    assert parser.parse_args(["--out", "o", "--lag", "discrete"]).lag == "discrete"
    with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()):
        parser.parse_args(["--out", "o", "--lag", "zoh"])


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
        ref = dw.references.Waypoints(demo._square(clockwise))
        run = dw.simulate(
            nominal, ctrl, gains, jnp.zeros(3), ref, dt=0.05, steps=1300, integrator="rk4"
        )
        k = 650 + int(np.argmin(np.hypot(*np.asarray(run.q[650:, :2]).T)))
        q = identify.replay(plant, None, jnp.zeros(3), run.u[:k], jnp.full(k, 0.05), 10)
        ends.append(np.asarray(q[-1, :2] - run.q[k, :2]))
    c = demo.umbmark(ends[0], ends[1], nominal)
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
    import diffwmr_cli as cli

    from diffwmr import montecarlo as mc
    from tuning import config as tuning_config
    from tuning import problem as tuning_problem

    report.write(noiseless_fit, logs(), tmp_path)
    path = tmp_path / "model.json"
    plant = identified.load_model(path)
    # tune: the model's contents become part of the config (a resume needs no file)
    config = tuning_config.load_config(preset="quick")
    config = tuning_config.resolve({**config, "model": json.loads(path.read_text())})
    settings = tuning_problem.prepare(config)
    assert isinstance(settings.setup.model, dw.models.WheelMismatch)
    np.testing.assert_allclose(settings.setup.model.plant.r_right, plant.params["r_right"])
    assert plant.lag == "continuous"
    # the exact integrator (tune's default) takes the physical τ; euler/rk4 their filter's
    assert settings.setup.options["integrator"] == "exact"
    assert settings.setup.options["actuator"].tau == pytest.approx(plant.actuator.tau)
    rk4 = tuning_config.resolve({**config, "setup": {"integrator": "rk4"}})
    tau = identified.simulator_tau(plant, settings.setup.dt)
    assert tuning_problem.prepare(rk4).setup.options["actuator"].tau == pytest.approx(tau)
    # the standard mismatch perturbs each wheel of an identified plant
    assert set(settings.spec.mismatch) == {"L", "r_right", "r_left"}
    study = mc.study_from_config(mc.PRESETS["quick"], model=plant, mismatch_from_std=3.0)
    # ±3σ of the fit, floored at 0.5 % (the noiseless fit's σ is ~1e-16)
    assert study.spec.mismatch == identified.conditions(plant, study.setup.dt, 3.0)["mismatch"]
    assert set(study.spec.mismatch.values()) == {identified.MISMATCH_FLOOR}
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


# --- a robot of its own: continuous lag, finer integrator (experiments/identify/robot.py) ---

ROBOT_NOMINAL = {"L": NOMINAL.L, "r": NOMINAL.r}
ROBOT_NOISE = (2e-4, 2e-4, 4e-4)  # m, m, rad: a motion-capture system's


@functools.cache
def robot_logs(noise=ROBOT_NOISE):
    """Logs of the NumPy robot (TRUTH: unequal wheels, a 120 ms continuous lag, a 0.1 s
    delay; RK4 at 10 sub-steps of the pose and wheel rates together), uneven samples, step
    commands, noise; the shapes of :func:`logs`, so the fits share one compiled program."""
    out = []
    for i, n in enumerate((70, 55)):
        t, u = robot.commands(n, i, jitter=0.3)
        q = robot.simulate(t, u, {**TRUTH, "delay_s": DELAY_S}, ROBOT_NOMINAL, q0=STARTS[i])
        # (seeds 200 + i: the noise of seeds 100 + i is itself in the heading test's 0.3 % tail)
        out.append(identify.Log(f"robot{i}", t, robot.noisy(q, noise, 200 + i), u))
    return out


def test_the_continuous_replay_is_the_independent_robot():
    """The replay's exact intra-sample lag (4 RK4 sub-steps, the delayed command's mean over
    each, split at a switch inside it) is the NumPy robot's ODE (10 sub-steps, split at
    each switch) to 1e-7 m on uneven samples with a delay of no whole sample; the
    discrete filter, held over each sample, is mm away; with the delay of 2 whole samples
    of uniform samples, the simulator's replay is the same robot to 1e-7 m."""
    for log in robot_logs(noise=(0.0, 0.0, 0.0)):
        continuous = _replay(TRUTH, log.t, log.u, log.q[0], DELAY_S)
        np.testing.assert_allclose(continuous, log.q, rtol=0, atol=1e-7)
    plant, act = identified.plant("diff_drive", TRUTH, NOMINAL)
    t, u = robot.commands(60, 3)
    q = robot.simulate(t, u, TRUTH, ROBOT_NOMINAL)
    args = (jnp.zeros(3), jnp.asarray(u[:-1]), jnp.diff(t), 4)
    continuous = identify.replay(plant, actuators.resolve(act), *args)
    np.testing.assert_allclose(continuous, q, rtol=0, atol=1e-7)
    discrete = identify.replay(plant, actuators.resolve(act), *args, lag="discrete")
    assert np.abs(np.asarray(discrete) - q).max() > 1e-3


@pytest.fixture(scope="module")
def robot_fits():
    return {
        lag: identify.fit(robot_logs(), free=FREE, max_delay=3, lag=lag) for lag in identified.LAGS
    }


def test_continuous_lag_logs_give_the_truth_within_3_sigma(robot_fits):
    fit = robot_fits["continuous"]
    assert fit.lag == "continuous"
    assert abs(fit.extra["delay_s"] - DELAY_S) < 3 * fit.extra["delay_s_std"]
    for name in ("r_right", "r_left", "L", "tau"):
        assert abs(fit.params[name] - TRUTH[name]) < 3 * fit.std[name], (name, fit.params, fit.std)
    assert fit.tests["passed"] and fit.warnings == [] and fit.failures == []
    assert fit.std == fit.std_laplace
    np.testing.assert_allclose(fit.log_noise, ROBOT_NOISE[1:], rtol=0.25)


def test_the_discrete_lag_on_those_logs_takes_half_a_sample_into_the_delay(robot_fits):
    """The simulator's filter, held over each sample, leads the continuous lag by about
    dt/2: with a delay in seconds the fit puts that half sample into the delay, and τ stays
    near the physical one (the filter's pole ``exp(−dt/τ)`` with its hold)."""
    continuous, discrete = robot_fits["continuous"], robot_fits["discrete"]
    dt = np.mean(np.concatenate([np.diff(g.t) for g in robot_logs()]))
    lead = discrete.extra["delay_s"] - continuous.extra["delay_s"]
    assert 0.35 * dt < lead < 0.65 * dt, lead / dt
    assert discrete.params["tau"] == pytest.approx(TRUTH["tau"], rel=0.03)
    assert discrete.failures == []


def test_the_simulator_gets_the_tau_that_drives_it_closest_to_the_continuous_robot():
    """Of the simulator's discrete filters τ_d = τ, τ + dt/2 and dt / ln(1 + dt/τ) (what
    identified.apply hands it), the last keeps its pose (RK4, one step per sample: the
    simulator's rollout) closest to the continuous robot's, for lags shorter and longer
    than the step."""
    plant, _ = identified.plant("diff_drive", TRUTH, NOMINAL)
    model = identified.Identified("diff_drive", plant, dw.Actuator(tau=0.0), NOMINAL, {}, {})
    for tau, dt in ((0.02, 0.05), (0.12, 0.05), (0.06, 0.1)):
        t, u = robot.commands(int(20 / dt), 3, dt=dt)
        q = robot.simulate(t, u, {**TRUTH, "tau": tau}, ROBOT_NOMINAL)
        converted = identified.simulator_tau(
            model._replace(actuator=dw.Actuator(tau=tau), lag="continuous"), dt
        )
        assert identified.simulator_tau(model._replace(actuator=dw.Actuator(tau=tau)), dt) == tau
        error = {}
        for name, tau_d in (("same", tau), ("half", tau + dt / 2), ("log", converted)):
            act = actuators.resolve(dw.Actuator(tau=tau_d, delay=TRUTH["delay"]))
            replayed = identify.replay(
                plant, act, jnp.zeros(3), jnp.asarray(u[:-1]), jnp.diff(t), 1, lag="discrete"
            )
            error[name] = np.sqrt(np.mean((np.asarray(replayed)[:, :2] - q[:, :2]) ** 2))
        assert error["log"] < min(error["same"], error["half"]), (tau, dt, error)


def test_ljung_box_is_its_closed_form_and_chi_square_on_white_noise():
    rng = np.random.default_rng(0)
    e = rng.standard_normal(200)
    d = e - e.mean()
    rho = [sum(d[t] * d[t + k] for t in range(200 - k)) / sum(d * d) for k in range(1, 11)]
    by_hand = 200 * 202 * sum(r * r / (200 - k) for k, r in enumerate(rho, 1))
    assert residuals.ljung_box(e, 10) == pytest.approx(by_hand, rel=1e-12)
    for x in (0.5, 3.0, 12.0):  # χ² tails in closed form: dof 2 and 4
        assert residuals.chi2_sf(x, 2) == pytest.approx(np.exp(-x / 2), rel=1e-12)
        assert residuals.chi2_sf(x, 4) == pytest.approx(np.exp(-x / 2) * (1 + x / 2), rel=1e-12)
    q = np.array([residuals.ljung_box(rng.standard_normal(500), 10) for _ in range(400)])
    assert abs(q.mean() - 10) < 0.8  # χ²(10): mean 10, σ of the mean of 400 draws 0.22
    p = np.array([residuals.chi2_sf(x, 10) for x in q])
    assert 0.02 < np.mean(p < 0.05) < 0.09
    ar = np.zeros(500)
    for t in range(1, 500):
        ar[t] = 0.5 * ar[t - 1] + rng.standard_normal()
    assert residuals.chi2_sf(residuals.ljung_box(ar, 10), 10) < 1e-10


def test_residual_tests_of_a_constant_channel_are_zero_not_nan():
    rng = np.random.default_rng(3)
    errors = [np.c_[rng.standard_normal((60, 2)), np.zeros(60)]]
    out = residuals.tests(errors, [np.c_[rng.standard_normal(60), np.ones(60)]], ("v", "omega"))
    json.dumps(out, allow_nan=False)
    assert out["whiteness"]["heading"]["statistic"] == 0 and out["whiteness"]["heading"]["p"] == 1
    assert out["cross_correlation"]["x~omega"]["dof"] == 0 and out["lags"] == 12


def test_the_input_cross_correlation_test_holds_its_level_for_a_smooth_input():
    """White residuals against an AR(1) input (ρ = 0.9): n ρᵀT⁻¹ρ rejects 5 % at p < 0.05,
    where the plain n Σρ² (no T) rejects about 3 times as often; residuals that follow the
    input fail."""
    rng = np.random.default_rng(1)

    def ar1(n):
        x = np.zeros(n)
        for t in range(1, n):
            x[t] = 0.9 * x[t - 1] + rng.standard_normal()
        return x

    ours, plain = [], []
    for _ in range(300):
        e, u = rng.standard_normal(400), ar1(400)
        statistic, dof = residuals.cross_statistic(e, u, 10)
        ours.append(residuals.chi2_sf(statistic, dof))
        plain.append(
            residuals.chi2_sf(400 * np.sum(residuals.cross_correlation(e, u, 10) ** 2), 10)
        )
    assert 0.02 < np.mean(np.array(ours) < 0.05) < 0.09
    assert np.mean(np.array(plain) < 0.05) > 0.1
    u = ar1(400)
    e = 0.3 * np.r_[0.0, 0.0, u[:-2]] + rng.standard_normal(400)
    assert residuals.chi2_sf(*residuals.cross_statistic(e, u, 10)) < 1e-6
    assert residuals.cross_statistic(e, np.ones(400), 10) == (0.0, 0)


def test_the_sandwich_sigma_holds_for_correlated_residuals_where_laplace_does_not():
    """The mean of AR(1) residuals (ρ = 0.8, three channels): the Laplace σ is √((1−ρ)/(1+ρ))
    = 1/3 of the error's spread, the sandwich σ about all of it; on white residuals both."""
    rng = np.random.default_rng(2)
    n = 300
    jac = np.ones((3 * n, 1))
    for rho, laplace_ratio in ((0.8, (2.5, 3.5)), (0.0, (0.85, 1.15))):
        z_hac, z_laplace = [], []
        for _ in range(200):
            e = np.zeros((n, 3))
            e[0] = rng.standard_normal(3) / np.sqrt(1 - rho**2)
            for t in range(1, n):
                e[t] = rho * e[t - 1] + rng.standard_normal(3)
            mean = e.mean()
            r = (e - mean).ravel()
            inverse = np.array([[1 / (3 * n)]])
            cov, _ = residuals.hac_covariance(jac, r, inverse, 1)
            z_hac.append(mean / np.sqrt(cov[0, 0]))
            z_laplace.append(mean / np.sqrt(r @ r / (3 * n - 1) / (3 * n)))
        assert 0.8 < np.std(z_hac) < 1.3, (rho, np.std(z_hac))
        assert laplace_ratio[0] < np.std(z_laplace) < laplace_ratio[1], (rho, np.std(z_laplace))


def test_assess_names_poor_fits_and_a_delay_at_its_bound():
    noise = (1e-3, 2e-3)
    assert residuals.assess(None, (1.4e-3, 2e-3), noise, 2, 5, True) == ([], [])
    _, failures = residuals.assess(None, (2.44, 2e-3), noise, 2, 5, True)
    assert len(failures) == 1 and "rms position residual 2.44e+03 mm" in failures[0]
    _, failures = residuals.assess(None, (1e-3, 0.5), noise, 2, 5, True)
    assert len(failures) == 1 and "heading" in failures[0]
    _, failures = residuals.assess(None, (1e-3, 2e-3), noise, 5, 5, True)
    assert len(failures) == 1 and "search bound" in failures[0]
    assert residuals.assess(None, (1e-3, 2e-3), noise, 5, 5, False) == ([], [])
    assert residuals.assess(None, (1e-3, 2e-3), noise, 0, 0, True) == ([], [])


def _identify(args):
    import diffwmr_cli as cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["identify", *args])
    return code, out.getvalue(), err.getvalue()


def test_a_non_physical_nominal_is_refused_before_any_work(tmp_path):
    code, _, err = _identify(
        ["--log", str(tmp_path / "absent.csv"), "--nominal", "r_left=-0.03", "--out", str(tmp_path)]
    )
    assert code == 2 and "nominal['r_left'] must be > 0 and <= 10 (m), got -0.03" in err
    assert len(err.strip().splitlines()) == 1


def test_t_in_milliseconds_fails_the_fit_with_exit_3(tmp_path):
    """The README's log format with t in ms: rms metres, delay at its bound — exit 3 and no
    model.json, unless --accept-poor-fit (then model.json says why)."""
    paths = []
    for log in _noisy(logs(), 5):
        path = tmp_path / f"{log.name}.csv"
        _write_csv(path, {**_columns(log), "t": 1000 * log.t})
        paths.append(path)
    common = [arg for p in paths for arg in ("--log", str(p))]
    common += ["--free", ",".join(FREE), "--max-delay", "3", "--out", str(tmp_path / "id")]
    code, out, err = _identify(common)
    assert code == 3, (out, err)
    assert "poor fit: the rms position residual" in err and "t is in seconds" in err
    assert not (tmp_path / "id" / "model.json").exists()
    code, _, err = _identify([*common, "--accept-poor-fit"])
    assert code == 0, err
    data = json.loads((tmp_path / "id" / "model.json").read_text())
    assert data["failures"] and "rms position residual" in data["failures"][0]
