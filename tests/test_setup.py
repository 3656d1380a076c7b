"""The user's set-up ([setup]): its builder, the reference files, the feasibility check,
the identified model's conditions, and the studies of a result on its own set-up."""

import json
import types

import numpy as np
import pytest

from diffwmr import book, feasibility, identified, user_reference
from diffwmr import config as cfg
from diffwmr.actuators import Actuator
from diffwmr.models import DiffDrive
from diffwmr.montecarlo import config as mc_config
from diffwmr.references import sampled

ISSUE_ROBOT = DiffDrive(L=0.168, r=0.0335)  # issue 39's robot, its nominal model


def _figure_eight_wheels(t, L, r, x0=1.1, y0=0.9, ax=0.7, ay=0.7, period=30.0):
    """The book's figure eight's wheel rates (rad/s) from its closed-form derivatives."""
    w = 2 * np.pi / period
    dx, dy = ax * w * np.cos(w * t), 2 * ay * w * np.cos(2 * w * t)
    ddx, ddy = -ax * w**2 * np.sin(w * t), -4 * ay * w**2 * np.sin(2 * w * t)
    v = np.hypot(dx, dy)
    omega = (dx * ddy - dy * ddx) / (dx**2 + dy**2)
    return (v + omega * L / 2) / r, (v - omega * L / 2) / r


def test_the_figure_eight_beyond_a_wheel_limit_is_refused_with_its_numbers():
    setup = book.example("3.9")
    setup = setup._replace(
        model=ISSUE_ROBOT, options={"actuator": Actuator(wheel_speed_max=7.0)}
    )
    t = np.arange(setup.steps + 1) * setup.dt
    right, left = _figure_eight_wheels(t, ISSUE_ROBOT.L, ISSUE_ROBOT.r)
    peak, fraction = np.max(np.abs(right)), np.mean(np.abs(right) > 7.0)
    assert 9.5 < peak < 10.0 and 0.45 < fraction < 0.55  # the issue's robot cannot do it
    expected = (
        f"the reference needs {peak:.3g} rad/s at the right wheel, above wheel_speed_max = 7 "
        f"for {100 * fraction:.0f} % of the run"
    )
    with pytest.raises(ValueError) as err:
        feasibility.check(setup)
    assert expected in str(err.value) and "--allow-infeasible" in str(err.value)
    assert f"{np.max(np.abs(left)):.3g} rad/s at the left wheel" in str(err.value)
    # allowed: the same sentences come back as warnings; within the limits: none
    assert expected in feasibility.check(setup, allow=True)[0]
    assert feasibility.check(setup, Actuator(wheel_speed_max=10.0)) == []


def _write_csv(path, header, rows):
    lines = [",".join(header)] + [",".join(str(v) for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def _eight_rows(dt=0.05, span=30.0):
    ref = book.example("3.9").reference
    t = np.arange(0, span + dt / 2, dt)
    w = 2 * np.pi / ref.period
    return np.stack([t, ref.x0 + ref.ax * np.sin(w * t), ref.y0 + ref.ay * np.sin(2 * w * t)], 1)


def test_a_csv_trajectory_gives_the_closed_form_feedforward(tmp_path):
    rows = _eight_rows()
    ref = user_reference.trajectory(_write_csv(tmp_path / "ref.csv", "txy", rows))
    assert ref.span == pytest.approx(30.0) and ref.record["rows"] == len(rows)
    t = np.linspace(1.0, 29.0, 57)
    s = sampled(ref.reference, t)
    right, _ = _figure_eight_wheels(t, ISSUE_ROBOT.L, ISSUE_ROBOT.r)
    v, omega = np.asarray(s.v), np.asarray(s.omega)
    wheel = (v + omega * ISSUE_ROBOT.L / 2) / ISSUE_ROBOT.r
    np.testing.assert_allclose(wheel, right, rtol=2e-3, atol=2e-3)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: r.__setitem__((7, 1), np.nan), "line 9: x = 'nan' is not a finite number"),
        (lambda r: r.__setitem__((5, 0), r[3, 0]), "line 7: t = 0.15 s does not follow"),
        (lambda r: r.__setitem__((10, 2), r[10, 2] + 1.0), "line 12: (x, y) = "),
    ],
)
def test_bad_rows_of_a_csv_reference_are_refused_naming_the_line(tmp_path, edit, message):
    rows = _eight_rows()[:40]
    edit(rows)
    path = _write_csv(tmp_path / "bad.csv", "txy", rows)
    with pytest.raises(ValueError) as err:
        user_reference.trajectory(path)
    assert str(err.value).startswith(f"{path}: ") and message in str(err.value)


def test_waypoints_are_timed_within_the_profiles_limits(tmp_path):
    theta = np.linspace(0, 1.5 * np.pi, 12)
    path = _write_csv(tmp_path / "wp.csv", "xy", np.stack([np.cos(theta), np.sin(theta)], 1))
    with pytest.raises(ValueError, match=r"give \[setup.profile\] v_max"):
        user_reference.load(path)
    ref = user_reference.load(path, profile={"v_max": 0.3, "a_max": 0.5})
    assert ref.record["kind"] == "waypoints" and ref.span > 1.5 * np.pi / 0.3
    s = sampled(ref.reference, np.linspace(0.0, ref.span, 400))
    assert np.max(np.abs(np.asarray(s.v))) <= 0.3 * (1 + 1e-6)
    # the start heads between the circle's tangent and the first segment's direction
    assert np.pi / 2 < ref.start[2] < np.pi / 2 + theta[1] / 2
    np.testing.assert_allclose([float(s.x[-1]), float(s.y[-1])], [0.0, -1.0], atol=1e-6)


def test_waypoints_timed_under_a_yaw_rate_limit_never_turn_faster(tmp_path):
    """``[setup.profile] omega_max``: on a unit circle |ω| = |v| / 1 m, so the profile's speed
    is held to omega_max where v_max alone would allow more (away from the spline's ends)."""
    theta = np.linspace(0, 1.5 * np.pi, 12)
    path = _write_csv(tmp_path / "wp.csv", "xy", np.stack([np.cos(theta), np.sin(theta)], 1))
    free = user_reference.load(path, profile={"v_max": 0.3, "a_max": 0.5})
    held = user_reference.load(path, profile={"v_max": 0.3, "a_max": 0.5, "omega_max": 0.15})
    assert held.record["omega_max"] == 0.15 and held.span > free.span
    s = sampled(held.reference, np.linspace(0.0, held.span, 400))
    assert np.max(np.abs(np.asarray(s.omega))) <= 0.15 * (1 + 1e-3)
    s_free = sampled(free.reference, np.linspace(0.0, free.span, 400))
    assert np.max(np.abs(np.asarray(s_free.omega))) > 0.25
    table = cfg.resolve({"profile": {"v_max": 0.3, "a_max": 0.5, "omega_max": 0.15}}, cfg.SETUP)
    assert table["profile"]["omega_max"] == 0.15
    with pytest.raises(ValueError, match="omega_max"):
        user_reference.load(path, profile={"v_max": 0.3, "a_max": 0.5, "omega_max": -1.0})


def test_a_missing_reference_file_is_a_value_error_naming_it(tmp_path):
    """Not a FileNotFoundError from deep inside the reader (the config fuzzer found it)."""
    with pytest.raises(ValueError, match=r"reference '.*nowhere.csv': no such file"):
        user_reference.load(tmp_path / "nowhere.csv")


def test_a_too_short_reference_file_is_refused(tmp_path):
    path = _write_csv(tmp_path / "short.csv", "txy", _eight_rows()[:3])
    with pytest.raises(ValueError, match=r"3 rows; a reference needs at least 4"):
        user_reference.load(path)


def test_the_setup_table_sets_dt_steps_q0_the_laws_ts_and_the_integrator(tmp_path):
    table = cfg.resolve({"dt": 0.02, "q0": [1.0, 0.5, 0.1]}, cfg.SETUP)
    setup, record = cfg.build_setup("3.8", table, controller="feedback_linearization")
    book_setup = book.example("3.8")
    assert setup.dt == 0.02 and setup.controller.dt == 0.02  # the law's Ts
    assert setup.steps == round(book_setup.steps * book_setup.dt / 0.02)
    assert record["q0"] == pytest.approx([1.0, 0.5, 0.1]) and record["steps"] == setup.steps
    assert setup.options["integrator"] == "exact" == record["integrator"]
    # a file reference: its span is the duration, its first pose the start
    path = _write_csv(tmp_path / "ref.csv", "txy", _eight_rows(span=12.0))
    setup, record = cfg.build_setup("3.9", cfg.resolve({"reference": str(path)}, cfg.SETUP))
    assert setup.steps == round(12.0 / 0.033) and record["reference"]["kind"] == "trajectory"
    assert record["reference"]["sha256"] == user_reference.sha256(path)
    assert float(setup.q0[0]) == pytest.approx(1.1) and float(setup.q0[1]) == pytest.approx(0.9)
    too_long = cfg.resolve({"reference": str(path), "duration": 20.0}, cfg.SETUP)
    with pytest.raises(ValueError, match=r"setup.duration = 20 s is longer than the reference"):
        cfg.build_setup("3.9", too_long)


def test_book_examples_keep_euler_and_the_default_tune_uses_exact():
    from tests.tiny_tuning import CONFIG
    from tuning import config as tuning_config
    from tuning.problem import prepare

    assert "integrator" not in book.example("3.9").options  # simulate's default: euler
    settings = prepare(tuning_config.resolve(CONFIG))
    assert settings.setup.options["integrator"] == "exact"
    assert settings.run.setup_record["integrator"] == "exact"
    assert settings.setup.steps == book.example("3.9").steps  # the book's set-up otherwise


MODEL = {
    "model": "diff_drive",
    "params": {"r_right": 0.0335, "r_left": 0.0318, "L": 0.168, "tau": 0.09, "delay": 3.0},
    "std": {"r_right": 1e-4, "r_left": 1e-4, "L": 5e-4},
    "nominal": {"L": 0.168, "r": 0.0335},
    "lag": "continuous",
    "delay_s": 0.06,
    "wheel_speed_max": 7.0,
    "noise_std": {"position": 0.003, "heading": 0.01},
}


def test_an_identified_model_gives_its_delay_in_seconds_its_noise_and_its_wheel_limit():
    plant = identified.from_dict(MODEL)
    table = cfg.resolve({"dt": 0.02, "integrator": "exact"}, cfg.SETUP)
    setup, _ = cfg.build_setup("3.9", table, plant)
    actuator = setup.options["actuator"]
    assert actuator.tau == 0.09  # the physical τ under the exact integrator
    assert actuator.delay == 3 and actuator.wheel_speed_max == 7.0  # 0.06 s in 20 ms steps
    euler, _ = cfg.build_setup("3.9", cfg.resolve({"integrator": "euler"}, cfg.SETUP), plant)
    assert euler.options["actuator"].delay == 2  # 0.06 s / 0.033 s, rounded
    assert euler.options["actuator"].tau == pytest.approx(identified.simulator_tau(plant, 0.033))
    fractional = cfg.build_setup("3.9", cfg.resolve({}, cfg.SETUP), plant)[0]
    assert fractional.options["actuator"].delay == pytest.approx(0.06 / 0.033)
    derived = identified.conditions(plant, 0.033, 3.0)
    assert derived["measurement_std"] == [0.003, 0.003, 0.01]
    old = {k: v for k, v in MODEL.items() if k not in ("delay_s", "wheel_speed_max", "noise_std")}
    assert identified.from_dict(old).delay_s is None  # older files load


def test_explicit_scenario_entries_win_over_the_models_conditions():
    plant = identified.from_dict(MODEL)
    config = {"study": {"n_scenarios": 8}, "scenarios": {"mismatch": {"L": 0.0, "r": 0.3}}}
    config["setup"] = {"integrator": "euler", "feasibility": "warn"}
    given = mc_config.study_from_config(config, model=plant, explicit={"mismatch"})
    assert "9.79 rad/s at the right wheel, above wheel_speed_max = 7" in given.infeasible[0]
    assert given.spec.mismatch == {"L": 0.0, "r": 0.3}
    assert given.conditions_from["mismatch"] == "given"
    assert given.conditions_from["measurement_std"] == "model"
    derived = mc_config.study_from_config(config, model=plant)
    assert derived.spec.mismatch == identified.conditions(plant, 0.033, 3.0)["mismatch"]


def test_a_result_studied_on_another_setup_or_compared_across_setups_is_refused(
    tmp_path, capsys
):
    from diffwmr_cli.commands import montecarlo as command

    record = cfg.build_setup("3.9", cfg.resolve({"dt": 0.02}, cfg.SETUP))[1]
    other = cfg.build_setup("3.9", cfg.resolve({}, cfg.SETUP))[1]
    result = {"controller": "linear_tracking", "example": "3.9", "setup": record}
    study = types.SimpleNamespace(record=other)
    with pytest.raises(ValueError, match=r"tuned for another set-up .*dt: 0.02 vs 0.033"):
        command._check_tuned_for(study, {"a.json": result}, other_setup=False)
    command._check_tuned_for(study, {"a.json": result}, other_setup=True)  # a warning
    b = result | {"config": {"controller_options": {"schedule": "constant"}}}
    with pytest.raises(ValueError, match=r"different set-ups \(controller_options"):
        command._same_setups({"a.json": result, "b.json": b})
    # through the command line: --dt against the result's own, before anything runs
    path = tmp_path / "result.json"
    path.write_text(json.dumps(result | {"gains": {"zeta": 0.9, "g": 85.0}}))
    from diffwmr_cli.app import main

    argv = ["montecarlo", "--gains", str(path), "--dt", "0.033", "--n", "8"]
    assert main(argv + ["--out", str(tmp_path / "mc"), "--no-plots", "--no-progress"]) != 0
    assert "--other-setup" in capsys.readouterr().err
    assert not (tmp_path / "mc" / "summary.json").exists()


def test_a_pole_design_result_is_read_by_its_every_gain():
    setup = book.example("3.8")
    study = types.SimpleNamespace(setup=setup, controller_name=setup.controller.name)
    fields = setup.gains._asdict()
    result = {
        "controller": setup.controller.name,
        "gains": {"wn": 2.0, "zeta": 0.8},  # the design's parameters
        "all_gains": {k: (np.asarray(v) * 1.5).tolist() for k, v in fields.items()},
    }
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        json.dump(result, f)
    gains = mc_config.load_gains(f.name, study)
    for k, v in fields.items():
        np.testing.assert_allclose(np.asarray(getattr(gains, k)), np.asarray(v) * 1.5)


def test_no_verdict_when_neither_gain_set_meets_the_criteria():
    from tuning.report import rejections
    from tuning.verdicts import nothing_meets

    def headline(rate):
        return {"success_rate": rate, "p95_late_error": 1.0, "p99_late_error": 1.0,
                "p99_late_error_ci": [0.9, 1.1], "p95_late_error_ci": [0.9, 1.1],
                "n_diverged": 0}

    comparison = {"a": headline(0.0), "b": headline(0.0025),
                  "success": {"ci": [0.0, 0.01], "mean": 0.0025}, "confidence": 0.95}
    assert "no gain set meets the criteria" in nothing_meets(comparison)
    assert any("no gain set meets" in r for r in rejections(comparison, []))
    comparison["b"] = headline(0.5)
    assert nothing_meets(comparison) is None
    comparison["b"] = headline(0.5) | {"p99_late_error": 1.5}
    assert any("99th-percentile" in r for r in rejections(comparison, []))


def test_a_tune_on_a_csv_reference_is_studied_on_the_same_setup(tmp_path):
    """prepare's set-up record, as result.json holds it, rebuilds the same set-up in a study
    (its reference file by sha256, dt, steps, q0, integrator, conditions)."""
    from tests.tiny_tuning import CONFIG
    from tuning import config as tuning_config
    from tuning.problem import prepare

    path = _write_csv(tmp_path / "ref.csv", "txy", _eight_rows(dt=0.1, span=10.0))
    config = tuning_config.resolve({**CONFIG, "setup": {"reference": str(path), "dt": 0.05}})
    settings = prepare(config)
    assert settings.setup.steps == 200 and settings.run.setup_record["dt"] == 0.05
    result = {
        "controller": "linear_tracking",
        "example": "3.9",
        "setup": settings.run.setup_record,
        "conditions": settings.run.conditions,
        "config": settings.run.config,
    }
    study = mc_config.study_from_config(mc_config.from_result(result))
    assert mc_config.setup_differences(result["setup"], study.record) == []
    assert study.spec == settings.spec
    _write_csv(path, "txy", _eight_rows(dt=0.1, span=9.0))  # the file changed since
    changed = mc_config.study_from_config(mc_config.from_result(result))
    found = mc_config.setup_differences(result["setup"], changed.record)
    assert [f.split(":")[0] for f in found] == ["steps", "reference"]


def test_the_paired_p95_difference_of_a_shift_is_the_shift_and_beside_success():
    from diffwmr.montecarlo.paired_quantile import paired_quantile_difference

    rng = np.random.default_rng(0)
    late = rng.exponential(0.01, 500)

    def result(x, diverged=None):
        d = np.zeros(x.size, bool) if diverged is None else diverged
        return types.SimpleNamespace(metrics={"late_max_error": x}, diverged=d)

    shifted = paired_quantile_difference(result(late), result(late + 0.003))
    assert shifted["difference"] == pytest.approx(0.003)
    assert shifted["ci"] == pytest.approx([0.003, 0.003])  # paired: the shift, no spread
    other = paired_quantile_difference(result(late), result(rng.permutation(late) * 1.2))
    lo, hi = other["ci"]
    assert lo < other["difference"] < hi and hi - lo > 1e-4
    gone = paired_quantile_difference(result(late, late > 0), result(late, late > 0))
    assert gone == {"difference": None, "ci": [None, None]}  # every run diverged in both


def test_a_scenarios_files_mismatch_wins_over_a_results_model_conditions():
    """``montecarlo --gains result.json --scenarios FILE``: the file's ``mismatch = 0`` is
    the user's (it was replaced by the model's ±0.5 % before)."""
    from diffwmr_cli.commands.montecarlo import _explicit_keys

    result = {"conditions": {"mismatch": {"L": 0.005}, "q0_box": [0.1, 0.1, 0.3]},
              "conditions_from": {"mismatch": "model ±3 σ"}}
    raw = mc_config.from_result(result)
    assert _explicit_keys(raw, {"r.json": result}, None) == {"q0_box"}
    given = _explicit_keys(raw, {"r.json": result}, {"scenarios": {"mismatch": 0.0}})
    assert given == {"q0_box", "mismatch"}


def test_a_ros_bags_nav_path_becomes_timed_waypoints(tmp_path):
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    msgs = store.types
    Header, Time = msgs["std_msgs/msg/Header"], msgs["builtin_interfaces/msg/Time"]
    Pose, Point = msgs["geometry_msgs/msg/Pose"], msgs["geometry_msgs/msg/Point"]
    Quaternion, PoseStamped = msgs["geometry_msgs/msg/Quaternion"], msgs[
        "geometry_msgs/msg/PoseStamped"
    ]
    header = Header(stamp=Time(sec=1, nanosec=0), frame_id="map")
    xs = np.linspace(0.0, 2.0, 9)
    poses = [
        PoseStamped(header=header, pose=Pose(position=Point(x=x, y=0.3 * x**2, z=0.0),
                                             orientation=Quaternion(x=0, y=0, z=0, w=1)))
        for x in xs
    ]
    path_msg = msgs["nav_msgs/msg/Path"](header=header, poses=poses)
    bag = tmp_path / "plan"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/plan", "nav_msgs/msg/Path", typestore=store)
        writer.write(conn, 10**9, store.serialize_cdr(path_msg, "nav_msgs/msg/Path"))
    with pytest.raises(ValueError, match=r"no topic /path"):
        user_reference.load(bag, path_topic="/path", profile={"v_max": 0.2, "a_max": 0.5})
    ref = user_reference.load(bag, path_topic="/plan", profile={"v_max": 0.2, "a_max": 0.5})
    assert ref.record["path_topic"] == "/plan" and ref.record["rows"] == 9
    end = ref.reference.sample(ref.span)
    assert float(end.x) == pytest.approx(2.0, abs=1e-6)
    assert float(end.y) == pytest.approx(1.2, abs=1e-6)
