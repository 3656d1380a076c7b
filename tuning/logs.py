"""Logged runs of a robot for :mod:`~diffwmr_tuning.identify`: CSV or NPZ files of the
measured pose and the commands sent, read and checked (:func:`read_log`)."""

from __future__ import annotations

import csv
import os
from typing import Any, NamedTuple

import jax
import numpy as np

from diffwmr import identified

MIN_SAMPLES = 5
COMMANDS = {
    "diff_drive": (("v", "omega"), ("wheel_right", "wheel_left")),
    "ackermann": (("v", "alpha"), ("v", "omega")),
}
"""Accepted command columns per model, in order of preference."""
POSE = ("t", "x", "y", "phi")


class Log(NamedTuple):
    """One run: ``t`` (n,) s, measured poses ``q`` (n, 3), commands ``u`` (n, 2) in the
    plant's nominal input (``(v, ω)`` for a differential drive, ``(v, α)`` for a car); the
    command at ``t[k]`` acts over ``[t[k], t[k+1])``."""

    name: str
    t: Any
    q: Any
    u: Any


def _columns(path):
    if str(path).endswith(".npz"):
        with np.load(path) as data:
            return {k: np.asarray(data[k], float).ravel() for k in data.files}
    with open(path, newline="") as fh:
        rows = list(csv.reader(row for row in fh if row.strip() and not row.startswith("#")))
    if not rows:
        raise ValueError(f"{path}: empty log")
    header = [h.strip() for h in rows[0]]
    try:
        values = np.array([[float(x) for x in row] for row in rows[1:]], float)
    except ValueError as err:
        raise ValueError(f"{path}: a value is not a number ({err})") from None
    if values.size and values.shape[1] != len(header):
        raise ValueError(f"{path}: rows have {values.shape[1]} values for {len(header)} columns")
    values = values.reshape(-1, len(header))
    return {h: values[:, i] for i, h in enumerate(header)}


def read_log(path, model="diff_drive", nominal=None):
    """Read a CSV (header row) or NPZ log with columns ``t, x, y, phi`` and the commands
    (:data:`COMMANDS`); wheel rates (rad/s) and yaw rates become the nominal model's input.
    A ROS bag is read by :func:`~diffwmr_tuning.bags.read_run`.

    Raises:
        ValueError naming the file: a missing column, a NaN, ``t`` not increasing, fewer
        than :data:`MIN_SAMPLES` samples.
    """
    from . import bags

    if bags.is_bag(path):  # a ROS bag, on its default topics
        return bags.read_run(path, model, nominal)
    if model not in COMMANDS:
        raise ValueError(f"model must be one of {sorted(COMMANDS)}, got {model!r}")
    nominal = identified.nominal_model(model, {}) if nominal is None else nominal
    try:
        cols = _columns(path)
    except OSError as err:
        raise ValueError(f"{path}: cannot read the log: {err}") from None
    options = [c for c in COMMANDS[model] if all(n in cols for n in c)]
    missing = [n for n in POSE if n not in cols]
    if missing or not options:
        wanted = " or ".join("/".join(c) for c in COMMANDS[model])
        raise ValueError(
            f"{path}: missing columns {missing or wanted}; a {model} log needs "
            f"{', '.join(POSE)} and {wanted}; it has {sorted(cols)}"
        )
    names = POSE + options[0]
    data = {n: cols[n] for n in names}
    n = len(data["t"])
    if n < MIN_SAMPLES:
        raise ValueError(f"{path}: {n} samples; a log needs at least {MIN_SAMPLES}")
    for name, col in data.items():
        if not np.all(np.isfinite(col)):
            raise ValueError(
                f"{path}: column {name} has NaN or infinite values "
                f"(first at row {int(np.argmin(np.isfinite(col)))})"
            )
    steps = np.diff(data["t"])
    if np.any(steps <= 0):
        raise ValueError(f"{path}: t must increase strictly (row {int(np.argmax(steps <= 0)) + 1})")
    a, b = data[options[0][0]], data[options[0][1]]
    if options[0] == ("wheel_right", "wheel_left"):
        a, b = nominal.from_wheel_rates(a, b)
    elif model == "ackermann" and options[0][1] == "omega":
        b = np.asarray(jax.vmap(nominal.steering)(a, b))
    q = np.stack([data["x"], data["y"], data["phi"]], axis=1)
    name = os.path.basename(str(path))
    return Log(name, data["t"], q, np.stack([np.asarray(a), np.asarray(b)], axis=1))
