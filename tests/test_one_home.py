"""One home for each idea: the guarded npz-plus-metadata reader (:func:`diffwmr.files.read_npz`,
which the tuning and Monte Carlo checkpoints read through) and the one CVaR
(:func:`diffwmr.metrics.tail_mean`, which the NumPy and the block path share)."""

import io
import zipfile

import numpy as np
import pytest

from diffwmr import files

# --- the guarded npz reader -------------------------------------------------------------------


def _good(tmp_path, **arrays):
    path = tmp_path / "good.npz"
    files.write_npz(path, {"index": 3, "name": "x"}, **(arrays or {"a/0": np.arange(4.0)}))
    return path


def test_read_npz_returns_what_write_npz_wrote(tmp_path):
    path = _good(tmp_path, **{"a/0": np.arange(4.0), "a/1": np.int32(7)})
    meta, arrays = files.read_npz(path, r"a/[0-9]", required=["a/0"])
    assert meta == {"index": 3, "name": "x"}
    assert sorted(arrays) == ["a/0", "a/1"]
    np.testing.assert_array_equal(arrays["a/0"], np.arange(4.0))
    assert arrays["a/1"].dtype == np.int32 and arrays["a/1"] == 7


def _refused(path, match, allowed=r"a/[0-9]", required=(), limit=2**20):
    with pytest.raises(files.Corrupt, match=match) as info:
        files.read_npz(path, allowed, required, limit)
    assert isinstance(info.value, ValueError) and str(path) in str(info.value)
    assert info.value.path == path and info.value.why in str(info.value)


def test_read_npz_refuses_a_truncated_a_foreign_or_an_incomplete_file(tmp_path):
    good = _good(tmp_path)
    data = good.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    _refused(cut, r"cut.npz is corrupt \(BadZipFile")
    _refused(good, r"no entry 'a/1'", required=["a/0", "a/1"])  # a missing key
    _refused(good, r"unexpected entry 'a/0.npy'", allowed="b")  # a foreign one
    _refused(good, r"unpack to more than 100 bytes", limit=100)  # a zip bomb
    bare = tmp_path / "bare.npz"
    files.write_npz(bare, **{"a/0": np.zeros(2)})
    _refused(bare, r"no entry 'meta'")
    garbled = tmp_path / "garbled.npz"
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.frombuffer(b"{not json", np.uint8))
    garbled.write_bytes(buffer.getvalue())
    _refused(garbled, r"JSONDecodeError")
    (tmp_path / "dir.npz").mkdir()
    _refused(tmp_path / "dir.npz", r"not a regular file")


def test_read_npz_never_loads_a_pickle(tmp_path):
    path = tmp_path / "pickle.npz"
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.frombuffer(b"{}", np.uint8), **{"a/0": np.array([None], object)})
    path.write_bytes(buffer.getvalue())
    _refused(path, r"Object arrays cannot be loaded when allow_pickle=False")
    with zipfile.ZipFile(path, "w") as archive:  # an entry that is no .npy
        archive.writestr("a/0", b"x")
    _refused(path, r"unexpected entry 'a/0'")
