"""Checkpoints of a Monte Carlo study: every finished chunk saved, a study resumed from them.

A checkpoint is a directory: ``study.json`` (the format, the study's fingerprint and what it
was computed from) and one ``chunk_NNNNNNNN.npz`` per finished chunk (its
:class:`~diffwmr.metrics.ScenarioMetrics` arrays and a JSON ``meta`` entry naming the
fingerprint, the chunk's index and its size), each written atomically
(:func:`diffwmr.files.write_npz`) and read back defensively (:func:`diffwmr.files.read_npz`).
A study resumed from it reads the saved chunks back as they were computed and simulates only
the others, so it returns bit for bit the :class:`~diffwmr.montecarlo.Result` of an
uninterrupted one.

The fingerprint (:func:`fingerprint`) is a SHA-256 of everything the numbers depend on:
diffwmr's version, the caller's ``identity`` (the CLI passes the resolved config), the whole
set-up by content (:func:`describe`: plant, law and its factory options, start, reference,
horizon, step and every simulate option such as the integrator and actuator), the scenario
distribution, ``n``, seed, chunk size, device count, criteria, gains and the float precision.
A checkpoint of another study, of an unknown format or that does not read back as written is
refused with a ValueError, never restarted or merged.

A resumed study reads the saved chunks into its per-scenario arrays, in memory or on disk.
In a run of several processes (:mod:`diffwmr.distributed`) process 0 reads and writes the
checkpoint and broadcasts what it read, chunk by chunk; a chunk is saved after the all-gather
that every process took part in, so a resumed run continues from the last chunk all of them
completed.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr.files import Corrupt, dumps, plain, read_npz, read_regular, write_atomic, write_npz
from diffwmr.mapped import put, read
from diffwmr.metrics import ScenarioMetrics, column_dtype

FORMAT = 2  # the checkpoint format version (2: the fingerprint describes values by content)
STUDY = "study.json"
_CHUNK = re.compile(r"chunk_([0-9]{8})\.npz")
_ENTRIES = "|".join(ScenarioMetrics._fields)


def fingerprint(study, gains, identity=None):
    """The SHA-256 (hex) of what the results of ``study`` (a :class:`Study`) with ``gains``
    depend on; ``identity``: JSON-able data a caller adds (the CLI: its resolved config)."""
    from diffwmr import __version__

    setup = study.setup
    described = {
        "format": FORMAT,
        "diffwmr": __version__,
        "identity": identity,
        "setup": describe(setup._replace(title=None, gains=None)),
        "spec": describe(study.spec),
        "n": study.n,
        "seed": study.seed,
        "chunk": study.chunk,
        "devices": study.n_devices,
        "criteria": study.criteria._asdict(),
        "gains": describe(jax.tree_util.tree_leaves(gains)),
        "float": str(jnp.result_type(float)),
    }
    text = json.dumps(plain(described), sort_keys=True, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def describe(value):
    """``value`` (a set-up, a model, a reference, options …) as JSON data by its content, the
    same in every process and run: NamedTuples and dataclasses by their fields, arrays by
    dtype, shape and values, functions by their qualified name (a law's factory options are
    its ``options`` text), anything else by its type and ``repr``."""
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    if isinstance(value, dict):
        return {str(k): describe(v) for k, v in value.items()}
    if hasattr(value, "_fields"):
        return [type(value).__qualname__, {f: describe(getattr(value, f)) for f in value._fields}]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = dataclasses.fields(value)
        values = {f.name: describe(getattr(value, f.name)) for f in fields}
        return [type(value).__qualname__, values]
    if isinstance(value, (list, tuple)):
        return [describe(v) for v in value]
    if isinstance(value, (np.ndarray, np.generic, jax.Array)):
        array = np.asarray(value)
        return [array.dtype.str, list(array.shape), array.tolist()]
    if isinstance(value, functools.partial):
        return ["partial", describe(value.func), describe(value.args), describe(value.keywords)]
    if callable(value):
        return f"{getattr(value, '__module__', '')}.{getattr(value, '__qualname__', repr(value))}"
    return f"{type(value).__qualname__}: {value!r}"


class Checkpoint:
    """The checkpoint directory of one study and gain set (see the module docstring)."""

    def __init__(self, directory, digest, n, chunk):
        self.directory, self.digest = Path(directory), digest
        self.n, self.chunk = n, chunk
        self.n_chunks = -(-n // chunk)

    def _refuse(self, why):
        return ValueError(
            f"checkpoint {self.directory} {why}; resume the same study (same config, seed, "
            "gains, precision, devices) or use a new --out"
        )

    def _corrupt(self, path, why):
        return ValueError(
            f"checkpoint {path} is corrupt ({why}); delete {self.directory} or run without --resume"
        )

    def load(self, columns):
        """Write the saved chunks into ``columns`` (``{field: (n,) array}``, in memory or
        file-mapped) and return the (n_chunks,) bool mask of those chunks; a new checkpoint
        when the directory holds none. Raises ValueError for another study's or a corrupt
        one."""
        done = np.zeros(self.n_chunks, bool)
        study = self.directory / STUDY
        if not study.exists():
            self.directory.mkdir(parents=True, exist_ok=True)
            self._start()
            return done
        try:
            meta = json.loads(read_regular(study, 2**20, "checkpoint's study.json").decode())
        except (ValueError, RecursionError) as err:  # (JSON and UTF-8 errors are ValueErrors)
            raise self._corrupt(study, f"{type(err).__name__}: {err}") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise self._refuse(f"has format {_get(meta, 'format')!r}, this version writes {FORMAT}")
        if meta.get("fingerprint") != self.digest:
            raise self._refuse(
                f"holds another study (fingerprint {str(_get(meta, 'fingerprint'))[:12]}…, "
                f"this study {self.digest[:12]}…)"
            )
        for path in sorted(self.directory.iterdir()):
            match = _CHUNK.fullmatch(path.name)
            if path.name.startswith(".") and path.name.endswith(".tmp"):
                path.unlink(missing_ok=True)  # a write cut short before its rename
            elif match:
                index = int(match.group(1))
                if index >= self.n_chunks:
                    raise self._corrupt(path, f"chunk {index} of a study of {self.n_chunks}")
                start = index * self.chunk
                count = min(self.chunk, self.n - start)
                for f, values in self._read(path, index, count).items():
                    put(columns[f], start, values)
                done[index] = True
        return done

    def _start(self):
        write_atomic(
            self.directory / STUDY,
            dumps({"format": FORMAT, "fingerprint": self.digest, "n": self.n, "chunk": self.chunk}),
        )

    def _read(self, path, index, count):
        try:
            meta, arrays = read_npz(path, _ENTRIES, ScenarioMetrics._fields, 64 * count + 2**16)
        except Corrupt as err:
            raise self._corrupt(path, err.why) from None
        if meta != {"fingerprint": self.digest, "index": index, "count": count}:
            raise self._corrupt(
                path, f"its metadata {str(meta)[:200]} is not chunk {index} of this study"
            )
        for f, values in arrays.items():
            kind = column_dtype(f)
            if values.shape != (count,) or values.dtype != kind:
                raise self._corrupt(
                    path,
                    f"{f} has shape {values.shape} and dtype "
                    f"{values.dtype}, expected ({count},) {np.dtype(kind)}",
                )
        return arrays

    def save(self, index, values):
        """Save chunk ``index``: ``{field: (count,) array}``."""
        count = min(self.chunk, self.n - index * self.chunk)
        write_npz(
            self.directory / f"chunk_{index:08d}.npz",
            {"fingerprint": self.digest, "index": index, "count": count},
            **{f: np.asarray(values[f]) for f in ScenarioMetrics._fields},
        )


def _get(meta, key):
    return meta.get(key) if isinstance(meta, dict) else None


def load_everywhere(checkpoint, columns):
    """:meth:`Checkpoint.load` on process 0, what it read broadcast to every process (the
    other processes raise process 0's refusal rather than wait for it), one chunk at a time."""
    if jax.process_count() == 1:
        return checkpoint.load(columns)
    from jax.experimental import multihost_utils

    first = jax.process_index() == 0
    done, error = np.zeros(checkpoint.n_chunks, bool), ""
    if first:
        try:
            done = checkpoint.load(columns)
        except ValueError as err:
            error = str(err)
    code = np.frombuffer(error.encode()[:4000].ljust(4000), np.uint8)
    code = np.asarray(multihost_utils.broadcast_one_to_all(code, is_source=first))
    message = bytes(code).decode(errors="replace").rstrip()
    if message:
        raise ValueError(message if first else f"process 0 refused the checkpoint: {message}")
    done = np.asarray(
        multihost_utils.broadcast_one_to_all(done.astype(np.uint8), is_source=first), bool
    )
    for index in np.flatnonzero(done).tolist():
        start = index * checkpoint.chunk
        count = min(checkpoint.chunk, checkpoint.n - start)
        # (in float32 mode the float64 values pass as float32: they hold float32 values,
        # exactly; the flags pass as uint8)
        values = {
            f: np.asarray(read(columns[f], start, start + count), np.float64)
            for f in ScenarioMetrics._fields
        }
        values = multihost_utils.broadcast_one_to_all(values, is_source=first)
        if not first:
            for f, v in values.items():
                put(columns[f], start, np.asarray(v, columns[f].dtype))
    return done
