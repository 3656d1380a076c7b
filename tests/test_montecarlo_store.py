"""Monte Carlo studies kept on disk: the same numbers and summaries as in memory, bit for bit,
statistics computed in blocks exactly as NumPy computes them, metrics.npz written in blocks,
and host memory that does not grow with the number of scenarios."""

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from diffwmr import files, mapped
from diffwmr import montecarlo as mc
from diffwmr.metrics import cvar
from diffwmr.montecarlo import stats
from tests.test_montecarlo import CRIT, SETUP, SPEC, _same
from tests.test_montecarlo_resume import Stop, _count_calls

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of 5 values and buckets of at most 3 read whole: every block and selection path
    runs on a study of a few dozen scenarios."""
    monkeypatch.setattr(mapped, "BLOCK", 5)
    monkeypatch.setattr(stats, "COLLECT", 3)


def test_a_study_on_disk_or_resumed_has_the_in_memory_summary_bit_for_bit(
    tmp_path, monkeypatch, small_blocks
):
    memory = mc.Study(SETUP, SPEC, 37, 5, CRIT, 8, None)()
    store = tmp_path / "store"
    disk = mc.Study(SETUP, SPEC, 37, 5, CRIT, 8, None, store=store)()
    _same(disk, memory)
    assert disk.summary() == memory.summary()
    assert disk.failures.tolist() == memory.failures.tolist() == memory.summary()["failure_indices"]
    assert isinstance(disk.success, np.memmap) and not disk.metrics["rms_error"].flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        disk.metrics["rms_error"][0] = 1.0
    assert list(store.iterdir()) == []  # anonymous files: nothing to clean up
    # a study on disk stopped in its third chunk, then resumed
    study = mc.Study(SETUP, SPEC, 37, 5, CRIT, 8, None, store=store)
    with monkeypatch.context() as m:
        _count_calls(m, study, fail_at=3)
        with pytest.raises(Stop):
            study(checkpoint=tmp_path / "checkpoint")
    resumed = study(checkpoint=tmp_path / "checkpoint")
    _same(resumed, memory)
    assert resumed.summary() == memory.summary()
    weak = SETUP.gains._replace(g=5.0)
    on_disk = mc.compare(SETUP, SPEC, SETUP.gains, weak, n=24, seed=3, criteria=CRIT, store=store)
    in_memory = mc.compare(SETUP, SPEC, SETUP.gains, weak, n=24, seed=3, criteria=CRIT)
    assert on_disk[2] == in_memory[2]


def _samples(rng):
    """Arrays that stress an order statistic: ties, ±0, ±inf, NaN, subnormals, wide ranges."""
    for n in (1, 2, 3, 7, 40, 333):
        yield rng.normal(size=n)
        yield rng.integers(-3, 4, size=n).astype(float)
        yield np.exp(rng.normal(size=n) * 30)
        yield rng.choice([0.0, -0.0, 1.0, np.inf, -np.inf, np.nan, 5e-324, -5.0], n)


def test_statistics_in_blocks_are_numpys(small_blocks):
    rng = np.random.default_rng(0)
    for values in _samples(rng):
        ranks = sorted(set(rng.integers(0, values.size, size=4).tolist()))
        got = stats.order_statistics(stats._values(values), values.size, ranks)
        np.testing.assert_array_equal([got[r] for r in ranks], np.sort(values)[ranks])
        finite = values[np.isfinite(values)]
        d = mc.describe(values)
        assert d["n_nonfinite"] == values.size - finite.size
        if finite.size:
            assert [d["p50"], d["p95"], d["p99"]] == np.percentile(finite, [50, 95, 99]).tolist()
            assert (d["min"], d["max"]) == (finite.min(), finite.max())
            np.testing.assert_allclose(d["cvar"], cvar(finite), rtol=1e-14)
            np.testing.assert_allclose(d["mean"], finite.mean(), rtol=1e-14)
        for q in (0.0, 0.3, 0.95, 1.0):
            with np.errstate(invalid="ignore"):
                expected = np.quantile(values, q)
            if np.isnan(expected) and not np.isnan(values).any():
                # NumPy's inf − inf beside an infinite order statistic: that infinity instead
                h = (values.size - 1) * q
                a, b = np.sort(values)[[math.floor(h), math.ceil(h)]]
                expected = np.nan if (a, b) == (-np.inf, np.inf) else a if a == -np.inf else b
            np.testing.assert_array_equal(mc.quantile_ci(values, q)[0], expected)


def test_metrics_npz_is_written_in_blocks_and_loads_as_np_savez(
    tmp_path, monkeypatch, small_blocks
):
    n = 23
    column = mapped.scratch(n, np.float64, tmp_path)
    for start in range(0, n, 4):
        mapped.put(column, start, np.arange(start, min(start + 4, n)) / 7)
    flags = np.arange(n) % 3 == 0
    arrays = {"success": flags, "rms_error": mapped.read_only(column)}
    files.save_npz(tmp_path / "metrics.npz", index=range(n), **arrays)
    np.savez(tmp_path / "reference.npz", index=np.arange(n), **arrays)
    with np.load(tmp_path / "metrics.npz") as new, np.load(tmp_path / "reference.npz") as old:
        assert new.files == old.files == ["index", "success", "rms_error"]
        for k in old.files:
            assert new[k].dtype == old[k].dtype
            np.testing.assert_array_equal(new[k], old[k])
    before = (tmp_path / "metrics.npz").read_bytes()
    read, calls = mapped.read, []

    def failing(*args):  # the disk goes away half-way through the last entry
        calls.append(args)
        if len(calls) == 8:
            raise OSError("disk gone")
        return read(*args)

    monkeypatch.setattr(mapped, "read", failing)
    with pytest.raises(OSError, match="could not write .*metrics.npz: disk gone"):
        files.save_npz(tmp_path / "metrics.npz", index=range(n), **arrays)
    assert len(calls) == 8 and (tmp_path / "metrics.npz").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.npz", "reference.npz"]
    with pytest.raises(ValueError, match="writes 1-D arrays; q has shape"):
        files.save_npz(tmp_path / "metrics.npz", q=np.zeros((n, 3)))


def test_a_store_without_the_space_is_refused_before_the_study_runs(tmp_path, monkeypatch):
    study = mc.Study(SETUP, SPEC, 10**9, 0, CRIT, 8192, None, store=tmp_path)  # not in memory
    monkeypatch.setattr(
        "diffwmr.validation.shutil.disk_usage", lambda path: SimpleNamespace(free=0)
    )
    calls = _count_calls(monkeypatch, study)
    with pytest.raises(ValueError, match="needs about 68.9 GiB of disk in .*; it has 0 GiB"):
        study()
    assert calls == []


# A tiny set-up (2 steps) so that millions of scenarios take seconds: the CLI's path (results
# on disk, checkpoint, summary, metrics.npz), one fresh process per number of scenarios
MEMORY = textwrap.dedent(
    """
    import resource, sys
    from diffwmr import montecarlo as mc
    from diffwmr_cli import main
    from tests.test_montecarlo import CRIT, SETUP, SPEC
    make = mc.study_from_config
    tiny = dict(setup=SETUP._replace(steps=2), spec=SPEC,
                criteria=CRIT._replace(tolerance=0.1, settle_time=0.0, heading_tolerance=None))
    mc.study_from_config = lambda *a: make(*a)._replace(**tiny)
    config, out, n = sys.argv[1:]
    assert main(["montecarlo", "--config", config, "--n", n, "--out", out, "--no-plots",
                 "--no-progress"]) == 0
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    """
)


def _peaks(tmp_path, chunk, *sizes):
    """Peak RSS (MiB) of a fresh process running the CLI's study of each of ``sizes`` (side by
    side) in chunks of ``chunk`` — enough chunks each for the runtime's pools to have grown
    to their size."""
    config = tmp_path / "study.toml"
    config.write_text(f"[study]\nchunk_size = {chunk}\nseed = 1\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT), DIFFWMR_XLA_FLAGS="0", JAX_PLATFORMS="cpu")
    runs = [
        subprocess.Popen(
            [sys.executable, "-c", MEMORY, str(config), str(tmp_path / str(n)), str(n)],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for n in sizes
    ]
    peaks = []
    for n, run in zip(sizes, runs):
        stdout, stderr = run.communicate(timeout=1200)
        assert run.returncode == 0, stderr[-3000:]
        peaks.append(float(stdout.strip().splitlines()[-1]))
        summary = json.loads((tmp_path / str(n) / "summary.json").read_text())
        assert summary["n_scenarios"] == n and 0 < summary["success_rate"] < 1
        with np.load(tmp_path / str(n) / "metrics.npz") as data:
            assert data["index"][-1] == n - 1 and data["success"].mean() == summary["success_rate"]
    return peaks


def test_host_memory_does_not_grow_with_the_number_of_scenarios(tmp_path):
    small, large = _peaks(tmp_path, 10_000, 100_000, 400_000)
    # in memory, 0.3 million more scenarios would take 14 MiB more (50 B each)
    assert large - small < 8, (small, large)


@pytest.mark.slow
def test_host_memory_stays_flat_up_to_twenty_million_scenarios(tmp_path):
    small, large = _peaks(tmp_path, 10_000, 2_000_000, 20_000_000)
    assert large - small < 8, (small, large)  # in memory: 858 MiB more
