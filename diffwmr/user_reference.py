"""The user's own reference: a time-stamped trajectory or waypoints read from a CSV file
(or the poses of a ROS bag's ``nav_msgs/Path``), as a reference of :mod:`diffwmr.references`.

A trajectory file has the columns ``t, x, y`` (s, m, m; a header row names them, in any
order; ``phi``, ``v``, ``omega`` may be present and are not used: the pose and the
feedforward follow from the position by flatness, book 3.16–3.18). Its times start the run:
the first row is ``t = 0``. The position is a cubic spline through the rows (``smoothing =
0``), or scipy's smoothing spline of penalty ``λ = smoothing`` for noisy logs; the spline is
stored as arrays (a pytree) and evaluated in JAX, so that ``jax.jvp`` gives the feedforward
exactly as for the built-in references. A waypoint file (``x, y`` only) is a path: a cubic
spline through the points in arc length, timed by the optimal velocity profile
(:func:`diffwmr.optimal_velocity_profile`, book 3.4, Example 3.17) under ``v_max``,
``a_max`` and, for a differential drive, the wheels' rim-speed limit.

Bad files are refused with the file, the line and the value: a non-finite entry, times not
strictly increasing, fewer than :data:`MIN_ROWS` rows, or a step between rows faster than
:data:`JUMP_SPEED` (a jump no wheeled robot makes).
"""

from __future__ import annotations

import csv
import hashlib
import math
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from diffwmr.references import flat_sample

MIN_ROWS = 4
"""The fewest rows a reference file may have (a cubic spline has four coefficients)."""
JUMP_SPEED = 5.0
"""m/s: a step between two rows of a trajectory faster than this is a jump, not a motion."""


def piecewise_cubic(s, breaks, coefs):
    """The piecewise cubic of ``breaks`` (n,) and ``coefs`` (4, n − 1, …) (scipy ``PPoly``'s
    layout, highest power first) at ``s``; beyond the ends its end pieces continue."""
    k = jnp.clip(jnp.searchsorted(breaks, s, side="right") - 1, 0, breaks.shape[0] - 2)
    h = s - breaks[k]
    c = coefs[:, k]
    return ((c[0] * h + c[1]) * h + c[2]) * h + c[3]


class SplineTrajectory(NamedTuple):
    """A time-parametrised cubic spline ``t ↦ (x, y)`` (s → m): ``breaks`` (n,) the times,
    ``coefs`` (4, n − 1, 2) the pieces' coefficients; a reference (``sample(t)``)."""

    breaks: Any
    coefs: Any
    reverse: Any = False

    def position(self, t):
        xy = piecewise_cubic(t, jnp.asarray(self.breaks), jnp.asarray(self.coefs))
        return xy[0], xy[1]

    def sample(self, t):
        return flat_sample(self.position, t, self.reverse)


def _spline_path(u, params):
    """The waypoint path ``u ↦ (x, y)`` (``u``: arc length along the points' polyline, m)."""
    breaks, coefs = params
    xy = piecewise_cubic(u, breaks, coefs)
    return xy[0], xy[1]


class ReferenceFile(NamedTuple):
    """A read reference file: the ``reference`` (a pytree with ``sample(t)``), its ``span``
    (s), the first pose ``start`` [x, y, φ] and the ``record`` of where it came from (path,
    sha256, kind, rows) for ``result.json``."""

    reference: Any
    span: float
    start: list
    record: dict


def sha256(path):
    """The hex sha256 of the file at ``path``."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def read_rows(path):
    """``{column: (n,) array}`` and the file's line numbers of the rows of a CSV reference;
    ValueError naming the file, the line and the value at fault."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise ValueError(f"{path}: empty reference file; expected a header t,x,y or x,y")
    header = [h.strip().lower() for h in rows[0]]
    allowed = {"t", "x", "y", "phi", "v", "omega"}
    unknown = [h for h in header if h not in allowed]
    if unknown or not {"x", "y"} <= set(header) or len(set(header)) != len(header):
        raise ValueError(
            f"{path}: line 1: the header {','.join(header)!r} must name the columns x, y and "
            "optionally t, phi, v, omega (each once)"
        )
    body = [(i + 2, r) for i, r in enumerate(rows[1:]) if any(c.strip() for c in r)]
    if len(body) < MIN_ROWS:
        raise ValueError(f"{path}: {len(body)} rows; a reference needs at least {MIN_ROWS}")
    values = np.empty((len(body), len(header)))
    for j, (line, row) in enumerate(body):
        if len(row) != len(header):
            raise ValueError(f"{path}: line {line}: {len(row)} values, expected {len(header)}")
        for i, cell in enumerate(row):
            try:
                value = float(cell)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise ValueError(
                    f"{path}: line {line}: {header[i]} = {cell.strip()!r} is not a finite number"
                )
            values[j, i] = value
    return {h: values[:, i] for i, h in enumerate(header)}, [line for line, _ in body]


def trajectory(path, smoothing=0.0):
    """The :class:`ReferenceFile` of a time-stamped CSV trajectory (module docstring)."""
    from scipy.interpolate import CubicSpline, PPoly, make_smoothing_spline

    columns, lines = read_rows(path)
    t, x, y = columns["t"], columns["x"], columns["y"]
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        k = bad[0] + 1
        raise ValueError(
            f"{path}: line {lines[k]}: t = {t[k]:g} s does not follow t = {t[k - 1]:g} s "
            "(times must increase strictly)"
        )
    speed = np.hypot(np.diff(x), np.diff(y)) / dt
    bad = np.flatnonzero(speed > JUMP_SPEED)
    if bad.size:
        k = bad[0] + 1
        raise ValueError(
            f"{path}: line {lines[k]}: (x, y) = ({x[k]:g}, {y[k]:g}) jumps "
            f"{speed[k - 1] * dt[k - 1]:.3g} m in {dt[k - 1]:.3g} s ({speed[k - 1]:.3g} m/s, "
            f"above the {JUMP_SPEED:g} m/s a wheeled robot moves)"
        )
    t = t - t[0]
    xy = np.stack([x, y], axis=1)
    if smoothing > 0:
        pieces = [PPoly.from_spline(make_smoothing_spline(t, c, lam=smoothing)) for c in (x, y)]
        keep = np.diff(pieces[0].x) > 0  # drop the knots' zero-length end intervals
        breaks = np.append(pieces[0].x[:-1][keep], pieces[0].x[-1])
        coefs = np.stack([p.c[:, keep] for p in pieces], axis=-1)
    else:
        spline = CubicSpline(t, xy, axis=0)
        breaks, coefs = spline.x, spline.c
    reference = SplineTrajectory(np.asarray(breaks), np.asarray(coefs))
    start = _start(reference, 0.0)
    record = {"path": str(path), "sha256": sha256(path), "kind": "trajectory", "rows": len(t)}
    return ReferenceFile(reference, float(t[-1]), start, record | {"smoothing": smoothing})


def _start(reference, t):
    s = reference.sample(jnp.asarray(t, jnp.result_type(float)))
    return [float(s.x), float(s.y), float(s.phi)]


def waypoints(
    path, points, v_max, a_max, wheel_rim_speed=None, track_width=None, lines=None, omega_max=None
):
    """The :class:`ReferenceFile` of waypoints ``points`` (n, 2) (m) timed by the optimal
    velocity profile from rest to rest (``v_max`` m/s, ``a_max`` m/s² radial and tangential,
    optionally a yaw rate ``omega_max`` (rad/s) and a differential drive's rim speed
    ``wheel_rim_speed`` (m/s) with its ``track_width`` (m)); ``path`` and ``lines`` name the
    source in errors."""
    from scipy.interpolate import CubicSpline

    from diffwmr.velocity_profile import optimal_velocity_profile

    lines = lines or list(range(1, len(points) + 1))
    seg = np.hypot(*np.diff(points, axis=0).T)
    bad = np.flatnonzero(seg <= 1e-9)
    if bad.size:
        k = bad[0] + 1
        raise ValueError(
            f"{path}: line {lines[k]}: waypoint ({points[k, 0]:g}, {points[k, 1]:g}) repeats "
            "the one before (waypoints must be distinct)"
        )
    u = np.concatenate([[0.0], np.cumsum(seg)])
    spline = CubicSpline(u, points, axis=0, bc_type="natural")
    params = (jnp.asarray(spline.x), jnp.asarray(spline.c))
    profile = optimal_velocity_profile(
        _spline_path,
        0.0,
        float(u[-1]),
        a_r_max=a_max,
        a_t_max=a_max,
        step=float(u[-1]) / 2000,
        v_max=v_max,
        v_start=0.0,
        v_end=0.0,
        wheel_speed_max=wheel_rim_speed,
        track_width=track_width if wheel_rim_speed is not None else None,
        params=params,
        omega_max=omega_max,
    )
    tangent = spline(0.0, 1)
    start = [float(points[0, 0]), float(points[0, 1]), float(np.arctan2(tangent[1], tangent[0]))]
    record = {"kind": "waypoints", "rows": len(points), "v_max": v_max, "a_max": a_max}
    if omega_max is not None:
        record["omega_max"] = omega_max
    return ReferenceFile(profile, float(profile.total_time), start, record)


def path_poses(bag, topic):
    """The ``(x, y)`` (n, 2) of the poses of the first ``nav_msgs/Path`` message on ``topic``
    of a ROS bag (``rosbags``); ValueError naming the bag and topic when there is none."""
    from diffwmr.identify.bags import _read

    messages = _read(bag, {topic: ("nav_msgs/msg/Path",)})[topic]
    if not messages:
        raise ValueError(f"{bag}: topic {topic} holds no message")
    msg = messages[0][2]
    points = [(p.pose.position.x, p.pose.position.y) for p in msg.poses]
    return np.asarray(points, dtype=float).reshape(-1, 2)


def load(path, smoothing=0.0, profile=None, path_topic=None, rim_speed=None, track_width=None):
    """The :class:`ReferenceFile` of ``path``: a CSV trajectory (a ``t`` column), CSV
    waypoints (``x, y`` only) or, with ``path_topic``, a ROS bag's ``nav_msgs/Path``;
    ``profile``: ``{"v_max", "a_max"}`` (and optionally ``"omega_max"``) timing waypoints."""
    from pathlib import Path

    if not Path(path).exists():
        raise ValueError(
            f"reference {str(path)!r}: no such file (a CSV file, or a bag with --path-topic)"
        )
    if path_topic is not None:
        points = path_poses(path, path_topic)
        if len(points) < MIN_ROWS:
            raise ValueError(
                f"{path}: the Path on {path_topic} has {len(points)} poses; at least {MIN_ROWS}"
            )
        for k, p in enumerate(points):
            if not np.all(np.isfinite(p)):
                raise ValueError(f"{path}: {path_topic} pose {k}: ({p[0]}, {p[1]}) is not finite")
        lines = None
        source = {"path": str(path), "sha256": _bag_digest(path), "path_topic": path_topic}
    else:
        columns, lines = read_rows(path)
        if "t" in columns:
            return trajectory(path, smoothing)
        points = np.stack([columns["x"], columns["y"]], axis=1)
        source = {"path": str(path), "sha256": sha256(path)}
    profile = profile or {}
    if profile.get("v_max") is None or profile.get("a_max") is None:
        raise ValueError(
            f"{path}: waypoints (no t column) are timed by the velocity profile: give "
            "[setup.profile] v_max (m/s) and a_max (m/s²)"
        )
    ref = waypoints(
        path, points, profile["v_max"], profile["a_max"], rim_speed, track_width, lines,
        profile.get("omega_max"),
    )
    return ref._replace(record=source | ref.record)


def _bag_digest(path):
    from pathlib import Path

    p = Path(path)
    files = sorted(p.rglob("*")) if p.is_dir() else [p]
    h = hashlib.sha256()
    for f in files:
        if f.is_file():
            h.update(f.read_bytes())
    return h.hexdigest()
