"""Resumable Monte Carlo studies: a study stopped at any moment and resumed ends bit for bit
as an uninterrupted one; checkpoints of other studies and corrupt ones are refused; the CLI's
--resume, Ctrl-C, --force, file order and the results directory's lock."""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from diffwmr_cli import main

from diffwmr import files
from diffwmr import montecarlo as mc
from diffwmr.montecarlo import resume
from tests.test_montecarlo import CRIT, SETUP, SPEC, _same

N, SEED, CHUNK = 37, 5, 8  # five chunks: 8, 8, 8, 8, 5
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def study():
    return mc.Study(SETUP, SPEC, N, SEED, CRIT, CHUNK, None)


@pytest.fixture(scope="module")
def whole(study):
    return study()


class Stop(Exception):
    pass


def _count_calls(monkeypatch, study, fail_at=None):
    """Count the chunks ``study`` simulates; raise Stop at call ``fail_at`` (1-based)."""
    calls = []
    fn = study.fn

    def counted(*args):
        calls.append(args[-1])  # (gains, spreads, seed, start)
        if len(calls) == fail_at:
            raise Stop
        return fn(*args)

    monkeypatch.setattr(study, "fn", counted)
    return calls


def _fail_on_save(monkeypatch, index, after=False, error=Stop):
    save = resume.Checkpoint.save

    def failing(self, k, values):
        if k == index and not after:
            raise error
        save(self, k, values)
        if k == index:
            raise error

    monkeypatch.setattr(resume.Checkpoint, "save", failing)


def _fail_on_rename(monkeypatch, name):
    replace = os.replace

    def failing(src, dst):
        if Path(dst).name == name:
            raise Stop  # as a kill: the written temporary file is never renamed
        replace(src, dst)

    monkeypatch.setattr(files.os, "replace", failing)


@pytest.mark.parametrize(
    "moment, saved",
    [
        ("during chunk 2", [0]),
        ("between write and rename of chunk 2", [0, 1]),
        ("after the last chunk", [0, 1, 2, 3, 4]),
    ],
)
def test_a_study_stopped_at_any_moment_resumes_bit_for_bit(
    study, whole, tmp_path, monkeypatch, moment, saved
):
    ckpt = tmp_path / "checkpoint"
    with monkeypatch.context() as m:
        if moment.startswith("during"):
            _count_calls(m, study, fail_at=3)
        elif moment.startswith("between"):
            _fail_on_rename(m, "chunk_00000002.npz")
        else:
            _fail_on_save(m, 4, after=True)
        with pytest.raises(Stop):
            study(checkpoint=ckpt)
    assert sorted(p.name for p in ckpt.glob("chunk_*")) == [f"chunk_{k:08d}.npz" for k in saved]
    # what a SIGKILL between the write and the rename leaves: a full temporary file
    stale = ckpt / ".chunk_00000002.npz.x1y2.tmp"
    stale.write_bytes((ckpt / "chunk_00000000.npz").read_bytes())
    calls = _count_calls(monkeypatch, study)
    resumed = study(checkpoint=ckpt)
    assert calls == [k * CHUNK for k in range(5) if k not in saved]  # only the missing chunks
    _same(resumed, whole)
    assert resumed.summary() == whole.summary()
    assert not stale.exists()


def test_checkpoints_of_other_studies_or_corrupt_ones_are_refused_untouched(study, tmp_path):
    ckpt = tmp_path / "checkpoint"
    study(checkpoint=ckpt)

    def refused(match, other=study, gains=None):
        before = {p.name: p.read_bytes() for p in ckpt.iterdir()}
        with pytest.raises(ValueError, match=match):
            other(gains, checkpoint=ckpt)
        assert {p.name: p.read_bytes() for p in ckpt.iterdir()} == before  # never restarted

    refused("holds another study", mc.Study(SETUP, SPEC, N, SEED + 1, CRIT, CHUNK, None))
    refused("holds another study", mc.Study(SETUP, SPEC, N, SEED, CRIT, CHUNK + 2, None))
    refused("holds another study", gains=SETUP.gains._replace(g=SETUP.gains.g * 2))
    chunk1, chunk3 = ckpt / "chunk_00000001.npz", ckpt / "chunk_00000003.npz"
    good1 = chunk1.read_bytes()
    chunk1.write_bytes(good1[: len(good1) // 2])  # truncated
    refused(r"chunk_00000001.npz is corrupt")
    chunk1.write_bytes(b"garbage")
    refused(r"chunk_00000001.npz is corrupt \(BadZipFile")
    chunk1.write_bytes(chunk3.read_bytes())  # another chunk's file under this name
    refused(r"is not chunk 1 of this study")
    chunk1.write_bytes(good1)
    (ckpt / "chunk_00000009.npz").write_bytes(good1)
    refused("chunk 9 of a study of 5")
    (ckpt / "chunk_00000009.npz").unlink()
    study_json = ckpt / "study.json"
    meta = json.loads(study_json.read_text())
    study_json.write_text(json.dumps(meta | {"format": 99}))
    refused("has format 99")
    study_json.write_text("{")
    refused("study.json is corrupt")


def test_in_one_process_the_broadcast_is_the_load(study, tmp_path):
    digest = resume.fingerprint(study, study.gains(), None)
    assert digest != resume.fingerprint(study, study.gains(), {"config": 1})
    store = resume.Checkpoint(tmp_path, digest, N, study.chunk)
    arrays = study._columns()
    done = resume.load_everywhere(store, arrays)
    assert done.shape == (5,) and not done.any() and np.isnan(arrays["rms_error"]).all()


# ---- the results directory's lock


def test_a_live_lock_is_refused_and_a_stale_one_taken_over(tmp_path):
    with files.lock(tmp_path) as path:
        assert json.loads(path.read_text()) == {"pid": os.getpid(), "host": os.uname().nodename}
        with pytest.raises(OSError, match=rf"in use by another run \(PID {os.getpid()} on"):
            with files.lock(tmp_path):
                pass
    assert not path.exists()
    # a holder killed by SIGKILL leaves its file: the kernel has dropped its flock
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from diffwmr.files import lock\n"
            f"with lock({str(tmp_path)!r}): print('held', flush=True); time.sleep(60)",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OSError, match=rf"PID {holder.pid} on"):
            with files.lock(tmp_path):
                pass
    finally:
        holder.kill()
        holder.wait(timeout=30)
    assert json.loads(path.read_text())["pid"] == holder.pid  # stale
    with files.lock(tmp_path):
        assert json.loads(path.read_text())["pid"] == os.getpid()


# ---- the command line


@pytest.fixture(scope="module")
def cli_study(tmp_path_factory):
    """``run(out, *flags)``: ``diffwmr montecarlo`` of the short study (five chunks), and
    the directory of its uninterrupted run."""
    tmp = tmp_path_factory.mktemp("cli")
    config = tmp / "study.toml"
    config.write_text(f"[study]\nn_scenarios = {N}\nseed = {SEED}\nchunk_size = {CHUNK}\n")
    make = mc.study_from_config

    def run(out, *flags, plots=False):
        return main(
            [
                "montecarlo",
                "--config",
                str(config),
                "--out",
                str(out),
                "--no-progress",
                *([] if plots else ["--no-plots"]),
                *flags,
            ]
        )

    with pytest.MonkeyPatch.context() as m:
        m.setattr(
            mc,
            "study_from_config",
            lambda *a: make(*a)._replace(setup=SETUP, spec=SPEC, criteria=CRIT),
        )
        assert run(tmp / "whole") == 0
        yield run, tmp / "whole"


def _outputs(out):
    summary = json.loads((out / "summary.json").read_text())
    del summary["seconds"]
    with np.load(out / "metrics.npz") as data:
        return summary, {k: data[k] for k in data.files}


def _assert_same_outputs(a, b):
    (summary_a, metrics_a), (summary_b, metrics_b) = _outputs(a), _outputs(b)
    assert summary_a == summary_b
    assert metrics_a.keys() == metrics_b.keys()
    for k in metrics_a:
        np.testing.assert_array_equal(metrics_a[k], metrics_b[k])


def test_cli_ctrl_c_saves_exits_130_and_resume_ends_as_an_uninterrupted_run(
    cli_study, tmp_path, monkeypatch, capsys
):
    run, whole = cli_study
    out = tmp_path / "resumed"
    with monkeypatch.context() as m:
        _fail_on_save(m, 2, after=True, error=KeyboardInterrupt)
        with pytest.raises(SystemExit) as stop:
            run(out)
    assert stop.value.code == 130
    assert "interrupted: every finished chunk is saved" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint"]  # no summary, no metrics
    assert run(out) == 2
    assert "pass --resume to continue that run" in capsys.readouterr().err
    with files.lock(out):
        assert run(out, "--resume") == 2
    assert f"in use by another run (PID {os.getpid()}" in capsys.readouterr().err
    (out / files.LOCK).write_text('{"pid": 999999999, "host": "gone"}')  # a dead run's
    assert run(out, "--resume") == 0
    _assert_same_outputs(out, whole)
    assert not (out / files.LOCK).exists()
    assert run(out, "--resume") == 0  # a finished study resumed: the same files
    _assert_same_outputs(out, whole)


def test_cli_writes_the_summary_last_and_force_removes_it_first(
    cli_study, tmp_path, monkeypatch, capsys
):
    run, whole = cli_study
    out = tmp_path / "out"
    shutil.copytree(whole, out)
    with monkeypatch.context() as m:  # --force over a finished run, stopped in a chunk
        m.setattr(mc.Study, "__call__", lambda *a, **k: (_ for _ in ()).throw(OSError("disk")))
        assert run(out, "--force") == 2
    assert sorted(p.name for p in out.iterdir()) == []  # the old summary did not stay
    shutil.copytree(whole / "checkpoint", out / "checkpoint")
    with monkeypatch.context() as m:  # the plots fail after the metrics: no summary
        m.setattr(mc, "plot_studies", lambda *a, **k: (_ for _ in ()).throw(OSError("full")))
        assert run(out, "--resume", plots=True) == 2
    assert "full" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["checkpoint", "metrics.npz"]


# ---- real signals (fresh processes; the in-process tests above cover the same paths)

DRIVER = textwrap.dedent(
    """
    import os, signal, sys
    from pathlib import Path
    moment, out, config = sys.argv[1:]
    # Ctrl-C as a terminal gives it: under a pytest started with SIGINT ignored (a background
    # job of a non-interactive shell, as a CI script may be) this process would ignore it too
    signal.signal(signal.SIGINT, signal.default_int_handler)
    from diffwmr import files, montecarlo as mc
    from diffwmr.montecarlo import resume
    from tests.test_montecarlo import CRIT, SETUP, SPEC
    make = mc.study_from_config
    mc.study_from_config = lambda *a: make(*a)._replace(setup=SETUP, spec=SPEC, criteria=CRIT)
    kill = lambda: os.kill(os.getpid(), signal.SIGKILL)
    save, replace = resume.Checkpoint.save, os.replace
    def saving(self, k, values):
        save(self, k, values)
        if moment == "chunk" and k == 1 or moment == "last" and k == 4:
            kill()
        if moment == "interrupt" and k == 1:  # the test's SIGINT ends this wait
            import time; time.sleep(300)
    def replacing(src, dst):
        if moment == "rename" and Path(dst).name == "chunk_00000002.npz":
            kill()
        replace(src, dst)
    resume.Checkpoint.save, files.os.replace = saving, replacing
    from diffwmr_cli import main
    sys.exit(main(["montecarlo", "--config", config, "--out", out, "--no-plots",
                   "--no-progress", *(["--resume"] if moment == "resume" else [])]))
    """
)


@pytest.fixture
def driver(tmp_path):
    script, config = tmp_path / "driver.py", tmp_path / "study.toml"
    script.write_text(DRIVER)
    config.write_text(f"[study]\nn_scenarios = {N}\nseed = {SEED}\nchunk_size = {CHUNK}\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT), DIFFWMR_XLA_FLAGS="0")

    def start(moment, out):
        return subprocess.Popen(
            [sys.executable, str(script), moment, str(out), str(config)],
            cwd=ROOT,
            env=env,
            stderr=subprocess.PIPE,
            text=True,
        )

    return start


@pytest.mark.slow
def test_sigkill_at_every_moment_and_sigint_then_resume_bit_for_bit(driver, tmp_path):
    whole = tmp_path / "whole"
    assert driver("fresh", whole).wait(timeout=300) == 0
    for moment, left in (("chunk", 2), ("rename", 2), ("last", 5)):
        out = tmp_path / moment
        process = driver(moment, out)
        assert process.wait(timeout=300) == -signal.SIGKILL
        assert len(list((out / "checkpoint" / "1").glob("chunk_*.npz"))) == left
        assert not (out / "summary.json").exists() and not (out / "metrics.npz").exists()
        assert driver("resume", out).wait(timeout=300) == 0
        _assert_same_outputs(out, whole)
    out = tmp_path / "sigint"
    process = driver("interrupt", out)
    while len(list((out / "checkpoint" / "1").glob("chunk_*.npz"))) < 2:
        assert process.poll() is None, process.stderr.read()
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=300) == 130
    assert "continue with --resume" in process.stderr.read()
    assert driver("resume", out).wait(timeout=300) == 0
    _assert_same_outputs(out, whole)


def test_tune_refuses_a_directory_in_use(tmp_path, capsys):
    from diffwmr_cli import main as tune_main

    with files.lock(tmp_path):
        assert (
            tune_main(["tune", "--preset", "quick", "--out", str(tmp_path), "--no-progress"]) == 2
        )
    assert f"in use by another run (PID {os.getpid()}" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written
