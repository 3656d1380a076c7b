"""Files a run writes: atomic, strict JSON, float digits of their precision.

Every file of a results directory (``result.json``, ``summary.json``, ``metrics.npz``,
checkpoints, plots) is written by :func:`atomic`: a unique temporary file in the same
directory (created exclusively, never through a link), synced, renamed over the target, and
the directory synced: a reader, a resumed run or a power cut sees the old file or the new
one, never a torn one, and two runs never share a temporary file. The file gets the mode a
plain ``open`` gives it (``0666`` less the umask: 0644 under umask 022), so that a ROS node
or a colleague running as another user can read it. :func:`lock` keeps two runs out of one
directory.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import math
import os
import re
import socket
import stat
import tempfile
import zipfile
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic(path):
    """A binary file to write the new content of ``path`` into; when the ``with`` block
    ends it replaces ``path`` atomically (see the module docstring).

    Raises:
        OSError: naming ``path`` (no space left, a read-only directory …); the temporary
            file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    # mkstemp opens with O_CREAT | O_EXCL (and O_NOFOLLOW where the OS has it): a name
    # planted in advance, or a symbolic link, is never written through
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp's 0600 is for the temporary name; the file is the user's: 0666 − umask
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise OSError(err.errno, f"could not write {path}: {err.strerror or err}") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


def _umask():
    """The process's file-mode creation mask: Linux's ``/proc/self/status`` says it without
    changing it; elsewhere it is read by setting it and setting it back (a file another
    thread creates in between gets the stricter 077)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o077)
    os.umask(mask)
    return mask


def write_atomic(path, data):
    """Write ``data`` (bytes or str) to ``path`` atomically (:func:`atomic`)."""
    with atomic(path) as f:
        f.write(data.encode() if isinstance(data, str) else data)


def save_figure(fig, path, dpi=110):
    """Save a matplotlib figure to ``path`` atomically (PNG) and close it."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    write_atomic(path, buffer.getvalue())


def write_npz(path, meta=None, **arrays):
    """Write small NumPy arrays of any shape to ``path`` atomically, as ``np.savez`` does
    (built in memory: for large 1-D columns, :func:`save_npz`); ``meta``: JSON data, stored
    as the UTF-8 entry ``meta`` that :func:`read_npz` returns."""
    if meta is not None:
        arrays = {"meta": np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    write_atomic(path, buffer.getvalue())


class Corrupt(ValueError):
    """A file that does not read back as written: ``path`` and ``why``, for a caller that
    words its own refusal."""

    def __init__(self, path, why):
        super().__init__(f"{path} is corrupt ({why})")
        self.path, self.why = path, why


def read_npz(path, allowed, required=(), limit=256 * 2**20):
    """``(meta, arrays)`` of the ``.npz`` that :func:`write_npz` wrote to ``path`` with
    ``meta``: that JSON data and ``{name: array}`` of the other entries, read defensively. A
    FIFO or device is refused unopened (:func:`open_regular`); before anything is
    decompressed, every entry must be ``NAME.npy`` with ``NAME`` matching the regular
    expression ``allowed`` (or ``meta``), ``meta`` and the ``required`` names be there, and
    the entries unpack to at most ``limit`` bytes; no pickle is ever loaded.

    Raises:
        Corrupt: a ValueError naming ``path`` and why (not a regular file, not a zip, cut
            short, a foreign or missing entry, too large, metadata that is not JSON …).
    """
    allowed = re.compile(allowed)
    try:
        with open_regular(path) as f:
            with zipfile.ZipFile(f) as archive:
                infos = archive.infolist()
            names = {info.filename.removesuffix(".npy") for info in infos}
            for info in infos:
                name = info.filename.removesuffix(".npy")
                if name == info.filename or not (name == "meta" or allowed.fullmatch(name)):
                    raise Corrupt(path, f"unexpected entry {info.filename[:60]!r}")
            missing = sorted({"meta", *required} - names)
            if missing:
                raise Corrupt(path, f"no entry {missing[0]!r}")
            if sum(info.file_size for info in infos) > limit:
                raise Corrupt(path, f"it would unpack to more than {limit} bytes")
            f.seek(0)
            with np.load(f, allow_pickle=False) as data:
                meta = json.loads(bytes(data["meta"]).decode())
                arrays = {name: data[name] for name in data.files if name != "meta"}
    except Corrupt:
        raise
    # whatever a torn or garbled file makes the readers raise (zip, npy header, JSON, UTF-8)
    except Exception as err:  # noqa: BLE001
        raise Corrupt(path, f"{type(err).__name__}: {err}") from None
    return meta, arrays


def save_npz(path, **arrays):
    """Write 1-D NumPy arrays to ``path`` atomically as the ``.npz`` that ``np.savez`` writes
    (one uncompressed ``NAME.npy`` entry each), block by block: memory does not grow with
    their length, and file-mapped arrays are read without becoming resident
    (:func:`diffwmr.mapped.blocks`). A ``range`` is written as int64 without being built."""
    from diffwmr.mapped import BLOCK, blocks

    for name, values in arrays.items():
        if not isinstance(values, range) and np.ndim(values) != 1:
            raise ValueError(f"save_npz writes 1-D arrays; {name} has shape {np.shape(values)}")
    with atomic(path) as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as archive:
        for name, values in arrays.items():
            dtype = np.dtype(np.int64) if isinstance(values, range) else values.dtype
            header = {
                "descr": np.lib.format.dtype_to_descr(dtype),
                "fortran_order": False,
                "shape": (len(values),),
            }
            with archive.open(f"{name}.npy", "w", force_zip64=True) as entry:
                np.lib.format.write_array_header_1_0(entry, header)
                if isinstance(values, range):
                    for start in range(0, len(values), BLOCK):
                        part = values[start : start + BLOCK]
                        entry.write(np.arange(part.start, part.stop, part.step, dtype).tobytes())
                else:
                    for _, block in blocks(values):
                        entry.write(block.tobytes())


def plain(value):
    """``value`` as plain JSON data: NumPy and JAX scalars and arrays become floats, ints,
    bools and lists; a float32 number keeps only its meaningful digits (``0.9``, not
    ``0.8999999761581421``); tuples become lists and dict keys strings."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, float):
        return value
    if isinstance(value, np.floating) or (hasattr(value, "dtype") and hasattr(value, "shape")):
        array = np.asarray(value)
        if array.ndim:
            return [plain(v) for v in array]
        if array.dtype == np.bool_:
            return bool(array)
        if np.issubdtype(array.dtype, np.integer):
            return int(array)
        # str of a NumPy float is its shortest round-tripping decimal in its own precision
        return float(str(array.dtype.type(array[()])))
    return value


def dumps(value):
    """Strict JSON text of ``value`` (:func:`plain` first). NaN and infinity are not JSON:
    they are written as ``null``."""
    return json.dumps(_finite_or_null(plain(value)), indent=2, allow_nan=False) + "\n"


def _finite_or_null(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_or_null(v) for v in value]
    return value


def write_json(path, value):
    """Write ``value`` as strict JSON (:func:`dumps`) to ``path`` atomically."""
    write_atomic(path, dumps(value))


MAX_JSON_BYTES = 64 * 2**20  # the largest JSON input read (a model, a result, a config)


@contextlib.contextmanager
def open_regular(path):
    """``path`` opened for binary reading if it is a regular file (links followed); a FIFO,
    a device or a directory is refused without blocking on it. ValueError naming ``path``."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as err:
        raise ValueError(f"{path}: cannot read it ({err.strerror or err})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ValueError(f"{path}: is not a regular file")
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with f:
        yield f


def read_regular(path, limit, what="file"):
    """The bytes of the regular file ``path`` (:func:`open_regular`), refused when it holds
    more than ``limit`` bytes — before they are read."""
    with open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        if size > limit:
            raise ValueError(f"{path}: holds {size} bytes; a {what} is at most {limit}")
        return f.read(limit + 1)[:limit]


def read_json(path, what):
    """The JSON object of the file ``path`` (a ``what``: e.g. "tuning result"); ValueError
    naming it when it is not a regular file, too large, not UTF-8, not JSON, nested too
    deeply or not an object."""
    data = read_regular(path, MAX_JSON_BYTES, what)
    try:
        value = json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path}: is not UTF-8 text (byte {err.start}); a {what} is JSON"
        ) from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not a valid JSON {what}: {err}") from None
    except RecursionError:
        raise ValueError(f"{path}: nested too deeply to be a {what}") from None
    if not isinstance(value, dict):
        raise ValueError(f"{path}: a {what} must be a JSON object")
    return value


LOCK = ".lock"  # the lock file of a results directory (see :func:`lock`)


@contextlib.contextmanager
def lock(directory):
    """Hold ``directory/.lock`` while a run writes into ``directory``; refuse a live one.

    The lock is an exclusive ``flock`` on the file, which holds the holder's PID and host for
    the message. The kernel drops the lock when its holder dies, however it dies (SIGKILL
    included): a lock file left by a dead process is stale and is taken over.

    Raises:
        OSError: naming the PID and host of the run that holds the lock.
    """
    path = Path(directory) / LOCK
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise OSError(
                f"{directory} is in use by another run ({holder}, lock {path}); wait for it "
                "to finish or choose another --out"
            ) from None
        # the holder before us may have removed the file between our open and our flock
        try:
            same = os.stat(path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode())
        yield path
    finally:
        path.unlink(missing_ok=True)  # before the close: nobody locks a file being removed
        os.close(fd)


def _holder(fd):
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode())
        return f"PID {int(info['pid'])} on {str(info['host'])[:100]}"
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        return "a process that has not written its PID yet"
