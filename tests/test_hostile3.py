"""The third hostile trial (issue 31): comparisons keyed by what a gain set is, fingerprints
that see everything, every writer atomic and locked, every count and size bounded, join
failures and bad files reported in one line naming what failed. Each test failed before its
fix; none runs a study longer than a few dozen scenarios of 40 steps."""

import contextlib
import errno
import json
import os
import shutil
import signal
import socket
import threading
import time
import types
import zipfile

import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr import book, distributed, files, identified, mapped, scenarios
from diffwmr import montecarlo as mc
from diffwmr.identify import demo, logs, report
from diffwmr.metrics import Criteria
from diffwmr.montecarlo import resume
from diffwmr.scenarios import ScenarioSpec
from tests.cli_run import one_line_error
from tests.cli_run import run as run_cli
from tuning.parametrize import parametrize

SETUP = book.example("3.9")._replace(steps=40)
CRIT = Criteria(tolerance=0.05, settle_time=1.0, bound=2.0)
STUDY = "[study]\nn_scenarios = 6\nchunk_size = 8\n[criteria]\nsettle_time = 1.0\n"


@pytest.fixture
def short_studies(monkeypatch):
    """Monte Carlo CLI studies of 40 steps (whatever set-up the config or result names)."""
    make = mc.study_from_config

    def short(*args, **kwargs):
        study = make(*args, **kwargs)
        return study._replace(setup=study.setup._replace(steps=40))

    monkeypatch.setattr(mc, "study_from_config", short)


def _result_json(path, controller="linear_tracking", example="3.9", gains=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        json.dumps({"controller": controller, "example": example, "gains": gains or {"g": 40.0}})
    )
    return str(path)


def _study(tmp_path, *flags):
    config = tmp_path / "mc.toml"
    config.write_text(STUDY)
    out = tmp_path / "out"
    code, stdout, err = run_cli(
        [
            "montecarlo",
            "--config",
            str(config),
            "--out",
            str(out),
            "--no-plots",
            "--no-progress",
            *flags,
        ]
    )
    assert code == 0, err
    return out, stdout


# --- 1. comparisons keyed by what a gain set is ------------------------------------------


def test_two_gain_sets_in_folders_of_one_name_are_both_studied_and_compared(
    tmp_path, short_studies
):
    a = _result_json(tmp_path / "runs1" / "mine" / "result.json", gains={"g": 40.0})
    b = _result_json(tmp_path / "runs2" / "mine" / "result.json", gains={"g": 80.0})
    out, stdout = _study(tmp_path, "--gains", a, "--gains", b)
    first, second = (json.loads((out / f).read_text()) for f in ("summary.json", "summary_2.json"))
    assert (first["gains"]["g"], second["gains"]["g"]) == (40.0, 80.0)
    comparison = json.loads((out / "comparison.json").read_text())
    assert comparison["label_a"] != comparison["label_b"]
    assert a in comparison["label_a"] and b in comparison["label_b"]


def test_compare_labels_the_book_gains_by_what_they_are_not_by_a_folder_name(
    tmp_path, short_studies
):
    tuned = _result_json(tmp_path / "book gains" / "result.json", gains={"g": 80.0})
    out, stdout = _study(tmp_path, "--gains", tuned, "--compare")
    book_summary, tuned_summary = (
        json.loads((out / f).read_text()) for f in ("summary.json", "summary_2.json")
    )
    assert book_summary["gains_from"] == "book gains"
    assert book_summary["gains"]["g"] == SETUP.gains.g
    assert (
        tuned_summary["gains_from"].startswith("tuned gains")
        and tuned_summary["gains"]["g"] == 80.0
    )
    lines = [line for line in stdout.splitlines() if line.startswith("book gains:")]
    assert len(lines) == 1  # the tuned gains' line is not printed as the book's


# --- issue 30: the law follows its gains; significance in words ---------------------------


def test_a_result_is_studied_with_the_law_and_set_up_it_was_tuned_for(tmp_path, short_studies):
    gains = _result_json(
        tmp_path / "r" / "result.json", controller="nonlinear_tracking", gains={"g": 20.0}
    )
    out, _ = _study(tmp_path, "--gains", gains)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controller"] == "nonlinear_tracking" and summary["gains"]["g"] == 20.0
    # told otherwise: the given law, and a result of another law is refused
    one_line_error(
        [
            "montecarlo",
            "--config",
            str(tmp_path / "mc.toml"),
            "--controller",
            "linear_tracking",
            "--gains",
            gains,
            "--out",
            str(tmp_path / "o2"),
        ],
        "holds gains of controller 'nonlinear_tracking'",
    )


def test_a_comparison_whose_interval_spans_zero_says_not_significant():
    from diffwmr_cli.commands.montecarlo import describe_comparison

    side = {
        "p95_max_error": 0.1,
        "p95_late_error": 0.03,
        "p95_late_error_ci": [0.02, 0.04],
        "n_diverged": 0,
        "n_reversed": 0,
        "success_rate": 0.5,
        "p95_max_error_ci": [0.09, 0.11],
    }
    comparison = {
        "a": side,
        "b": side,
        "confidence": 0.95,
        "success": {"mean": 0.01, "ci": [-0.02, 0.04], "n_pairs": 100},
    }
    assert "not significant" in describe_comparison(comparison, "A", "B")
    comparison["success"] = {"mean": 0.05, "ci": [0.02, 0.08], "n_pairs": 100}
    assert "not significant" not in describe_comparison(comparison, "A", "B")
    assert "significant" in describe_comparison(comparison, "A", "B")


# --- 2. a wheel-radius mismatch of an identified plant -----------------------------------


MODEL = {
    "model": "diff_drive",
    "params": {"r_right": 0.0302, "r_left": 0.0299, "L": 0.205, "tau": 0.0, "delay": 0},
    "std": {},
    "nominal": {"L": 0.2, "r": 0.03},
}


def test_a_radius_mismatch_perturbs_both_wheels_of_an_identified_plant():
    plant = identified.apply(SETUP, identified.from_dict(MODEL))
    spec = ScenarioSpec(mismatch={"L": 0.0, "r": 0.3})
    ratios = []
    for i in range(4):
        model = scenarios.sample_one(spec, plant, 0, i).model.plant
        ratios.append((float(model.r_right) / 0.0302, float(model.r_left) / 0.0299))
    ratios = np.asarray(ratios)
    np.testing.assert_allclose(ratios[:, 0], ratios[:, 1], rtol=1e-12)  # one common radius
    assert np.all(np.abs(ratios - 1) <= 0.3) and np.ptp(ratios[:, 0]) > 0.05


# --- 3. a checkpoint's fingerprint sees everything ---------------------------------------


def test_the_fingerprint_sees_the_reference_options_and_factory_options():
    from diffwmr.controllers import make
    from diffwmr.references import FigureEight

    def digest(setup):
        study = mc.Study(setup, None, 8, 0, CRIT, 8, None)
        return resume.fingerprint(study, study.gains(), None)

    base = digest(SETUP)
    assert base == digest(book.example("3.9")._replace(steps=40))  # built again: the same
    assert digest(SETUP._replace(reference=FigureEight(ax=1.9))) != base
    assert digest(SETUP._replace(options={**SETUP.options, "integrator": "euler"})) != base
    law = book.example("3.8")._replace(steps=40)
    one = law._replace(controller=make("feedback_linearization", dt=0.033, v_min=1e-3))
    two = law._replace(controller=make("feedback_linearization", dt=0.033, v_min=1e-2))
    assert digest(one) != digest(two)


def test_a_library_resume_with_another_reference_is_refused(tmp_path):
    from diffwmr.references import FigureEight

    mc.run(SETUP, n=8, criteria=CRIT, checkpoint=tmp_path / "c")
    other = SETUP._replace(reference=FigureEight(ax=1.9))
    with pytest.raises(ValueError, match="holds another study"):
        mc.run(other, n=8, criteria=CRIT, checkpoint=tmp_path / "c")


# --- 5, 10, 12, 13: logs ------------------------------------------------------------------


CSV = "t,x,y,phi,v,omega\n" + "".join(f"{k / 10},{k / 100},0,0,0.1,0\n" for k in range(8))


def _log(tmp_path, text, name="run.csv"):
    path = tmp_path / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def test_a_duplicate_csv_column_is_refused(tmp_path):
    path = _log(tmp_path, CSV.replace("omega\n", "omega,x\n").replace(",0\n", ",0,99\n"))
    with pytest.raises(ValueError, match="run.csv: column x appears twice"):
        logs.read_file(path)


@pytest.mark.parametrize(
    "content, match",
    [
        (b"t,x,y,phi,v,omega\n0,0,0,\xff\xfe,0,0\n", "run.csv: is not UTF-8 text (line 2)"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "run.csv: is not a text file"),
        (
            CSV.replace("0.2,0.02,0,0,0.1,0\n", "0.2,0.02,0,0\n"),
            "run.csv: line 4 has 4 values for the 6 columns",
        ),
        (
            CSV.replace("0.3,0.03,0,0,0.1,0\n", "0.3,0.03,0,nan,0.1,0\n"),
            "run.csv: column phi has NaN or infinite values (first at line 5)",
        ),
        (
            CSV.replace("0.3,0.03,0,0,0.1,0\n", "0.3,0.03,0,a,0.1,0\n"),
            "run.csv: line 5, column phi: 'a' is not a number",
        ),
        (CSV.replace("0.4,", "0.3,"), "run.csv: t must increase strictly (line 6)"),
    ],
)
def test_bad_csv_logs_name_the_file_line_and_column(tmp_path, content, match):
    with pytest.raises(ValueError) as err:
        logs.read_file(_log(tmp_path, content))
    assert match in str(err.value)


def _npz(tmp_path, name="run.npz", **columns):
    base = {k: np.arange(8.0) * s for k, s in dict(t=0.1, x=0.01, y=0, phi=0, v=0, omega=0).items()}
    base = {k: v for k, v in {**base, **columns}.items() if v is not None}
    path = tmp_path / name
    np.savez(path, **base)
    return path


def test_npz_logs_name_the_file_and_the_column(tmp_path):
    assert logs.read_file(_npz(tmp_path, note=np.array("robot 7"))).t.shape == (8,)  # ignored
    cases = [
        (dict(x=np.arange(7.0)), "run.npz: column x has 7 values; t has 8"),
        (dict(y=np.zeros((8, 2))), "run.npz: column y has shape (8, 2); a column is 1-D"),
        (dict(phi=np.array(["a"] * 8)), "run.npz: column phi holds <U1 values, not numbers"),
    ]
    for columns, match in cases:
        with pytest.raises(ValueError) as err:
            logs.read_file(_npz(tmp_path, **columns))
        assert match in str(err.value)
    path = tmp_path / "obj.npz"
    with zipfile.ZipFile(path, "w") as archive:
        for name in ("t", "x", "y", "v", "omega"):
            with archive.open(f"{name}.npy", "w") as f:
                np.lib.format.write_array(f, np.arange(8.0))
        with archive.open("phi.npy", "w") as f:
            np.lib.format.write_array(f, np.array([None] * 8, object), allow_pickle=True)
    with pytest.raises(ValueError, match="obj.npz: column phi holds object values"):
        logs.read_file(path)
    with pytest.raises(ValueError, match="fake.npz: is not an NPZ"):
        logs.read_file(_log(tmp_path, CSV, "fake.npz"))


def test_oversized_logs_are_refused_before_they_are_read(tmp_path):
    rows = "0,0,0,0,0,0\n" * (logs.MAX_SAMPLES + 1)
    tic = time.perf_counter()
    with pytest.raises(ValueError, match=f"more than {logs.MAX_SAMPLES} samples"):
        logs.read_file(_log(tmp_path, "t,x,y,phi,v,omega\n" + rows))
    assert time.perf_counter() - tic < 10
    # a zip bomb: a small file that would inflate beyond a log's largest size
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as archive:
        with archive.open("t.npy", "w") as f:
            np.lib.format.write_array(f, np.zeros(2 * logs.MAX_SAMPLES))
    assert bomb.stat().st_size < 100_000
    with pytest.raises(ValueError, match="bomb.npz: entry 't.npy' would unpack to"):
        logs.read_file(bomb)
    # a header that claims 10^12 values
    liar = tmp_path / "liar.npz"
    with zipfile.ZipFile(liar, "w") as archive:
        with archive.open("t.npy", "w") as f:
            np.lib.format.write_array_header_1_0(
                f, {"descr": "<f8", "fortran_order": False, "shape": (10**12,)}
            )
            f.write(b"\x00" * 64)
    with pytest.raises(ValueError, match="liar.npz: column t claims 1000000000000 values"):
        logs.read_file(liar)


def test_a_fifo_is_never_opened(tmp_path):
    fifo = tmp_path / "run.csv"
    os.mkfifo(fifo)
    with _alarm(10), pytest.raises(ValueError, match="run.csv: is not a regular file"):
        logs.read_file(fifo)


@contextlib.contextmanager
def _alarm(seconds):
    def fail(*_):
        raise TimeoutError("hung")

    old = signal.signal(signal.SIGALRM, fail)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


# --- 12. deeply nested JSON ------------------------------------------------------------------


DEEP = "[" * 100_000 + "]" * 100_000


def test_deeply_nested_json_gives_one_line(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text(DEEP)
    one_line_error(
        ["montecarlo", "--preset", "quick", "--model", str(deep), "--out", str(tmp_path / "a")],
        "deep.json: nested too deeply",
    )
    one_line_error(
        ["montecarlo", "--preset", "quick", "--gains", str(deep), "--out", str(tmp_path / "b")],
        "deep.json: nested too deeply",
    )
    one_line_error(
        ["tune", "--preset", "quick", "--model", str(deep), "--out", str(tmp_path / "c")],
        "deep.json: nested too deeply",
    )
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "config.json").write_text(DEEP)
    one_line_error(["tune", "--resume", "--out", str(tmp_path / "d")], "nested too deeply")


# --- 7. writers: atomic, locked, checked first ----------------------------------------------


def _victim(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    return victim


def _fake_fit():
    return types.SimpleNamespace(
        model="diff_drive",
        nominal=identified.nominal_model("diff_drive", {}),
        free=("L",),
        params={"r_right": 0.03, "r_left": 0.03, "L": 0.2, "tau": 0.0, "delay": 0},
        std={"L": 1e-3},
        q0=np.zeros((1, 3)),
        q0_std=np.zeros((1, 3)),
        predicted=np.zeros((1, 8, 3)),
        rms_position=1e-3,
        rms_heading=1e-3,
        rms_per_log=[(1e-3, 1e-3)],
        sigma=(1e-3, 1e-3),
        delay_cost={0: 1.0},
        lag="continuous",
        std_laplace={"L": 1e-3},
        std_hac={"L": 1e-3},
        hac_bandwidth=1,
        tests={},
        log_noise=(1e-3, 1e-3),
        warnings=(),
        failures=(),
    )


def test_identify_writes_through_no_link(tmp_path):
    victim = _victim(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    for name in ("model.json", "fit.png"):
        (out / name).symlink_to(victim)
    log = logs.read_file(_log(tmp_path, CSV))
    report.write(_fake_fit(), [log], str(out))
    assert victim.read_text() == "precious"
    assert json.loads((out / "model.json").read_text())["model"] == "diff_drive"
    assert (out / "fit.png").read_bytes().startswith(b"\x89PNG")


def test_identify_demo_logs_write_through_no_link(tmp_path):
    victim = _victim(tmp_path)
    (tmp_path / "logs").mkdir()
    for name in ("square_cw.csv", "figure_eight.npz"):
        (tmp_path / "logs" / name).symlink_to(victim)
    paths, _ = demo.demo_logs(str(tmp_path))
    assert victim.read_text() == "precious"
    assert not any(os.path.islink(p) for p in paths)


def test_identify_checks_its_out_before_any_work(tmp_path, monkeypatch):
    from diffwmr.identify import fitting as identify

    monkeypatch.setattr(identify, "read_log", lambda *a, **k: pytest.fail("read a log"))
    monkeypatch.setattr(demo, "demo_logs", lambda *a, **k: pytest.fail("simulated"))
    log = str(_log(tmp_path, CSV))
    out = tmp_path / "out"
    out.mkdir()
    (out / "model.json").write_text("{}")
    one_line_error(["identify", "--log", log, "--out", str(out)], "holds another run's files")
    one_line_error(["identify", "--demo", "--out", str(out)], "holds another run's files")
    (out / "model.json").unlink()
    with files.lock(out):
        one_line_error(["identify", "--log", log, "--out", str(out)], "in use by another run")
    one_line_error(
        ["identify", "--log", log, "--out", str(tmp_path / "run.csv")], "is a file, not a directory"
    )
    one_line_error(
        ["identify", "--log", log, "--out", str(out), "--max-delay", "100000"],
        "--max-delay must be",
    )


def test_example_writes_through_no_link(tmp_path):
    victim = _victim(tmp_path)
    for suffix in ("npz", "png"):
        (tmp_path / f"example_3.4.{suffix}").symlink_to(victim)
    code, _, err = run_cli(["example", "3.4", "--out", str(tmp_path)])
    assert code == 0, err
    assert victim.read_text() == "precious"
    with np.load(tmp_path / "example_3.4.npz") as data:
        assert data["q"].shape[1] == 3


# --- 8. a full disk is an error, not a signal --------------------------------------------------


def test_mapped_results_are_preallocated_so_a_full_disk_is_an_error(tmp_path, monkeypatch):
    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    with pytest.raises(OSError, match=f"could not reserve .* in {tmp_path}"):
        mapped.scratch(1000, np.float64, tmp_path)


def test_the_disk_estimate_counts_checkpoint_and_metrics(tmp_path, monkeypatch):
    n = 1000
    free = n * mc.study.BYTES_PER_SCENARIO * 2  # the results twice: not the checkpoint too
    usage = types.SimpleNamespace(total=10 * free, used=0, free=free)
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage)
    need = mc.study.disk_need(n, 8)
    assert need >= n * (3 * mc.study.BYTES_PER_SCENARIO + 8)  # results, checkpoint, metrics
    one_line_error(
        ["montecarlo", "--preset", "quick", "--n", str(n), "--out", str(tmp_path / "o")], "of disk"
    )


# --- 10. bounds ----------------------------------------------------------------------------


def test_an_actuator_delay_beyond_the_run_is_refused():
    import diffwmr as dw

    long = SETUP._replace(options={**SETUP.options, "actuator": dw.Actuator(delay=3000)})
    with pytest.raises(ValueError, match="delay of 3000 steps .* the 40 steps of the run"):
        mc.Study(long, None, 8, 0, CRIT, 8, None)
    huge = ScenarioSpec(actuator=dw.Actuator(delay=10**12))
    with pytest.raises(ValueError, match="delay of 1000000000000 steps"):
        mc.Study(SETUP, huge, 8, 0, CRIT, 8, None)


def test_a_huge_chunk_is_refused_before_anything_is_allocated(tmp_path):
    with pytest.raises(ValueError, match="chunk_size must be an integer in"):
        mc.Study(SETUP, None, 2 * 10**7, 0, CRIT, 2 * 10**7, None, store=tmp_path)


def test_a_fifo_planted_as_a_chunk_file_is_refused_not_waited_on(tmp_path):
    mc.run(SETUP, n=8, criteria=CRIT, chunk_size=4, checkpoint=tmp_path / "c")
    chunk = tmp_path / "c" / "chunk_00000001.npz"
    chunk.unlink()
    os.mkfifo(chunk)
    with (
        _alarm(20),
        pytest.raises(ValueError, match="chunk_00000001.npz is corrupt .*not a regular file"),
    ):
        mc.run(SETUP, n=8, criteria=CRIT, chunk_size=4, checkpoint=tmp_path / "c")


# --- 11. joining several processes -----------------------------------------------------------


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_join_failures_say_what_failed_in_one_line():
    port = _free_port()
    with pytest.raises(ValueError, match="cannot resolve the coordinator host 'no-such-host.in"):
        distributed.handshake("no-such-host.invalid:1234", 2, 1, 1)
    with pytest.raises(ValueError, match=f"no coordinator answered at 127.0.0.1:{port} within 1 s"):
        distributed.handshake(f"127.0.0.1:{port}", 2, 1, 1)
    with pytest.raises(ValueError, match=r"1 of 2 processes joined .* 1 s; missing ids \[1\]"):
        distributed.handshake(f"127.0.0.1:{port}", 2, 0, 1)


def test_two_processes_claiming_one_id_are_named():
    port = _free_port()
    errors = {}

    def run(name, rank, delay=0.0):
        time.sleep(delay)
        try:
            distributed.handshake(f"127.0.0.1:{port}", 3, rank, 5)
        except ValueError as err:
            errors[name] = str(err)

    threads = [
        threading.Thread(target=run, args=("coordinator", 0)),
        threading.Thread(target=run, args=("zero", 0, 0.5)),
        threading.Thread(target=run, args=("one", 1, 0.3)),
        threading.Thread(target=run, args=("other one", 1, 0.6)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(15)
    assert "is in use" in errors["zero"] and "process 0" in errors["zero"]
    assert "process id 1 joined twice" in errors["coordinator"]
    assert "process id 1 joined twice" in errors["one"] + errors["other one"]


def test_a_successful_handshake_leaves_the_port_free_for_the_coordinator():
    port = _free_port()
    done = []
    threads = [
        threading.Thread(
            target=lambda r=r: done.append(distributed.handshake(f"127.0.0.1:{port}", 2, r, 5))
        )
        for r in (0, 1)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert len(done) == 2
    with socket.socket() as s:  # free at once, even without SO_REUSEADDR
        s.bind(("0.0.0.0", port))


# --- 14. result.json gains with their precision's digits --------------------------------------


def test_reported_gains_keep_their_precision_digits():
    from diffwmr.controllers.tracking import TrackingGains

    template = TrackingGains(zeta=jnp.float32(0.9), g=jnp.float32(60.0))
    param = parametrize(template, {"zeta": (0.1, 2.0)})
    assert '"zeta": 0.9' in files.dumps(param.free_values(template))


def test_a_fifo_planted_as_a_tuning_checkpoint_is_refused(tmp_path):
    from tuning import checkpoint

    os.mkfifo(tmp_path / "checkpoint.npz")
    with _alarm(10), pytest.raises(ValueError, match="is corrupt .*not a regular file"):
        checkpoint.load(tmp_path / "checkpoint.npz", "digest")


def test_a_lone_process_0_exits_2_with_one_line(tmp_path):
    port = _free_port()
    one_line_error(
        [
            "montecarlo",
            "--preset",
            "quick",
            "--out",
            str(tmp_path),
            "--coordinator",
            f"127.0.0.1:{port}",
            "--num-processes",
            "3",
            "--process-id",
            "0",
            "--distributed-timeout",
            "1",
        ],
        f"1 of 3 processes joined 127.0.0.1:{port} within 1 s; missing ids [1, 2]",
    )


def test_one_result_given_twice_is_studied_twice_under_two_labels(tmp_path, short_studies):
    a = _result_json(tmp_path / "r" / "result.json")
    out, _ = _study(tmp_path, "--gains", a, "--gains", a)
    comparison = json.loads((out / "comparison.json").read_text())
    assert (comparison["label_a"], comparison["label_b"]) == (
        f"tuned gains A ({a})",
        f"tuned gains B ({a})",
    )
    assert comparison["success"]["mean"] == 0.0


def test_a_result_brings_its_laws_factory_options(tmp_path, short_studies):
    path = tmp_path / "r" / "result.json"
    path.parent.mkdir()
    path.write_text(
        json.dumps(
            {
                "controller": "nonlinear_tracking",
                "example": "3.10",
                "gains": {"Kx": 2.5},
                "config": {"controller_options": {"schedule": "constant"}},
            }
        )
    )
    out, _ = _study(tmp_path, "--gains", str(path))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["setup"] == "3.10" and set(summary["gains"]) == {"Kx", "Ky", "Kphi"}
    assert summary["gains"]["Kx"] == 2.5


def test_simulate_refuses_an_actuator_delay_beyond_the_run_at_once():
    import diffwmr as dw

    tic = time.perf_counter()
    with pytest.raises(ValueError, match="actuator: an actuator delay of 3000 steps is longer"):
        SETUP.run(actuator=dw.Actuator(delay=3000))
    with pytest.raises(ValueError, match="delay of 1000000000000 steps"):
        SETUP.run(actuator=dw.Actuator(delay=dw.actuators.Delay(0, 10**12)))
    assert time.perf_counter() - tic < 5
