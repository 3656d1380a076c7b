"""ROS bags as identification logs (diffwmr.identify.bags) and gains exported as ROS 2 parameters
(tuning.export). The bags are written by rosbags' own writers: ROS 2 sqlite3 and MCAP,
ROS 1."""

import argparse
import contextlib
import functools
import importlib.util
import io
import json
import sys

import diffwmr_cli as cli
import jax.numpy as jnp
import numpy as np
import pytest
from diffwmr_cli.commands import identify as identify_command

import diffwmr as dw
from diffwmr import actuators, files, identified
from diffwmr.identify import bags, windows
from diffwmr.identify import fitting as identify
from tuning import export

needs_rosbags = pytest.mark.skipif(
    importlib.util.find_spec("rosbags") is None,
    reason='rosbags is not installed (pip install "diffwmr[ros]")',
)
NOMINAL = dw.DiffDrive()
TRUTH = {"r_right": 0.0306, "r_left": 0.0297, "L": 0.21}
FREE = ("r_right", "r_left", "L", "pose")
BASE = 1_700_000_000 * 10**9  # epoch of the recording (ns): float seconds would lose digits
DT = 50_000_000  # pose and command period (ns)
LATENCY = 3_000_000  # receive delay unit (ns): message k arrives (1 + k % 3) LATENCY late
JOINTS = ("wheel_left_joint", "wheel_right_joint")


@functools.cache
def run():
    """A noiseless run of the truth plant: t (s, multiples of DT ns), poses, (v, ω); it turns
    by more than π (the yaw of a quaternion must be unwrapped)."""
    n = 60
    t = 1e-9 * (DT * np.arange(n))
    u = np.stack([0.3 + 0.1 * np.sin(0.9 * t), 1.6 + 0.8 * np.sin(1.3 * t)], 1)
    model, act = identified.plant("diff_drive", TRUTH, NOMINAL)
    q = identify.replay(
        model,
        actuators.resolve(act),
        jnp.array([0.1, 0.2, 0.3]),
        jnp.asarray(u[:-1]),
        jnp.diff(t),
    )
    return t, np.asarray(q), u


def write_csv(path):
    t, q, u = run()
    cols = np.stack([t, q[:, 0], q[:, 1], q[:, 2], u[:, 0], u[:, 1]], 1)
    np.savetxt(path, cols, delimiter=",", header="t,x,y,phi,v,omega", comments="")
    return path


def write_bag(
    path,
    storage="mcap",
    cmd="Twist",
    stamped=True,
    keep=None,
    wheels=False,
    odom_type="nav_msgs/msg/Odometry",
    poses=None,
    commands=None,
    cmd_clock=0,
):
    """The run as a bag: ``/odom`` and ``/cmd_vel`` (a Twist, TwistStamped) or
    ``/joint_states``. ``stamped``: header stamps at the run's times, received a varying
    latency later; else stamps unset (zero), received at the run's times (a Twist, which has
    no header, always is). ``keep``: the command indices written (default all);
    ``poses``/``commands``: how many are written; ``cmd_clock``: the commands' clock offset
    (ns)."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = storage == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = store.types
    t, q, u = run()
    ns = BASE + DT * np.arange(len(t))

    def header(stamp):
        time = T["builtin_interfaces/msg/Time"](sec=int(stamp // 10**9), nanosec=int(stamp % 10**9))
        return T["std_msgs/msg/Header"](stamp=time, frame_id="odom", **({"seq": 0} if ros1 else {}))

    def vec(x=0.0, y=0.0, z=0.0):
        return T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)

    def twist(v, w):
        return T["geometry_msgs/msg/Twist"](linear=vec(x=v), angular=vec(z=w))

    def odom(k):
        norm = 1 + k % 2  # a quaternion of any norm has the same yaw
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=q[k, 0], y=q[k, 1], z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=norm * np.sin(q[k, 2] / 2), w=norm * np.cos(q[k, 2] / 2)
            ),
        )
        head = header(ns[k] if stamped else 0)
        if odom_type == "geometry_msgs/msg/PoseStamped":
            return T[odom_type](header=head, pose=pose)
        cov = np.zeros(36)
        return T[odom_type](
            header=head,
            child_frame_id="base_link",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist(0.0, 0.0), covariance=cov),
        )

    def command(k):
        if wheels:
            w_right, w_left = NOMINAL.wheel_rates(u[k, 0], u[k, 1])
            return T["sensor_msgs/msg/JointState"](
                header=header(ns[k] + cmd_clock if stamped else 0),
                name=["caster", *JOINTS],
                position=np.zeros(3),
                velocity=np.array([9.0, w_left, w_right]),
                effort=np.zeros(0),
            )
        if cmd == "TwistStamped":
            head = header(ns[k] + cmd_clock if stamped else 0)
            return T["geometry_msgs/msg/TwistStamped"](header=head, twist=twist(*u[k]))
        return twist(*u[k])

    cmd_topic, cmd_type = (
        ("/joint_states", "sensor_msgs/msg/JointState")
        if wheels
        else ("/cmd_vel", f"geometry_msgs/msg/{cmd}")
    )
    late = lambda k, has_header: LATENCY * (1 + k % 3) if stamped and has_header else 0
    n_poses = len(t) if poses is None else poses
    stream = [(ns[k] + late(k, True), "/odom", odom(k)) for k in range(n_poses)]
    twist_only = cmd_type == "geometry_msgs/msg/Twist"
    picked = range(len(t) if commands is None else commands) if keep is None else keep
    stream += [(ns[k] + cmd_clock + late(k, not twist_only), cmd_topic, command(k)) for k in picked]
    stream.sort(key=lambda m: m[0])
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    with writer:
        kinds = {"/odom": odom_type, cmd_topic: cmd_type}
        conns = {k: writer.add_connection(k, v, typestore=store) for k, v in kinds.items()}
        for stamp, topic, msg in stream:
            writer.write(conns[topic], int(stamp), serialize(msg, kinds[topic]))
    return path


@pytest.fixture(scope="module")
def csv_log(tmp_path_factory):
    return identify.read_log(write_csv(tmp_path_factory.mktemp("csv") / "run.csv"))


def _same(log, reference, atol=1e-12):
    np.testing.assert_array_equal(log.t, reference.t)
    np.testing.assert_allclose(log.q, reference.q, rtol=0, atol=atol)
    np.testing.assert_allclose(log.u, reference.u, rtol=0, atol=atol)


@needs_rosbags
@pytest.mark.parametrize(
    "storage, cmd, stamped",
    [
        ("sqlite3", "Twist", True),
        ("sqlite3", "TwistStamped", False),
        ("mcap", "Twist", False),
        ("mcap", "TwistStamped", True),
        ("ros1", "Twist", True),
        ("ros1", "TwistStamped", False),
    ],
)
def test_a_bag_reads_as_the_csv_of_the_same_run(tmp_path, csv_log, storage, cmd, stamped):
    # stamped: the header stamps, not the receive times (a varying latency later), give the
    # times; unstamped (zero stamps): the receive times; a Twist has no header: its receive
    # times
    path = write_bag(tmp_path / ("run.bag" if storage == "ros1" else "run"), storage, cmd, stamped)
    (log,) = bags.read_bag(path)
    _same(log, csv_log)
    assert log.name == path.name
    if storage == "mcap":  # the bare storage file of the directory reads the same
        (bare,) = bags.read_bag(next(path.glob("*.mcap")))
        _same(bare, csv_log)
    assert identify.read_log(path).name == path.name  # read_log dispatches bags


@needs_rosbags
def test_wheel_joint_speeds_read_as_the_commands(tmp_path, csv_log):
    path = write_bag(tmp_path / "w", "sqlite3", wheels=True)
    (log,) = bags.read_bag(path, wheels="/joint_states", joints=JOINTS)
    _same(log, csv_log, atol=1e-13)
    with pytest.raises(ValueError, match=r"no joint left_wheel; its joints are caster, wheel_"):
        bags.read_bag(path, wheels="/joint_states", joints=("left_wheel", JOINTS[1]))
    with pytest.raises(ValueError, match="needs --joints"):
        bags.read_bag(path, wheels="/joint_states")
    # a PoseStamped pose topic reads as odometry does
    (log,) = bags.read_bag(write_bag(tmp_path / "p", odom_type="geometry_msgs/msg/PoseStamped"))
    _same(log, csv_log)


@needs_rosbags
def test_a_known_plant_is_recovered_from_a_bag_exactly_as_from_csv(tmp_path, csv_log):
    path = write_bag(tmp_path / "run", "mcap", "TwistStamped")
    out = tmp_path / "fit"
    with contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(
            [
                "identify",
                "--log",
                str(path),
                "--free",
                ",".join(FREE),
                "--max-delay",
                "0",
                "--out",
                str(out),
            ]
        )
    assert code == 0
    from_bag = json.loads((out / "model.json").read_text())["params"]
    from_csv = identify.fit([csv_log], free=FREE, max_delay=0)  # the same compiled problem
    for name, value in TRUTH.items():
        assert abs(from_csv.params[name] / value - 1) < 1e-6, name
        assert abs(from_bag[name] - from_csv.params[name]) < 1e-9, name


def _hold(t_pose, t_in, timeout):
    return [(list(k), list(h)) for k, h in bags._held(np.array(t_pose), np.array(t_in), timeout)]


def test_the_hold_splits_the_run_at_a_command_gap():
    # inputs at 0, 1, 2, then 6, 7, 8 (a gap of 4 > 1.5): poses 0..8 every 1
    assert _hold(range(9), [0, 1, 2, 6, 7, 8], 1.5) == [
        ([0, 1, 2, 3], [0, 1, 2, 2]),  # [2, 3) is held by input 2 (1 old at 3); [3, 4) not
        ([6, 7, 8], [3, 4, 5]),
    ]
    assert _hold(range(9), [0, 1, 2, 6, 7, 8], 4) == [(list(range(9)), [0, 1, 2, 2, 2, 2, 3, 4, 5])]
    # a pose before the first input has none; the pose times sample the held input (input
    # 11 acts from its own time, but no pose sees it); a stale stretch inside an interval
    # (1 to 19) uncovers it
    assert _hold([0, 10, 20, 30], [5, 11, 19, 31], 12) == [([1, 2, 3], [0, 2, 2])]
    assert _hold([0, 10, 20, 30], [5, 11, 19, 31], 10) == [([1, 2], [0, 2])]
    assert _hold([0, 10, 20, 30], [0, 1, 19, 31], 12) == [([0, 1], [0, 1]), ([2, 3], [2, 2])]


@needs_rosbags
def test_a_command_gap_splits_the_bag_into_logs(tmp_path, csv_log):
    keep = [k for k in range(60) if not 20 <= k < 32]  # 0.6 s without a command > 0.5 s
    path = write_bag(tmp_path / "gap", "sqlite3", keep=keep)
    first, second = bags.read_bag(path)
    assert (first.name, second.name) == ("gap#1", "gap#2")
    # poses 0..29: commands 0..19, then command 19 (at 0.95 s) held to 1.45 s = pose 29;
    # then poses 32..59 from the first command after the gap (1.6 s)
    np.testing.assert_allclose(first.q, csv_log.q[:30], atol=1e-12)
    np.testing.assert_array_equal(first.u, csv_log.u[:20])  # the commands, at their times
    np.testing.assert_array_equal(first.t_u, csv_log.t[:20])
    held = windows.held_commands(first)
    np.testing.assert_array_equal(held, csv_log.u[np.minimum(np.arange(30), 19)])
    np.testing.assert_allclose(second.q, csv_log.q[32:], atol=1e-12)
    np.testing.assert_allclose(second.t, csv_log.t[32:], atol=1e-15)
    with pytest.raises(ValueError, match="split the run into 2 pieces"):
        identify.read_log(path)
    (whole,) = bags.read_bag(path, cmd_timeout=0.7)  # the gap is within the hold
    assert len(whole.t) == 60 and np.all(windows.held_commands(whole)[20:32] == csv_log.u[19])
    for bad in (0.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="cmd_timeout must be a finite number > 0 .s."):
            bags.read_bag(path, cmd_timeout=bad)
    (whole,) = bags.read_bag(path, cmd_timeout=1e300)
    assert len(whole.t) == 60


def _identify_args(*argv):
    parser = argparse.ArgumentParser()
    identify_command.configure(parser)
    return parser.parse_args([*argv, "--out", "unused"])


@needs_rosbags
def test_identify_fits_every_piece_of_every_log(tmp_path, csv_log):
    gap = write_bag(tmp_path / "gap", keep=[k for k in range(60) if not 20 <= k < 32])
    csv = write_csv(tmp_path / "run.csv")
    args = _identify_args("--log", str(gap), "--log", str(csv), "--cmd-timeout", "0.4")
    logs = bags.read_logs(args.log, "diff_drive", NOMINAL, args)
    assert [(log.name, len(log.t)) for log in logs] == [
        ("gap#1", 28),
        ("gap#2", 28),
        ("run.csv", 60),
    ]
    args = _identify_args("--log", str(csv), "--wheels", "/joint_states", "--cmd", "/u")
    with pytest.raises(ValueError, match="^--cmd, --wheels: for ROS bags, and no --log is one"):
        bags.read_logs(args.log, "diff_drive", NOMINAL, args)


@needs_rosbags
def test_topics_on_two_clocks_are_refused_with_their_time_sources(tmp_path):
    # odometry stamped on the epoch, commands received on a clock that started at 0
    path = write_bag(tmp_path / "clocks", cmd="Twist", cmd_clock=10**9 - BASE)
    with pytest.raises(
        ValueError,
        match=(
            r"no 5 consecutive poses on /odom \(60 messages, header stamps 1700000000.000000000 to "
            r"1700000002.950000000 s\) with a known input on /cmd_vel \(60 messages, receive times "
            r"1.000000000 to 3.950000000 s, each held 0.5 s at most\)"
        ),
    ):
        bags.read_bag(path)


@needs_rosbags
@pytest.mark.parametrize(
    "make, kwargs, message",
    [
        (
            lambda p: write_bag(p),
            {"odom": "/pose"},
            r"b: no topic /pose; the bag has /cmd_vel \(geometry_msgs/msg/Twist\), /odom \(nav_",
        ),
        (
            lambda p: write_bag(p, wheels=True),
            {"cmd": "/joint_states"},
            r"b: topic /joint_states is sensor_msgs/msg/JointState, not one of "
            r"geometry_msgs/msg/Tw",
        ),
        (
            lambda p: write_bag(p, wheels=True),
            {"odom": "/joint_states", "wheels": "/odom", "joints": JOINTS},
            r"topic /joint_states is sensor_msgs/msg/JointState, not one of nav_msgs/msg/Odom",
        ),
        (
            lambda p: write_bag(p),
            {"cmd": "/odom", "odom": "/odom"},
            "--odom and the input topic are both /odom",
        ),
        (lambda p: write_bag(p, poses=4), {}, "topic /odom has 4 messages; a log needs at least 5"),
        (lambda p: write_bag(p, commands=3), {}, "topic /cmd_vel has 3 messages"),
        (lambda p: write_bag(p, keep=range(0, 60, 20)), {}, "topic /cmd_vel has 3 messages"),
        (
            lambda p: write_bag(p, keep=range(0, 60, 12)),
            {"cmd_timeout": 0.1},
            r"no 5 consecutive poses on /odom \(60 messages, header stamps 1700000000.0+ to "
            r"1700000002.950000000 s\) with a known input on /cmd_vel \(5 messages, receive times "
            r"1700000000.0+ to 1700000002.400000000 s, each held 0.1 s at most\)",
        ),
        (lambda p: write_bag(p, poses=0, commands=0), {}, "topic /odom has 0 messages"),
        (
            lambda p: write_bag(p.with_suffix(".bag"), "ros1", poses=0, commands=0),
            {},
            r"b.bag: topic /odom has 0 messages",
        ),
    ],
)
def test_malformed_bags_are_refused_by_name(tmp_path, make, kwargs, message):
    path = make(tmp_path / "b")
    with pytest.raises(ValueError, match=message):
        bags.read_bag(path, **kwargs)


@needs_rosbags
def test_an_empty_or_truncated_bag_is_refused_by_name(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(tmp_path / "empty", version=9, storage_plugin=StoragePlugin.MCAP):
        pass
    with pytest.raises(ValueError, match=r"empty: no topic /odom; the bag has no topics"):
        bags.read_bag(tmp_path / "empty")
    path = write_bag(tmp_path / "cut")
    mcap = next(path.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    for target in (path, mcap):
        with pytest.raises(ValueError, match=rf"{target.name}: cannot read the bag: "):
            bags.read_bag(target)
    (tmp_path / "plain").mkdir()
    with pytest.raises(ValueError, match=r"plain: not a ROS 2 bag directory \(it has no metad"):
        identify.read_log(tmp_path / "plain")
    ros1 = write_bag(tmp_path / "cut.bag", "ros1")
    ros1.write_bytes(ros1.read_bytes()[:2000])
    with pytest.raises(ValueError, match=r"cut.bag: cannot read the bag: "):
        bags.read_bag(ros1)


@needs_rosbags
def test_mixed_stamps_nan_and_backwards_times_are_refused(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types

    def odom(sec, x, w):
        msg = T["geometry_msgs/msg/PoseStamped"](
            header=T["std_msgs/msg/Header"](
                stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=0), frame_id=""
            ),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=0.0, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=w),
            ),
        )
        return store.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped")

    def bag(name, secs, xs, w=(1.0,) * 6):
        with Writer(tmp_path / name, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            c = writer.add_connection("/odom", "geometry_msgs/msg/PoseStamped", typestore=store)
            d = writer.add_connection("/cmd_vel", "geometry_msgs/msg/Twist", typestore=store)
            v3 = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            ahead = T["geometry_msgs/msg/Vector3"](x=1.0, y=0.0, z=0.0)  # 1 m/s: x moves 1 m/s
            twist = store.serialize_cdr(
                T["geometry_msgs/msg/Twist"](linear=ahead, angular=v3), "geometry_msgs/msg/Twist"
            )
            for i, (sec, x, scale) in enumerate(zip(secs, xs, w)):
                writer.write(c, (i + 1) * 10**9, odom(sec, x, float(scale)))
                writer.write(d, (i + 1) * 10**9, twist)
        return tmp_path / name

    mixed = bag("mixed", [1, 2, 0, 4, 5, 6], [0.0] * 6)
    with pytest.raises(ValueError, match=r"/odom: 1 of 6 header stamps are unset \(0\): --clock h"):
        bags.read_bag(mixed, clock="header")
    with pytest.warns(UserWarning, match=r"/odom: 1 of 6 header stamps are unset \(0\): using rec"):
        bags.read_bag(mixed, cmd_timeout=1)  # auto: the receive times
    with pytest.raises(ValueError, match=r"/odom: a pose is NaN or infinite, or a zero quater"):
        bags.read_bag(bag("nan", range(1, 7), [0, 0, 0, np.nan, 0, 0]))
    with pytest.raises(ValueError, match=r"a zero quaternion \(message 4, from 0\)"):
        bags.read_bag(bag("unset", range(1, 7), [0.0] * 6, w=[1, 1, 1, 1, 0, 1]))
    with pytest.raises(ValueError, match=r"/odom: header stamps repeat or go back in 1 of 6 m"):
        bags.read_bag(bag("back", [1, 2, 2, 4, 5, 6], [0.0] * 6), clock="header")
    (log,) = bags.read_bag(bag("fine", range(1, 7), range(6)), model="ackermann", cmd_timeout=1)
    np.testing.assert_allclose(log.t, np.arange(6.0))  # odometry's stamps, from its first
    np.testing.assert_allclose(log.q[:, 0], np.arange(6.0))


def test_without_rosbags_a_bag_log_says_what_to_install(tmp_path, monkeypatch):
    for name in [m for m in sys.modules if m == "rosbags" or m.startswith("rosbags.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "rosbags", None)  # import rosbags raises ImportError
    (tmp_path / "run.mcap").write_bytes(b"")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["identify", "--log", str(tmp_path / "run.mcap"), "--out", str(tmp_path)])
    assert code == 2
    assert err.getvalue() == (
        f"diffwmr identify: error: {tmp_path / 'run.mcap'}: reading a ROS bag needs the "
        'rosbags package: pip install "diffwmr[ros]"\n'
    )


RESULT = {
    "controller": "mpc_tracking",
    "example": "3.13",
    "selected": "tuned",
    "gains": {"a_r": 0.61},
    "all_gains": {
        "Q": [1.5, 40.0, 0.1],
        "R": [1e-05, 0.0012],
        "a_r": 0.61,
        "n": 3.0,
        "K": np.arange(24.0).reshape(4, 2, 3) / 7 - 1e-7,
        "big": 1e16,
    },
}


def test_export_writes_gains_that_load_back_as_ros_parameters(tmp_path):
    yaml = pytest.importorskip("yaml", reason="PyYAML (the test extra) loads the file")
    files.write_json(tmp_path / "result.json", RESULT)
    target = tmp_path / "gains.yaml"
    with contextlib.redirect_stdout(io.StringIO()) as out:
        code = cli.main(
            [
                "export",
                "--gains",
                str(tmp_path / "result.json"),
                "--ros-params",
                str(target),
                "--node",
                "/robot/tracker",
            ]
        )
    assert code == 0 and "wrote 7 parameters of node /robot/tracker" in out.getvalue()
    loaded = yaml.safe_load(target.read_text())  # YAML 1.1, as ROS 2 launch reads it
    params = loaded["/robot/tracker"]["ros__parameters"]
    saved = json.loads((tmp_path / "result.json").read_text())["all_gains"]
    assert set(params) == set(saved) | {"K_shape", "controller", "control_period"}
    for name, value in saved.items():
        if name == "K":
            assert params["K_shape"] == [4, 2, 3]
            assert np.asarray(params["K"]).reshape(4, 2, 3).tolist() == value
        else:
            assert params[name] == value and type(params[name]) is type(value)
    assert all(isinstance(x, float) for x in params["R"])  # 1e-05 is a double, not a string
    # the node defaults to the result's controller; an existing file needs --force
    with contextlib.redirect_stderr(io.StringIO()) as err:
        assert cli.main(["export", "--gains", str(tmp_path), "--ros-params", str(target)]) == 2
    assert "exists; pass --force" in err.getvalue()
    with contextlib.redirect_stdout(io.StringIO()):
        assert (
            cli.main(["export", "--gains", str(tmp_path), "--ros-params", str(target), "--force"])
            == 0
        )
    assert list(yaml.safe_load(target.read_text())) == ["mpc_tracking"]


@pytest.mark.parametrize(
    "gains, node, message",
    [
        ({"a": float("nan")}, "n", "gain a must be a finite number"),
        ({"a": "x"}, "n", "gain a must be a finite number"),
        ({"a b": 1.0}, "n", "'a b' is not a valid ROS 2 parameter name"),
        ({"a": 1.0}, "9lives", "--node must be a ROS 2 node name"),
    ],
)
def test_export_refuses_what_ros_cannot_load(tmp_path, gains, node, message):
    files.write_json(tmp_path / "result.json", {"controller": "x", "all_gains": gains})
    with pytest.raises(ValueError, match=message):
        gains_, _ = export.read_gains(tmp_path / "result.json")
        export.ros_params(gains_, node)


def test_floats_are_written_as_yaml_doubles():
    assert [export._scalar(x) for x in (5.0, 1e-05, 1e16, -2.5e-300, 0.1, 3)] == [
        "5.0",
        "1.0e-05",
        "1.0e+16",
        "-2.5e-300",
        "0.1",
        "3",
    ]
    text = export.ros_params({"y": 1.0, "on": [2.0]}, "/**")
    assert text == '/**:\n  ros__parameters:\n    "y": 1.0\n    "on": [2.0]\n'
    yaml = pytest.importorskip("yaml", reason="PyYAML (the test extra) loads the file")
    assert yaml.safe_load(text) == {"/**": {"ros__parameters": {"y": 1.0, "on": [2.0]}}}
