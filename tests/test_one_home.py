"""One home for each idea: the guarded npz-plus-metadata reader (:func:`diffwmr.files.read_npz`,
which the tuning and Monte Carlo checkpoints read through) and the one CVaR
(:func:`diffwmr.metrics.tail_mean`, which the NumPy and the block path share)."""

import io
import math
import zipfile

import numpy as np
import pytest

from diffwmr import files, metrics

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


# --- one CVaR ---------------------------------------------------------------------------------

ALPHAS = (0.0, 0.5, 0.9, 0.95, 0.99)


def _samples(seed, n):
    """Random values with ties (rounded to a grid), sometimes ±inf."""
    rng = np.random.default_rng(seed)
    x = np.round(rng.normal(size=n) * 4) / 4
    if seed % 3 == 1:
        x[rng.integers(0, n, 2)] = np.inf
    if seed % 3 == 2:
        x[rng.integers(0, n, 3)] = -np.inf
    return x


def _exact(x, alpha):
    """The closed form: the exactly rounded sum of the ⌈(1−α)n⌉ largest, divided by their number."""
    k = max(1, math.ceil((1 - alpha) * x.size - 1e-9))
    worst = np.sort(x)[-k:]
    if np.isinf(worst).any():
        return float(np.mean(worst))
    return math.fsum(worst) / k


@pytest.mark.parametrize("seed", range(6))
def test_the_numpy_cvar_is_the_exact_tail_mean(seed):
    for n in (1, 2, 7, 40, 333):
        x = _samples(seed, n)
        for alpha in ALPHAS:
            assert metrics.cvar(x, alpha) == pytest.approx(
                _exact(x, alpha), rel=0, abs=0, nan_ok=True
            )
    # NaN sorts last, as in np.sort: one NaN makes the tail NaN; both infinities too
    assert math.isnan(metrics.cvar(np.array([0.0, np.nan, 1.0]), 0.9))
    assert math.isnan(metrics.cvar(np.array([np.inf, -np.inf]), 0.0))
    assert metrics.cvar(np.array([-np.inf, -np.inf, 1.0]), 0.5) == -math.inf
    assert math.isnan(metrics.cvar(np.zeros(0), 0.9))
    # a sum that overflows float64 while the mean does not
    assert metrics.cvar(np.full(5, 1e308), 0.0) == 1e308
    # several rows: one CVaR each, along the last axis
    rows = np.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(metrics.cvar(rows, 0.5), [2.5, 6.5, 10.5])


@pytest.mark.parametrize("seed", range(6))
def test_the_block_path_is_the_numpy_path_bit_for_bit(seed, monkeypatch):
    from diffwmr import mapped
    from diffwmr.montecarlo import stats

    x = _samples(seed, 1000)
    x[::97] = np.nan  # non-finite values are left out of a summary (n_nonfinite)
    finite = x[np.isfinite(x)]
    for alpha in ALPHAS:
        expected = metrics.cvar(finite, alpha)
        assert expected == _exact(finite, alpha)
        assert stats.describe(x, alpha)["cvar"] == expected
        monkeypatch.setattr(mapped, "BLOCK", 37)  # the values cut into 28 blocks
        assert stats.describe(x, alpha)["cvar"] == expected
        monkeypatch.undo()


@pytest.mark.parametrize("seed", range(6))
def test_the_jax_cvars_are_the_numpy_one(seed):
    import jax.numpy as jnp

    from tuning import objectives

    x = _samples(seed, 64)
    rng = np.random.default_rng(seed)
    if seed == 3:
        x[5] = np.nan  # a NaN makes the tail NaN here too, not the lowest value
    mask = rng.random(64) < 0.6
    masked = np.where(mask, x, np.nan)  # what the mask leaves out may be anything, NaN too
    for alpha in ALPHAS:
        np.testing.assert_allclose(
            float(metrics.cvar(jnp.asarray(x), alpha)), metrics.cvar(x, alpha), rtol=1e-14
        )
        expected = metrics.cvar(x[mask], alpha)
        for got in (
            metrics.cvar(jnp.asarray(masked), alpha, jnp.asarray(mask)),
            objectives.aggregate(jnp.asarray(masked), "cvar", alpha, where=jnp.asarray(mask)),
        ):
            np.testing.assert_allclose(float(got), expected, rtol=1e-14)
        np.testing.assert_allclose(
            float(objectives.aggregate(jnp.asarray(x), "cvar", alpha)),
            metrics.cvar(x, alpha),
            rtol=1e-14,
        )
