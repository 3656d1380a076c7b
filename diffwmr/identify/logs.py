"""Logged runs of a robot for :mod:`~diffwmr.identify`: CSV or NPZ files of the
measured pose and the commands sent, read and checked (:func:`read_file`). The layer below
:mod:`~diffwmr.identify.bags`; :func:`diffwmr.identify.reading.read_log` reads either."""

from __future__ import annotations

import csv
import math
import os
import zipfile
from typing import Any, NamedTuple

import jax
import numpy as np

from diffwmr import files, identified
from diffwmr.validation import echo

MIN_SAMPLES = 5
COMMANDS = {
    "diff_drive": (("v", "omega"), ("wheel_right", "wheel_left")),
    "ackermann": (("v", "alpha"), ("v", "omega")),
}
"""Accepted command columns per model, in order of preference."""
POSE = ("t", "x", "y", "phi")


class Log(NamedTuple):
    """One run: ``t`` (n,) s, measured poses ``q`` (n, 3), commands ``u`` (m, 2) in the
    plant's nominal input (``(v, ω)`` for a differential drive, ``(v, α)`` for a car), each
    held from its time to the next: ``t_u`` (m,) s (a bag's commands, on their own clock;
    ``None``: at the pose times, the command at ``t[k]`` acting over ``[t[k], t[k+1])``)."""

    name: str
    t: Any
    q: Any
    u: Any
    t_u: Any = None


MAX_SAMPLES = 100_000
"""The most samples a log may hold (over an hour at 20 Hz); a longer one is refused before
it is parsed — split it, or down-sample it."""
MAX_CSV_BYTES = 64 * 2**20  # the largest CSV log read
_MAX_ENTRY = 8 * MAX_SAMPLES + 2**16  # the largest NPZ entry unpacked (float64 and header)


def _csv_columns(path):
    """``({name: float column}, file line of every sample)`` of a CSV log."""
    data = files.read_regular(path, MAX_CSV_BYTES, "CSV log")
    if b"\x00" in data:
        raise ValueError(f"{path}: is not a text file (it holds NUL bytes); a log is CSV or NPZ")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data[: err.start].count(b"\n") + 1
        raise ValueError(f"{path}: is not UTF-8 text (line {line}); a CSV log is UTF-8") from None
    kept = [
        (number, line)
        for number, line in enumerate(text.splitlines(), 1)
        if line.strip() and not line.startswith("#")
    ]
    if not kept:
        raise ValueError(f"{path}: empty log")
    if len(kept) - 1 > MAX_SAMPLES:
        raise ValueError(f"{path}: holds more than {MAX_SAMPLES} samples; split or down-sample it")
    rows = list(csv.reader(line for _, line in kept))
    header = [h.strip() for h in rows[0]]
    for i, name in enumerate(header):
        if name in header[:i]:
            raise ValueError(
                f"{path}: column {name} appears twice (columns {header.index(name) + 1} "
                f"and {i + 1})"
            )
    values = np.empty((len(rows) - 1, len(header)))
    for k, row in enumerate(rows[1:]):
        number = kept[k + 1][0]
        if len(row) != len(header):
            raise ValueError(
                f"{path}: line {number} has {len(row)} values for the {len(header)} columns "
                f"{','.join(header)}"
            )
        for j, x in enumerate(row):
            try:
                values[k, j] = float(x)
            except ValueError:
                raise ValueError(
                    f"{path}: line {number}, column {header[j]}: {echo(x)} is not a number"
                ) from None
    lines = np.asarray([number for number, _ in kept[1:]])
    return {h: values[:, i] for i, h in enumerate(header)}, lines


def _npz_entries(path):
    """``{name: (ZipInfo, shape, dtype)}`` of an NPZ log, from the headers alone: nothing is
    unpacked yet, and an entry that would unpack beyond a log's size is refused."""
    with files.open_regular(path) as f:
        try:
            archive = zipfile.ZipFile(f)
        except (zipfile.BadZipFile, OSError, EOFError) as err:
            raise ValueError(
                f"{path}: is not an NPZ archive (a zip of .npy arrays): {err}"
            ) from None
        entries = {}
        with archive:
            for info in archive.infolist():
                name = info.filename
                if not name.endswith(".npy"):
                    raise ValueError(f"{path}: entry {echo(name)} is not a .npy array")
                if info.file_size > _MAX_ENTRY:
                    raise ValueError(
                        f"{path}: entry {echo(name)} would unpack to {info.file_size} bytes; a "
                        f"column holds at most {MAX_SAMPLES} samples"
                    )
                try:
                    with archive.open(info) as entry:
                        version = np.lib.format.read_magic(entry)
                        read = (
                            np.lib.format.read_array_header_1_0
                            if version == (1, 0)
                            else np.lib.format.read_array_header_2_0
                        )
                        shape, _, dtype = read(entry)
                except Exception as err:  # noqa: BLE001  (whatever a garbled zip or npy raises)
                    raise ValueError(
                        f"{path}: entry {echo(name)} is not a readable .npy array "
                        f"({type(err).__name__}: {err})"
                    ) from None
                entries[name[: -len(".npy")]] = (info, shape, dtype)
    return entries


def _npz_column(path, name, entry):
    """The 1-D float column ``name`` of an NPZ log, checked from its header before it is
    unpacked."""
    info, shape, dtype = entry
    if dtype.hasobject:
        raise ValueError(f"{path}: column {name} holds object values, not numbers")
    if dtype.kind not in "biuf":
        raise ValueError(f"{path}: column {name} holds {dtype.str} values, not numbers")
    count = math.prod(shape)
    if count > MAX_SAMPLES:
        raise ValueError(
            f"{path}: column {name} claims {count} values; a log holds at most {MAX_SAMPLES}"
        )
    if len(shape) != 1:
        raise ValueError(f"{path}: column {name} has shape {tuple(shape)}; a column is 1-D")
    with files.open_regular(path) as f, zipfile.ZipFile(f) as archive, archive.open(info) as e:
        return np.asarray(np.lib.format.read_array(e, allow_pickle=False), float)


def _columns(path, names):
    """``({name: float column}, file line of every sample or None)`` of the columns ``names``
    (those the log has) of a CSV or NPZ log, the columns of one length."""
    if str(path).endswith(".npz"):
        entries = _npz_entries(path)
        columns = {n: _npz_column(path, n, entries[n]) for n in names if n in entries}
        columns |= {n: None for n in entries if n not in columns}  # present, not needed
        lines = None
    else:
        columns, lines = _csv_columns(path)
    if columns.get("t") is not None:
        for name, values in columns.items():
            if values is not None and len(values) != len(columns["t"]):
                raise ValueError(
                    f"{path}: column {name} has {len(values)} values; t has {len(columns['t'])}"
                )
    return columns, lines


def read_file(path, model="diff_drive", nominal=None):
    """Read a CSV (header row) or NPZ log with columns ``t, x, y, phi`` and the commands
    (:data:`COMMANDS`); wheel rates (rad/s) and yaw rates become the nominal model's input.

    Raises:
        ValueError naming the file: a missing column, a NaN, ``t`` not increasing, fewer
        than :data:`MIN_SAMPLES` samples.
    """
    if model not in COMMANDS:
        raise ValueError(f"model must be one of {sorted(COMMANDS)}, got {model!r}")
    nominal = identified.nominal_model(model, {}) if nominal is None else nominal
    wanted = {*POSE, *(n for c in COMMANDS[model] for n in c)}
    cols, lines = _columns(path, wanted)
    at = (lambda k: f"line {lines[k]}") if lines is not None else (lambda k: f"sample {k}")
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
                f"(first at {at(int(np.argmin(np.isfinite(col))))})"
            )
    steps = np.diff(data["t"])
    if np.any(steps <= 0):
        raise ValueError(f"{path}: t must increase strictly ({at(int(np.argmax(steps <= 0)) + 1)})")
    a, b = data[options[0][0]], data[options[0][1]]
    if options[0] == ("wheel_right", "wheel_left"):
        a, b = nominal.from_wheel_rates(a, b)
    elif model == "ackermann" and options[0][1] == "omega":
        b = np.asarray(jax.vmap(nominal.steering)(a, b))
    q = np.stack([data["x"], data["y"], data["phi"]], axis=1)
    name = os.path.basename(str(path))
    return Log(name, data["t"], q, np.stack([np.asarray(a), np.asarray(b)], axis=1))
