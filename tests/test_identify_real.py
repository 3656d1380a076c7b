"""Identification from logs shaped like real ones (issue 41, issue 40's identification
items, issue 39's saturation): map-frame corrections (windows), coarse header stamps and
interleaved pose sources in bags, commands on their own clock and rate, delays in seconds,
duplicates, a failed --force, bag sizes, a forgotten --nominal, wheel saturation. The robot
is experiments/identify/robot.py (NumPy, independent of diffwmr's replay)."""

import importlib.util
import json
import types

import numpy as np
import pytest

from diffwmr import identified
from diffwmr.identify import bags, diagnose, solver, windows
from diffwmr.identify import fitting as identify
from experiments.identify import robot
from tests.cli_run import run as run_cli

needs_rosbags = pytest.mark.skipif(
    importlib.util.find_spec("rosbags") is None, reason="rosbags is not installed"
)
TRUTH = {**robot.ISSUE_ROBOT, "delay_s": 0.05}  # one 50 ms sample of delay, in seconds
NOMINAL = identified.nominal_model("diff_drive", robot.ISSUE_NOMINAL)
NOISE = (1e-3, 1e-3, 2e-3)
NAMES = ("r_right", "r_left", "L", "tau")
ONE_START = [{"tau": 0.1}]  # (× every whole sample of delay): the fast tests' fits


def map_frame_log(seconds, seed=0):
    """A 20 Hz log of ``seconds`` whose logged poses are corrected every 30 s by a rigid
    shift (map-frame localisation), with noise (:func:`robot.map_frame_run`)."""
    return identify.Log(f"map{seed}", *robot.map_frame_run(seconds, seed))


def _within(fit, rel, sigmas, tau_rel=None):
    """Each geometric parameter within ``rel`` of the truth and ``sigmas`` σ; τ and the
    delay within ``sigmas`` σ (and τ within ``tau_rel``, if given)."""
    for name in NAMES:
        off = fit.params[name] - TRUTH[name]
        bound = {"tau": tau_rel or np.inf}.get(name, rel) * TRUTH[name]
        assert abs(off) < bound and abs(off) < sigmas * fit.std[name], (
            name,
            fit.params[name],
            fit.std[name],
        )
    off = fit.extra["delay_s"] - TRUTH["delay_s"]
    assert abs(off) < sigmas * fit.extra["delay_s_std"] + 1e-4, fit.extra


def test_a_map_frame_log_is_cut_at_its_frame_jumps_and_fits_to_1_percent():
    """24 s corrected every 8 s (the ten-minute log's fast twin): windows cut at the
    corrections, each from its own pose; r and L within 1 % and 3 σ, τ and the delay
    within 3 σ."""
    log = identify.Log("map", *robot.map_frame_run(24.0, 0, every=8.0))
    fit = identify.fit([log], "diff_drive", NOMINAL, max_delay=2, starts=ONE_START)
    cuts = [w["first"] for w in fit.extra["windows"]]
    corrected = np.searchsorted(log.t, [8.0, 16.0])  # the first shifted poses
    assert set(corrected) <= set(cuts), (corrected, cuts)
    _within(fit, 0.01, 3.0)
    assert fit.failures == [] and fit.rms_position < 2e-3
    assert fit.extra["explained_motion"] > 0.999


@pytest.mark.slow
def test_a_ten_minute_map_frame_log_fits_to_1_percent_and_2_sigma():
    fit = identify.fit([map_frame_log(600.0, seed=1)], "diff_drive", NOMINAL, max_delay=2)
    assert len(fit.extra["windows"]) >= 60
    _within(fit, 0.01, 2.0, tau_rel=0.01)
    assert fit.failures == []


@pytest.mark.slow  # the fast twin: the windows of the map-frame test
def test_windows_agree_with_a_single_replay_where_one_fits():
    """A 40 s odometry log (no corrections): four windows or one, the same estimates
    within 3 σ (one replay of 40 s needs the delay held at each start first: without it
    r_right came out 15 σ off)."""
    t, u = robot.commands(801, 3)
    q = robot.noisy(robot.simulate(t, u, TRUTH, robot.ISSUE_NOMINAL), NOISE, 7)
    log = identify.Log("odom", t, q, u)
    one = identify.fit([log], "diff_drive", NOMINAL, max_delay=2, window=None)
    four = identify.fit([log], "diff_drive", NOMINAL, max_delay=2, window=10.0)
    assert len(one.extra["windows"]) == 1 and len(four.extra["windows"]) == 4
    for name in NAMES:
        assert abs(one.params[name] - four.params[name]) < 3 * four.std[name], name
        assert four.std[name] >= 0.99 * one.std[name]  # the poses take some information


@pytest.mark.slow  # the fast twin: test_the_huber_loss_is_its_closed_form
def test_an_isolated_outlier_does_not_move_the_parameters():
    """The Huber loss: one pose 5 cm off leaves the estimates within 0.2 σ of the clean
    fit's (a squared loss moves them by several σ)."""
    t, u = robot.commands(401, 4)
    q = robot.noisy(robot.simulate(t, u, TRUTH, robot.ISSUE_NOMINAL), NOISE, 8)
    clean = identify.fit([identify.Log("a", t, q, u)], "diff_drive", NOMINAL, max_delay=2)
    q = q.copy()
    q[200, 0] += 0.05
    dirty = identify.fit([identify.Log("a", t, q, u)], "diff_drive", NOMINAL, max_delay=2)
    for name in NAMES:
        assert abs(dirty.params[name] - clean.params[name]) < 0.2 * clean.std[name], name


def test_the_huber_loss_is_its_closed_form():
    z = np.linspace(-10, 10, 201)
    np.testing.assert_allclose(np.asarray(solver.huber(z)) ** 2 / 2, _huber_loss(z), atol=1e-12)
    slope = np.gradient(np.asarray(solver.huber(z)) ** 2 / 2, z)  # ψ(z): clipped at ±c
    assert np.abs(slope).max() <= solver.HUBER + 0.11


def _huber_loss(z, c=solver.HUBER):
    """Huber's ρ (Huber 1964), written out."""
    a = np.abs(z)
    return np.where(a <= c, 0.5 * z**2, c * a - 0.5 * c**2)


def test_a_log_that_interleaves_two_sources_is_refused_by_name():
    t, u = robot.commands(201, 5)
    q = robot.simulate(t, u, TRUTH, robot.ISSUE_NOMINAL)
    q[1::2, :2] += (1.3, 0.0)  # every other pose from a frame 1.3 m away
    message = r"log two: 200 of 200 pose steps jump .*median 1.3 m.* interleave"
    with pytest.raises(ValueError, match=message):
        identify.fit([identify.Log("two", t, q, u)], "diff_drive", NOMINAL)


def test_nominal_drift_names_the_parameter():
    fit = types.SimpleNamespace(
        model="diff_drive",
        nominal=identified.nominal_model("diff_drive", {}),
        free=("r_right", "r_left", "L"),
        params={"r_right": 0.0306, "r_left": 0.0287, "L": 0.2098},
    )
    assert diagnose.nominal_drift(fit) == []
    fit.params["L"] = 0.3
    (text,) = diagnose.nominal_drift(fit)
    assert text.startswith("the fit moves L +50 % from the nominal 0.2 (to 0.3): the nominal")
    assert "--nominal L=…,r=…" in text


def test_saturation_is_named_where_the_residuals_concentrate_on_the_largest_commands():
    rng = np.random.default_rng(0)
    effort = rng.uniform(0, 10, 400)  # rad/s asked of the wheels over each increment
    replayed = np.c_[0.05 * effort, 0 * effort]  # the model's 1 s increments (m)
    logged = replayed + 1e-3 * rng.standard_normal(replayed.shape)
    fit = types.SimpleNamespace(model="car")
    assert diagnose.saturation(fit, [], effort, logged, replayed, None) == []
    logged[:, 0] = np.minimum(logged[:, 0], 0.05 * 8.5)  # the wheels top out at 8.5 rad/s
    (text,) = diagnose.saturation(fit, [], effort, logged, replayed, None)
    assert "commands probably exceed what the wheels deliver (wheel saturation)" in text


@pytest.mark.slow  # the fast twin: test_nominal_drift_names_the_parameter
def test_a_forgotten_nominal_says_the_nominal_is_wrong():
    """Wheel-rate commands (their radii absolute) fitted with the default nominal (L 0.2,
    r 0.03) of a robot with r ≈ 0.05, L ≈ 0.31: the fit says the nominal is wrong."""
    t, u = robot.commands(301, 6)
    q = robot.noisy(robot.simulate(t, u, TRUTH, robot.ISSUE_NOMINAL), NOISE, 9)
    w_right, w_left = NOMINAL.wheel_rates(u[:, 0], u[:, 1])  # what the robot's wheels got
    default = identified.nominal_model("diff_drive", {})
    u_default = np.stack(default.from_wheel_rates(w_right, w_left), 1)
    fit = identify.fit([identify.Log("a", t, q, u_default)], max_delay=2)
    drift = [w for w in fit.warnings if "the nominal model is probably wrong" in w]
    assert len(drift) == 3 and "--nominal L=…,r=…" in drift[0]
    assert abs(fit.params["r_right"] / TRUTH["r_right"] - 1) < 0.01  # absolute radii


@pytest.mark.slow
def test_wheel_saturation_is_named():
    """Wheels that top out at 7 rad/s under commands asking up to ~12: the fit says the
    wheels saturate (with and without --wheel-speed-max); the unsaturated robot does not."""
    t, u = robot.commands(601, 7)
    u = u * (1.6, 1.0)
    q = robot.simulate(t, u, TRUTH, robot.ISSUE_NOMINAL, wheel_max=7.0)
    log = identify.Log("sat", t, robot.noisy(q, NOISE, 10), u)
    fit = identify.fit([log], "diff_drive", NOMINAL, max_delay=2)
    assert any("saturation" in w for w in fit.warnings), fit.warnings
    told = identify.fit([log], "diff_drive", NOMINAL, max_delay=2, wheel_speed_max=7.0)
    assert any("--wheel-speed-max 7 rad/s" in w for w in told.warnings)
    assert told.extra["wheel_speed_max"] == 7.0
    q = robot.simulate(t, u, TRUTH, robot.ISSUE_NOMINAL)
    plain = log._replace(q=robot.noisy(q, NOISE, 10))
    free = identify.fit([plain], "diff_drive", NOMINAL, max_delay=2)
    assert not any("saturat" in w for w in free.warnings), free.warnings


@pytest.mark.slow  # the fast twin: the 1 ms offset bag (a delay in seconds)
def test_logs_at_two_rates_share_one_delay_in_seconds():
    """The same robot (τ 0.05 s, a 40 ms delay) logged at 50 Hz and at 25 Hz, fitted
    together: the delay 40 ms and τ 0.05 (one integer delay of samples cannot be both)."""
    truth = {**TRUTH, "tau": 0.05, "delay_s": 0.04}
    logs = []
    for dt, seed in ((0.02, 11), (0.04, 12)):
        t, u = robot.commands(int(16 / dt) + 1, seed, dt)
        q = robot.noisy(robot.simulate(t, u, truth, robot.ISSUE_NOMINAL), NOISE, seed)
        logs.append(identify.Log(f"{dt}", t, q, u))
    fit = identify.fit(logs, "diff_drive", NOMINAL, max_delay=3)
    assert abs(fit.extra["delay_s"] - 0.04) < 3 * fit.extra["delay_s_std"] + 5e-4, fit.extra
    assert abs(fit.params["tau"] - 0.05) < 3 * fit.std["tau"], fit.params
    assert fit.params["delay"] == pytest.approx(0.04 / identify.sample_time(logs), rel=0.05)


# --- bags ---------------------------------------------------------------------------------


def write_bag(path, t_pose, q, t_cmd, u, stamps=None, cmd_stamps=None, frames=None):
    """A ROS 1 bag: ``/location`` PoseStamped at receive times ``t_pose`` (s) with header
    stamps ``stamps`` (default the same) and ``frames``; ``/velocity`` TwistStamped
    commands ``u`` at ``t_cmd`` (stamps ``cmd_stamps``)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    T = store.types
    ns = lambda s: int(round(1e9 * (1000.0 + s)))

    def header(stamp, frame):
        time = T["builtin_interfaces/msg/Time"](sec=ns(stamp) // 10**9, nanosec=ns(stamp) % 10**9)
        return T["std_msgs/msg/Header"](seq=0, stamp=time, frame_id=frame)

    def vec(x=0.0, z=0.0):
        return T["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=z)

    stamps = t_pose if stamps is None else stamps
    cmd_stamps = t_cmd if cmd_stamps is None else cmd_stamps
    frames = ["map"] * len(t_pose) if frames is None else frames
    stream = []
    for k in range(len(t_pose)):
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=q[k, 0], y=q[k, 1], z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=np.sin(q[k, 2] / 2), w=np.cos(q[k, 2] / 2)
            ),
        )
        msg = T["geometry_msgs/msg/PoseStamped"](header=header(stamps[k], frames[k]), pose=pose)
        stream.append((ns(t_pose[k]), "/location", msg))
    for k in range(len(t_cmd)):
        twist = T["geometry_msgs/msg/Twist"](linear=vec(x=u[k, 0]), angular=vec(z=u[k, 1]))
        msg = T["geometry_msgs/msg/TwistStamped"](header=header(cmd_stamps[k], ""), twist=twist)
        stream.append((ns(t_cmd[k]), "/velocity", msg))
    kinds = {
        "/location": "geometry_msgs/msg/PoseStamped",
        "/velocity": "geometry_msgs/msg/TwistStamped",
    }
    with Writer(path) as writer:
        conns = {k: writer.add_connection(k, v, typestore=store) for k, v in kinds.items()}
        for stamp, topic, msg in sorted(stream, key=lambda m: m[0]):
            writer.write(conns[topic], stamp, store.serialize_ros1(msg, kinds[topic]))
    return path


TOPICS = dict(odom="/location", cmd="/velocity")


def _robot_run(seconds, dt_pose, dt_cmd, truth, seed, offset=0.0):
    """Poses every ``dt_pose`` s of the robot driven by commands every ``dt_cmd`` s that
    reach it ``offset`` s after the pose times' grid (their stamps)."""
    t_cmd, u = robot.commands(int(round(seconds / dt_cmd)) + 1, seed, dt_cmd)
    t_cmd = t_cmd + offset
    t = np.arange(int(round(seconds / dt_pose)) + 1) * dt_pose
    q = robot.simulate(t, u, truth, robot.ISSUE_NOMINAL, t_u=t_cmd)
    return t, robot.noisy(q, NOISE, seed), t_cmd, u


@needs_rosbags
def test_whole_second_header_stamps_fall_back_to_receive_times(tmp_path):
    t, q, t_cmd, u = _robot_run(8.0, 0.02, 0.02, TRUTH, 13)
    path = write_bag(
        tmp_path / "coarse.bag", t, q, t_cmd, u, stamps=np.floor(t), cmd_stamps=np.floor(t_cmd)
    )
    with pytest.warns(UserWarning, match=r"/location: header stamps repeat or go back in 392 of"):
        (log,) = bags.read_bag(path, **TOPICS)
    with pytest.warns(UserWarning, match="using receive times"):
        bags.read_bag(path, **TOPICS)
    np.testing.assert_allclose(log.t, t, atol=1e-9)
    with pytest.raises(ValueError, match="--clock header cannot time it; --clock receive"):
        bags.read_bag(path, **TOPICS, clock="header")
    (log,) = bags.read_bag(path, **TOPICS, clock="receive")
    np.testing.assert_allclose(log.t, t, atol=1e-9)


@needs_rosbags
def test_a_pose_topic_of_two_frames_is_refused_by_name(tmp_path):
    t, q, t_cmd, u = _robot_run(4.0, 0.02, 0.02, TRUTH, 14)
    frames = ["map" if k % 2 else "odom" for k in range(len(t))]
    path = write_bag(tmp_path / "frames.bag", t, q, t_cmd, u, frames=frames)
    with pytest.raises(ValueError, match=r"topic /location: its poses come in 2 frames, map \(100"):
        bags.read_bag(path, **TOPICS)
    q = q.copy()
    q[1::2, :2] += (1.3, 0.0)  # two sources, no frame_id to tell them apart
    path = write_bag(tmp_path / "jumps.bag", t, q, t_cmd, u, frames=[""] * len(t))
    with pytest.raises(ValueError, match=r"topic /location: 200 of 200 pose steps jump .*1\.3"):
        bags.read_bag(path, **TOPICS)


def _offset_bag_fit(folder, dt_pose, offset):
    """The fit of a bag of the robot with a 60 ms delay and τ 0.05 s, its /velocity at
    50 Hz stamped ``offset`` s after the poses' grid, its poses every ``dt_pose`` s."""
    truth = {**TRUTH, "tau": 0.05, "delay_s": 0.06}
    t, q, t_cmd, u = _robot_run(8.0, dt_pose, 0.02, truth, 15, offset)
    logs = bags.read_bag(write_bag(folder / "run.bag", t, q, t_cmd, u), **TOPICS)
    return truth, identify.fit(logs, "diff_drive", NOMINAL, max_delay=4, starts=ONE_START)


@needs_rosbags
def test_a_1_ms_stamp_offset_moves_the_delay_by_1_ms_at_most(tmp_path):
    """/velocity stamped 1 ms after each pose (50 Hz): the commands act from their own
    times, the delay is continuous: 60 ms less the 1 ms, not a whole sample off."""
    truth, fit = _offset_bag_fit(tmp_path, 0.02, 0.001)
    assert abs(fit.extra["delay_s"] - truth["delay_s"]) <= 1e-3 + 3 * fit.extra["delay_s_std"]
    assert abs(fit.params["tau"] - truth["tau"]) < 3 * fit.std["tau"], fit.params
    assert abs(fit.params["L"] - truth["L"]) < 3 * fit.std["L"]


@needs_rosbags
@pytest.mark.slow  # the fast twin: the 1 ms offset bag (commands held from their own times)
def test_commands_faster_than_the_poses_give_the_true_tau(tmp_path):
    truth, fit = _offset_bag_fit(tmp_path, 0.04, 0.0)  # /velocity 50 Hz, poses 25 Hz
    assert abs(fit.params["tau"] - truth["tau"]) < 3 * fit.std["tau"], (fit.params, fit.std)
    assert abs(fit.extra["delay_s"] - truth["delay_s"]) < 3 * fit.extra["delay_s_std"] + 5e-4


@needs_rosbags
def test_message_counts_are_read_from_the_index_before_deserialising(tmp_path, monkeypatch):
    t, q, t_cmd, u = _robot_run(2.0, 0.02, 0.02, TRUTH, 16)
    path = write_bag(tmp_path / "big.bag", t, q, t_cmd, u)
    monkeypatch.setattr(bags, "MAX_SAMPLES", 100)
    from rosbags.highlevel import AnyReader

    def refuse(*args, **kwargs):
        raise AssertionError("deserialised")

    monkeypatch.setattr(AnyReader, "deserialize", refuse)
    with pytest.raises(ValueError, match=r"topic /location holds 101 messages; a log holds at"):
        bags.read_bag(path, **TOPICS)


# --- the command --------------------------------------------------------------------------


def _csv(path, log):
    rows = np.column_stack([log.t, log.q, log.u])
    np.savetxt(path, rows, delimiter=",", header="t,x,y,phi,v,omega", comments="")
    return str(path)


def test_a_log_given_twice_is_refused(tmp_path):
    t, u = robot.commands(50, 17)
    log = identify.Log("a", t, robot.simulate(t, u, TRUTH, robot.ISSUE_NOMINAL), u)
    path = _csv(tmp_path / "run.csv", log)
    (tmp_path / "copy.csv").write_bytes((tmp_path / "run.csv").read_bytes())
    for other in (path, f"{tmp_path}/./run.csv", str(tmp_path / "copy.csv")):
        argv = ["identify", "--log", path, "--log", other, "--out", str(tmp_path / "o")]
        code, _, err = run_cli(argv)
        assert code == 2 and "are the same log" in err and "shrinks every σ by √2" in err


def test_a_failed_forced_fit_leaves_no_earlier_model(tmp_path):
    out = tmp_path / "id"
    out.mkdir()
    for name in ("model.json", "fit.png"):
        (out / name).write_text("an earlier run's")
    t, u = robot.commands(60, 18)
    q = robot.noisy(robot.simulate(t, u, TRUTH, robot.ISSUE_NOMINAL), NOISE, 18)
    path = _csv(tmp_path / "ms.csv", identify.Log("ms", 1000 * t, q, u))  # t in ms: a poor fit
    argv = ["identify", "--log", path, "--out", str(out), "--force", "--window", "0"]
    code, printed, err = run_cli(argv)
    assert code == 3, err
    assert not (out / "model.json").exists() and not (out / "fit.png").exists()
    assert "nominal diff_drive: L=0.2, r=0.03 (the model's default: --nominal L=…" in printed
    assert "warning: no --nominal: the radii and the track width are fitted" in printed
    path = _csv(tmp_path / "s.csv", identify.Log("s", t, q, u))
    argv = ["identify", "--log", path, "--out", str(out), "--window", "0"]
    argv += ["--wheel-speed-max", "20"]
    code, printed, err = run_cli([*argv, "--max-delay", "2", "--nominal", "L=0.3,r=0.05"])
    assert code == 0, err
    assert "nominal diff_drive: L=0.3, r=0.05 (--nominal)" in printed
    data = json.loads((out / "model.json").read_text())
    assert data["wheel_speed_max"] == 20.0
    assert abs(data["delay_s"] - 0.05) < 3 * data["delay_s_std"]  # a delay in seconds
    assert identified.from_dict(data).params["delay"] == data["params"]["delay"]
    code, _, err = run_cli([*argv, "--wheel-speed-max", "-1", "--force"])
    assert code == 2 and "--wheel-speed-max must be a finite speed > 0" in err


def test_spans_cut_at_jumps_and_into_windows():
    t = np.arange(0, 30.0, 0.1)
    log = identify.Log("a", t, np.c_[0.1 * t, 0 * t, 0 * t], np.c_[0.1 + 0 * t, 0 * t])
    assert windows.spans(log, (1e-3, 1e-3), "diff_drive", 10.0) == [(0, 99), (100, 199), (200, 299)]
    q = log.q.copy()
    q[150:, 0] += 0.5  # a frame jump between samples 149 and 150
    jumped = log._replace(q=q)
    assert list(windows.jumps(jumped, (1e-3, 1e-3))) == [149]
    assert windows.spans(jumped, (1e-3, 1e-3), "diff_drive", None) == [(0, 149), (150, 299)]
