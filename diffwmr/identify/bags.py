"""Logged runs straight from ROS bags for :mod:`~diffwmr.identify`: a ROS 2 bag (a
directory of sqlite3 or MCAP storage, or a bare ``.mcap`` / ``.db3`` file) or a ROS 1
``.bag``, read with the ``rosbags`` package (``pip install "diffwmr[ros]"``).

The pose comes from an odometry topic (x, y and the yaw of the quaternion, unwrapped); the
input from a body-velocity topic (``linear.x``, ``angular.z`` of a ``Twist`` or
``TwistStamped``) or from the wheel joints of a ``JointState`` (``velocity``, rad/s).

Times (``clock``, :data:`CLOCKS`): ``"header"``, the messages' header stamps; ``"receive"``,
the bag's receive times; ``"auto"`` (default), the header stamps when every message has one
that increases strictly and stays within :data:`CLOCK_TOLERANCE` of its receive time (up to
a constant latency), else the receive times of both topics, with a warning saying why
(e.g. stamps of whole-second resolution that repeat). A topic without headers (a ``Twist``)
has its receive times.

The input is held from each message's own time to the next (zero-order hold: a command
that arrives just after a pose acts from its arrival, not a sample later); a message is held
for at most ``cmd_timeout`` seconds (the 0.5 s default is ``diff_drive_controller``'s
``cmd_vel_timeout``, after which the robot stops): poses beyond that, or before the first
message, have no known input and are dropped, and a gap inside the run splits it into
pieces, fitted as separate logs, each with the commands of the :data:`HISTORY` s before it.
A pose topic whose messages name several frames is refused (two sources on one topic), and
a bag's message counts are read from its index before anything is deserialised.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

from diffwmr import identified
from diffwmr.validation import check_option_positive

from . import residuals, windows
from .logs import COMMANDS, MAX_SAMPLES, MIN_SAMPLES, Log
from .sources import (  # noqa: F401 - SUFFIXES, check_distinct re-exported
    CLOCKS,
    SUFFIXES,
    check_distinct,
    check_frames,
    choose_clock,
    times,
)

CMD_TIMEOUT = 0.5  # s
HISTORY = 2.0
"""The commands of this many seconds before a piece's first pose are kept (its actuator's
history: the delay and lag at its start)."""
MAX_INPUTS = 10 * MAX_SAMPLES
"""The most input messages read (commands may come faster than poses)."""
POSES = {
    "nav_msgs/msg/Odometry": lambda m: m.pose.pose,
    "geometry_msgs/msg/PoseStamped": lambda m: m.pose,
    "geometry_msgs/msg/PoseWithCovarianceStamped": lambda m: m.pose.pose,
}
TWISTS = {
    "geometry_msgs/msg/Twist": lambda m: m,
    "geometry_msgs/msg/TwistStamped": lambda m: m.twist,
}
JOINTS = ("sensor_msgs/msg/JointState",)
FLAGS = {
    "odom": "/odom",
    "cmd": "/cmd_vel",
    "wheels": None,
    "joints": None,
    "cmd_timeout": CMD_TIMEOUT,
    "clock": "auto",
}
"""The bag flags of ``diffwmr identify`` and their defaults."""
INSTALL = 'reading a ROS bag needs the rosbags package: pip install "diffwmr[ros]"'


def is_bag(path):
    """Whether ``path`` names a ROS bag: a directory, or a ``.mcap``, ``.db3`` or ``.bag``
    file."""
    return os.path.isdir(path) or str(path).endswith(SUFFIXES)


def read_bag(
    path,
    model="diff_drive",
    nominal=None,
    odom="/odom",
    cmd="/cmd_vel",
    wheels=None,
    joints=None,
    cmd_timeout=CMD_TIMEOUT,
    clock="auto",
):
    """The run of a bag as logs, one per piece the command gaps leave (module docstring).

    Args:
        path: the bag (directory, ``.mcap``, ``.db3`` or ROS 1 ``.bag``).
        model: ``"diff_drive"`` or ``"ackermann"`` (a yaw rate becomes the steering angle
            of the nominal car, as in a CSV log with ``v, omega``).
        odom: the pose topic (``nav_msgs/msg/Odometry``, ``PoseStamped`` or
            ``PoseWithCovarianceStamped``).
        cmd: the ``Twist`` / ``TwistStamped`` topic of the commands ``(v, ω)`` (m/s,
            rad/s); unused when ``wheels`` is given.
        wheels, joints: a ``JointState`` topic and the names ``(left, right)`` of the wheel
            joints, whose velocities (rad/s) are the input instead (differential drive).
        cmd_timeout: how long one input message is held at most (s).
        clock: the times' source (:data:`CLOCKS`; module docstring); a fallback of
            ``"auto"`` to receive times is a ``UserWarning`` saying why.

    Raises:
        ValueError naming the bag: rosbags missing, an unreadable or truncated bag, a missing
        topic or one of another type (naming the topics and types found), a joint missing,
        NaN values, times that go backwards, fewer than :data:`MIN_SAMPLES` poses with a
        known input in every piece.
    """
    if model not in COMMANDS:
        raise ValueError(f"model must be one of {sorted(COMMANDS)}, got {model!r}")
    if wheels is not None and model != "diff_drive":
        raise ValueError(f"wheel joint speeds drive a diff_drive model, not {model!r}")
    if wheels is not None and (joints is None or len(joints) != 2):
        raise ValueError(f"--wheels {wheels} needs --joints LEFT,RIGHT (two joint names)")
    cmd_timeout = check_option_positive("cmd_timeout", cmd_timeout, "s")
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {list(CLOCKS)}, got {clock!r}")
    source = wheels if wheels is not None else cmd
    if source == odom:
        raise ValueError(f"--odom and the input topic are both {odom}")
    nominal = identified.nominal_model(model, {}) if nominal is None else nominal
    messages = _read(path, {odom: POSES, source: JOINTS if wheels is not None else TWISTS})
    check_frames(path, odom, messages[odom])
    clock = choose_clock(path, {odom: messages[odom], source: messages[source]}, clock)
    t_pose, poses, pose_clock = times(path, odom, messages[odom], clock)
    q = np.array([_pose(POSES[kind](m)) for kind, m in poses], float).reshape(-1, 3)
    q[:, 2] = np.unwrap(q[:, 2])
    t_in, inputs, input_clock = times(path, source, messages[source], clock)
    if wheels is not None:
        u = np.array([_joint_rates(path, wheels, m, joints) for _, m in inputs], float)
    else:
        u = np.array([_twist(TWISTS[kind](m)) for kind, m in inputs], float)
    _check(path, odom, "a pose is NaN or infinite, or a zero quaternion", q, t_pose, True)
    _check(path, source, "an input is NaN or infinite", u.reshape(-1, 2), t_in, False)
    pieces = _held(t_pose, t_in, round(min(cmd_timeout, 1e9) * 1e9))  # ns, within int64
    pieces = [(keep, held) for keep, held in pieces if len(keep) >= MIN_SAMPLES]
    if not pieces:
        span = lambda t: " to ".join(f"{x // 10**9}.{x % 10**9:09d}" for x in t[[0, -1]]) + " s"
        raise ValueError(
            f"{path}: no {MIN_SAMPLES} consecutive poses on {odom} ({len(t_pose)} messages, "
            f"{pose_clock} {span(t_pose)}) with a known input on {source} ({len(t_in)} "
            f"messages, {input_clock} {span(t_in)}, each held {cmd_timeout} s at most); a log "
            f"needs at least {MIN_SAMPLES} samples"
        )
    name = os.path.basename(os.path.normpath(str(path)))
    start = t_pose[pieces[0][0][0]]
    logs = []
    segment = np.r_[0, np.cumsum(np.diff(t_in) > round(min(cmd_timeout, 1e9) * 1e9))]
    for i, (keep, held) in enumerate(pieces):
        first = held[0]
        lo = max(
            int(np.searchsorted(segment, segment[first])),
            min(int(np.searchsorted(t_in, t_pose[keep[0]] - round(HISTORY * 1e9))), first),
        )
        rows = np.arange(lo, held[-1] + 1)  # the piece's commands, with their history
        a, b = u[rows, 0], u[rows, 1]
        if wheels is not None:
            a, b = nominal.from_wheel_rates(b, a)  # the joints are (left, right)
        elif model == "ackermann":
            b = np.asarray(jax.vmap(nominal.steering)(a, b))
        label = name if len(pieces) == 1 else f"{name}#{i + 1}"
        t = 1e-9 * (t_pose[keep] - start)  # integer ns first: epoch stamps keep their digits
        t_u = 1e-9 * (t_in[rows] - start)
        log = Log(label, t, q[keep], np.stack([np.asarray(a), np.asarray(b)], 1), t_u)
        noise = residuals.log_noise([log])
        windows.check_single_source(f"{path}: topic {odom}", log, noise, model)
        logs.append(log)
    return logs


def read_run(path, model="diff_drive", nominal=None, **topics):
    """The one log of a bag (:func:`read_bag`, default topics); refuses a run that command
    gaps split (read those pieces with :func:`read_bag`)."""
    logs = read_bag(path, model, nominal, **topics)
    if len(logs) > 1:
        raise ValueError(
            f"{path}: command gaps split the run into {len(logs)} pieces; read them with "
            "diffwmr.identify.bags.read_bag (diffwmr identify fits each piece as a log)"
        )
    return logs[0]


def add_flags(parser):
    """The bag topic flags of ``diffwmr identify``."""
    group = parser.add_argument_group("ROS bags (--log DIR, .mcap, .db3 or ROS 1 .bag)")
    group.add_argument("--odom", default=FLAGS["odom"], help="pose topic (default: /odom)")
    group.add_argument(
        "--cmd", default=FLAGS["cmd"], help="Twist or TwistStamped input topic (default: /cmd_vel)"
    )
    group.add_argument("--wheels", metavar="TOPIC", help="JointState topic of the wheel speeds")
    group.add_argument(
        "--joints", metavar="LEFT,RIGHT", help="the left and right wheel joints' names (--wheels)"
    )
    group.add_argument(
        "--cmd-timeout",
        type=float,
        default=FLAGS["cmd_timeout"],
        metavar="S",
        help=f"longest an input is held; a longer gap splits the run (default: {CMD_TIMEOUT})",
    )
    group.add_argument(
        "--clock",
        default="auto",
        choices=CLOCKS,
        help="the times: header stamps, receive times, or auto (header stamps when they "
        "increase strictly and agree with the receive times, else receive times; default)",
    )


def read_logs(paths, model, nominal, args):
    """The logs of ``paths`` for ``diffwmr identify``: a bag's pieces (:func:`read_bag`, its
    topics from the flags of :func:`add_flags` in ``args``), a CSV or NPZ file's log."""
    from .logs import read_file as read_log

    given = [f"--{k.replace('_', '-')}" for k, v in FLAGS.items() if getattr(args, k) != v]
    if given and not any(is_bag(p) for p in paths):
        raise ValueError(f"{', '.join(given)}: for ROS bags, and no --log is one")
    joints = None if args.joints is None else [s.strip() for s in args.joints.split(",")]
    topics = dict(
        odom=args.odom,
        cmd=args.cmd,
        wheels=args.wheels,
        joints=joints,
        cmd_timeout=args.cmd_timeout,
        clock=args.clock,
    )
    check_distinct(paths)
    return [
        log
        for path in paths
        for log in (
            read_bag(path, model, nominal, **topics)
            if is_bag(path)
            else [read_log(path, model, nominal)]
        )
    ]


def _read(path, wanted):
    """``{topic: [(receive time ns, type, message)]}`` of the ``wanted`` topics
    (``{topic: accepted types}``)."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import ReaderError as ReaderError1
        from rosbags.rosbag2 import ReaderError as ReaderError2
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise ValueError(f"{path}: {INSTALL}") from None
    path = Path(path)
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise ValueError(f"{path}: not a ROS 2 bag directory (it has no metadata.yaml)")
    store = get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.LATEST)
    out = {}
    try:
        with AnyReader([path], default_typestore=store) as reader:
            found = {t: info.msgtype or "several types" for t, info in reader.topics.items()}
            listing = ", ".join(f"{t} ({k})" for t, k in sorted(found.items())) or "no topics"
            for (topic, kinds), most in zip(wanted.items(), (MAX_SAMPLES, MAX_INPUTS)):
                connections = [c for c in reader.connections if c.topic == topic]
                if not connections:
                    raise ValueError(f"{path}: no topic {topic}; the bag has {listing}")
                bad = sorted({c.msgtype for c in connections} - set(kinds))
                if bad:
                    raise ValueError(
                        f"{path}: topic {topic} is {', '.join(bad)}, not one of "
                        f"{', '.join(kinds)}; the bag has {listing}"
                    )
                count = sum(c.msgcount for c in connections)  # the index's count
                if count > most:
                    raise ValueError(
                        f"{path}: topic {topic} holds {count} messages; a log holds at most "
                        f"{most}: split the bag or down-sample it"
                    )
                out[topic] = [
                    (stamp, c.msgtype, reader.deserialize(raw, c.msgtype))
                    for c, stamp, raw in reader.messages(connections=connections)
                ]
    except (AnyReaderError, ReaderError1, ReaderError2) as err:
        raise ValueError(f"{path}: cannot read the bag: {err}") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read the bag: {err}") from None
    return out


def _pose(pose):
    """``(x, y, φ)`` of a ``geometry_msgs/Pose``: the yaw of its quaternion (rad), of any
    norm; NaN for a zero quaternion (an unset orientation, refused by :func:`_check`)."""
    p, o = pose.position, pose.orientation
    norm = o.w * o.w + o.x * o.x + o.y * o.y + o.z * o.z
    yaw = np.arctan2(2 * (o.w * o.z + o.x * o.y), o.w * o.w + o.x * o.x - o.y * o.y - o.z * o.z)
    return p.x, p.y, yaw if norm > 1e-12 else np.nan


def _twist(twist):
    return twist.linear.x, twist.angular.z


def _joint_rates(path, topic, message, joints):
    """``(ω_left, ω_right)`` (rad/s) of the named joints of a ``JointState``."""
    names = list(message.name)
    missing = [j for j in joints if j not in names]
    if missing or len(message.velocity) != len(names):
        raise ValueError(
            f"{path}: topic {topic}: "
            + (
                f"no joint {', '.join(missing)}; its joints are {', '.join(names) or 'none'}"
                if missing
                else f"{len(message.velocity)} velocities for {len(names)} joints "
                "(JointState messages without velocities cannot give the wheel speeds)"
            )
        )
    return tuple(message.velocity[names.index(j)] for j in joints)


def _check(path, topic, bad_value, values, times, strict):
    """No NaN (``bad_value`` says what it means) and no time going backwards (nor standing
    still, when ``strict``)."""
    bad = ~np.all(np.isfinite(values), axis=1)
    if bad.any():
        first = int(np.argmax(bad))
        raise ValueError(f"{path}: topic {topic}: {bad_value} (message {first}, from 0)")
    steps = np.diff(times)
    back = steps <= 0 if strict else steps < 0
    if back.any():
        raise ValueError(
            f"{path}: topic {topic}: times must increase{' strictly' if strict else ''} "
            f"(message {int(np.argmax(back)) + 1}, from 0; {int(back.sum())} of "
            f"{len(times)} messages): the bag's times are out of order (--clock header: "
            "--clock receive or auto uses the receive times)"
        )


def _held(t_pose, t_in, timeout):
    """Pieces of the run, ``[(pose indices, held input indices)]``: the maximal runs of pose
    intervals ``[t_k, t_{k+1})`` over which an input is known throughout (the last one
    at most ``timeout`` ns old at every instant; times in int ns)."""
    last = np.searchsorted(t_in, t_pose, side="right") - 1  # the input held at each pose
    stale = np.r_[np.diff(t_in) > timeout, False]
    gaps = np.r_[0, np.cumsum(stale)]  # stale gaps among the inputs before index i
    k = np.arange(len(t_pose) - 1)
    covered = (
        (last[k] >= 0)
        & (gaps[last[k + 1]] == gaps[np.maximum(last[k], 0)])
        & (t_pose[k + 1] - t_in[np.maximum(last[k + 1], 0)] <= timeout)
    )
    pieces, start = [], None
    for i, ok in enumerate(np.r_[covered, False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            keep = np.arange(start, i + 1)
            pieces.append((keep, last[keep]))
            start = None
    return pieces
