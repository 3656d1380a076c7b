"""Arrays kept in files instead of memory, written and read in blocks so that the process's
resident memory does not grow with their length.

A :func:`scratch` array lives in an anonymous file (``tempfile.TemporaryFile``: no name in
the directory, its space freed when the last view of the array is dropped) mapped into the
process. Touching a mapped page makes it resident; :func:`put` and :func:`blocks` hand every
page they touched back to the page cache (``madvise(MADV_DONTNEED)``; the data stays in the
file), so writing or reading n values costs one block of memory, not n. They work on any
array — one in memory is simply read or written.
"""

from __future__ import annotations

import errno
import mmap
import os
import tempfile

import numpy as np

BLOCK = 1 << 16
"""Elements per block that :func:`blocks` yields (512 KiB of float64). Fixed, so that what is
computed from blocks does not depend on how an array was filled (in chunks of any size)."""


FOLIO = 2 << 20  # bytes: the largest page-cache folio on x86-64 (a 2 MiB huge page)


def scratch(n, dtype, directory):
    """A writable (n,) array of ``dtype`` in an anonymous file in ``directory`` (its initial
    values are zeros). Its blocks are allocated first (``posix_fallocate``), so that a full
    disk is an OSError here, not a SIGBUS when a page of the mapping is first written."""
    size = max(int(n) * np.dtype(dtype).itemsize, 1)
    with tempfile.TemporaryFile(dir=directory) as file:
        try:
            os.posix_fallocate(file.fileno(), 0, size)
        except OSError as err:
            if err.errno not in (errno.EOPNOTSUPP, errno.EINVAL):  # (a file system without it)
                raise OSError(
                    err.errno,
                    f"could not reserve {size} bytes in {directory} for a study's results: "
                    f"{err.strerror or err}",
                ) from None
        return np.memmap(file, dtype, mode="w+", shape=(n,))


def read_only(array):
    """A view of ``array`` that cannot be written to (the data is shared)."""
    view = array.view()
    view.flags.writeable = False
    return view


def put(array, start, values):
    """``array[start : start + len(values)] = values``, the pages written then dropped."""
    stop = start + len(values)
    array[start:stop] = values
    _drop(array, start, stop)


def blocks(*arrays):
    """Consecutive blocks of :data:`BLOCK` elements of 1-D arrays of one length, as tuples
    ``(start, block, …)`` of in-memory arrays; the pages of file-mapped arrays are dropped
    after each block is copied out."""
    n = len(arrays[0])
    for start in range(0, n, BLOCK):
        stop = min(start + BLOCK, n)
        yield (start, *(read(a, start, stop) for a in arrays))


def read(array, start, stop):
    """``array[start:stop]`` in memory (a copy, its pages dropped, when file-mapped)."""
    if _mapping(array) is None:
        return array[start:stop]
    block = np.array(array[start:stop])
    _drop(array, start, stop)
    return block


def _mapping(array):
    """The ``mmap`` behind a contiguous 1-D array, or None when it is in memory."""
    base = array
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, mmap.mmap) and array.ndim == 1 and array.flags.c_contiguous:
        return base
    return None


def _drop(array, start, stop):
    """Hand the pages holding ``array[start:stop]`` back to the page cache, and those within
    :data:`FOLIO` around them: a read fault may map a whole large page-cache folio, beyond the
    pages read."""
    mapping = _mapping(array)
    if mapping is None or stop <= start:
        return
    origin = np.frombuffer(mapping, np.uint8).ctypes.data
    first = max(array.ctypes.data - origin + start * array.itemsize - FOLIO, 0)
    last = min(array.ctypes.data - origin + stop * array.itemsize + FOLIO, len(mapping))
    page = first - first % mmap.PAGESIZE
    mapping.madvise(mmap.MADV_DONTNEED, page, last - page)
