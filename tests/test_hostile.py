"""The defects a hostile trial found, each pinned by a test that failed before its fix: files
that could be subverted or left half-written, checkpoints accepted with bad contents, checks
that came too late, counts without bounds, and silently accepted non-finite or complex input.
Nothing here runs a tuning or a study to its end."""

import contextlib
import errno
import io
import json
import os
import zipfile

import diffwmr_cli as cli
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book, files
from diffwmr import config as cfg
from diffwmr import montecarlo as mc
from diffwmr.metrics import Criteria
from diffwmr.references import FigureEight
from tuning import checkpoint
from tuning import config as tuning_config
from tuning import problem as tuning_problem


def _cli(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(argv)
    return code, err.getvalue()


def _one_line_error(argv, match):
    code, err = _cli(argv)
    assert code == 2 and err.count("\n") == 1, err
    assert match in err, err
    return err


# --- atomic writes ------------------------------------------------------------------------


def test_a_planted_link_at_the_old_temporary_name_is_never_written_through(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "result.json.tmp").symlink_to(victim)  # the name the old writer always used
    files.write_atomic(tmp_path / "result.json", '{"a": 1}')
    assert victim.read_text() == "precious"
    assert json.loads((tmp_path / "result.json").read_text()) == {"a": 1}


def test_a_link_at_the_target_is_replaced_not_followed(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "summary.json").symlink_to(victim)
    files.write_atomic(tmp_path / "summary.json", "{}")
    assert victim.read_text() == "precious" and not (tmp_path / "summary.json").is_symlink()


def test_writers_use_distinct_temporary_files(tmp_path, monkeypatch):
    names = []
    real = os.replace

    def spy(src, dst):
        names.append(os.path.basename(src))
        real(src, dst)

    monkeypatch.setattr(os, "replace", spy)
    files.write_atomic(tmp_path / "a.json", "1")
    files.write_atomic(tmp_path / "a.json", "2")
    assert len(set(names)) == 2 and all(n.startswith(".a.json.") for n in names)


def test_a_full_disk_names_the_file_and_leaves_no_temporary_or_empty_file(tmp_path, monkeypatch):
    real = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="could not write .*fan.png: No space left"):
        files.write_atomic(tmp_path / "fan.png", b"\x89PNG" * 1000)
    monkeypatch.setattr(os, "fsync", real)
    assert list(tmp_path.iterdir()) == []


def test_json_is_strict_and_floats_keep_their_precision_digits(tmp_path):
    text = files.dumps({"g": np.float32(0.9), "bad": float("inf"), "v": jnp.asarray([0.1, 0.2])})
    assert json.loads(text) == {"g": 0.9, "bad": None, "v": [0.1, 0.2]}
    assert "Infinity" not in text and "NaN" not in text


# --- checkpoints --------------------------------------------------------------------------

META = {
    "format": checkpoint.FORMAT,
    "config_hash": "h",
    "phase": "pso",
    "result": None,
    "history": [],
}


def _saved(tmp_path, meta=META, trees=None):
    path = tmp_path / "checkpoint.npz"
    checkpoint.save(path, meta, trees or {"pso": (np.arange(3.0),)})
    return path


def test_a_checkpoint_with_nan_values_is_refused(tmp_path):
    path = _saved(tmp_path, trees={"pso": (np.array([1.0, np.nan, 3.0]),)})
    meta, arrays = checkpoint.load(path, "h")
    with pytest.raises(ValueError, match="corrupt .*NaN"):
        checkpoint.restore(path, arrays, "pso", (np.zeros(3),))
    # +inf where a fresh state has +inf (a loss not measured yet) is fine
    path = _saved(tmp_path, trees={"pso": (np.array([np.inf]),)})
    checkpoint.restore(path, checkpoint.load(path, "h")[1], "pso", (np.array([np.inf]),))


@pytest.mark.parametrize(
    "change",
    [
        {"phase": "bogus"},
        {"result": "elsewhere"},
        {"history": "garbage"},
        {
            "history": [
                {"phase": "pso", "iteration": 7, "loss": 1.0, "validation": None, "candidate": None}
            ]
        },
        {
            "history": [
                {"phase": "pso", "iteration": 1, "loss": "x", "validation": None, "candidate": None}
            ]
        },
        {
            "history": [
                {
                    "phase": "pso",
                    "iteration": 1,
                    "loss": 0.5,
                    "validation": {"score": 0.5},
                    "candidate": ["nan"],
                }
            ]
        },
    ],
)
def test_crafted_metadata_is_refused_as_corrupt(tmp_path, change):
    path = _saved(tmp_path, {**META, **change})
    with pytest.raises(ValueError, match="is corrupt"):
        checkpoint.load(path, "h")


def test_well_formed_history_records_load(tmp_path):
    record = {
        "phase": "pso",
        "iteration": 1,
        "loss": 0.5,
        "validation": {"score": 0.5},
        "candidate": [0.1, 4.4],
    }
    path = _saved(
        tmp_path,
        {
            **META,
            "history": [record, {**record, "iteration": 2, "validation": None, "candidate": None}],
        },
    )
    assert checkpoint.load(path, "h")[0]["history"][0] == record


def test_a_garbled_checkpoint_is_reported_as_corrupt_not_foreign(tmp_path):
    path = _saved(tmp_path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 40] = os.urandom(40)
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="is corrupt"):
        checkpoint.load(path, "h")


def test_a_zip_bomb_or_a_foreign_entry_is_refused_before_decompression(tmp_path):
    path = tmp_path / "checkpoint.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("meta.npy", b"\x00" * (checkpoint.MAX_BYTES + 1))  # compresses to little
    assert path.stat().st_size < 2**20
    with pytest.raises(ValueError, match="more than"):
        checkpoint.load(path, "h")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("../../etc/evil.npy", b"x")
    with pytest.raises(ValueError, match="unexpected entry"):
        checkpoint.load(path, "h")


def test_an_interrupt_before_the_first_checkpoint_says_so(tmp_path, monkeypatch):
    from tuning import run

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run, "tune", interrupted)
    with pytest.raises(SystemExit) as exit_:
        _cli(["tune", "--preset", "quick", "--out", str(tmp_path / "o"), "--no-progress"])
    assert exit_.value.code == 130
    assert not (tmp_path / "o" / "checkpoint.npz").exists()


# --- checks up front ----------------------------------------------------------------------


def test_a_settle_time_beyond_the_run_is_refused_not_counted_a_success():
    setup = book.example("3.9")  # 30 s
    with pytest.raises(ValueError, match="settle_time must be at most the run's duration 30"):
        mc.Study(setup, None, 4, 0, Criteria(settle_time=1e6), 8192, None)
    for bad in (Criteria(tolerance=0.0), Criteria(settle_time=-1.0), Criteria(bound=np.inf)):
        with pytest.raises(ValueError, match="criteria"):
            bad.check(30.0)
    Criteria(settle_time=30.0).check(30.03)  # the last sample judges it


def test_settle_time_beyond_the_run_in_a_config_exits_2(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text("[criteria]\nsettle_time = 1e6\n")
    _one_line_error(
        ["montecarlo", "--config", str(path), "--out", str(tmp_path / "o")],
        "settle_time must be at most the run's duration",
    )
    assert not (tmp_path / "o").exists()


def test_a_law_that_does_not_fit_the_plant_fails_before_anything_is_written(tmp_path):
    path = tmp_path / "car.toml"
    path.write_text(
        'controller = "reference_position"\n[controller_options]\ndrive = "ackermann"\n'
    )
    _one_line_error(
        ["tune", "--config", str(path), "--out", str(tmp_path / "o")], "commands a steering angle"
    )
    assert not (tmp_path / "o").exists()
    study = tmp_path / "car_mc.toml"
    study.write_text(
        '[study]\ncontroller = "reference_position"\ncontroller_options = { drive = "ackermann" }\n'
    )
    _one_line_error(
        ["montecarlo", "--config", str(study), "--out", str(tmp_path / "m")],
        "commands a steering angle",
    )


@pytest.mark.parametrize(
    "toml, match",
    [
        ("[tuner.gradient]\nlearning_rate = -0.1\n", "learning_rate must be"),
        ("[tuner.gradient]\nclip_norm = -1.0\n", "clip_norm must be"),
        ("[tuner.pso]\nparticles = 1000000000000\n", "particles must be an integer in [2, 4096]"),
        ("[scenarios]\nn_train = 10000000000\n", "n_train must be an integer in [1, 1000000]"),
        ("[tuner.gradient]\nsteps = 10000000000\n", "steps must be an integer in [1, 1000000]"),
    ],
)
def test_tuning_configs_fail_up_front_with_one_line(tmp_path, toml, match):
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    _one_line_error(["tune", "--config", str(path), "--out", str(tmp_path / "o")], match)
    assert not (tmp_path / "o").exists()


def test_a_huge_study_is_refused_with_its_memory_need(tmp_path):
    _one_line_error(
        ["montecarlo", "--preset", "quick", "--n", str(10**12), "--out", str(tmp_path)],
        "n must be an integer in [1, 1000000000]",
    )
    with pytest.raises(ValueError, match="needs about .* GiB of memory; this machine has"):
        mc.Study(book.example("3.9"), None, 10**9, 0, None, 8192, None)


def test_a_tuning_that_cannot_fit_in_memory_is_refused(monkeypatch):
    config = tuning_config.load_config(preset="quick")
    monkeypatch.setattr(tuning_problem, "BYTES_PER_ROLLOUT", 2**40)
    with pytest.raises(ValueError, match="needs about"):
        tuning_problem.prepare(config)


# --- config files -------------------------------------------------------------------------


def test_unreadable_configs_name_the_file_and_the_problem(tmp_path):
    utf16 = tmp_path / "u16.toml"
    utf16.write_bytes("seed = 1\n".encode("utf-16"))
    with pytest.raises(ValueError, match="u16.toml: is UTF-16"):
        cfg.load_toml(utf16)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\x7fELF\x00\x01\x02")
    with pytest.raises(ValueError, match="bin.toml: is not a text file"):
        cfg.load_toml(binary)
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'title = "caf\xe9"\n')
    with pytest.raises(ValueError, match="latin.toml: is not UTF-8"):
        cfg.load_toml(latin)


def test_deep_nesting_gives_one_line_not_a_recursion_traceback(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    _one_line_error(
        ["tune", "--config", str(path), "--out", str(tmp_path / "o")], "nested too deeply"
    )


def test_a_huge_value_is_echoed_cut_short(tmp_path):
    path = tmp_path / "big.toml"
    path.write_text("[scenarios]\nq0_box = [" + ", ".join(["0.1"] * 200_000) + "]\n")
    err = _one_line_error(
        ["tune", "--config", str(path), "--out", str(tmp_path / "o")], "q0_box must have 3 entries"
    )
    assert len(err) < 600


# --- non-finite, complex and mistyped input -------------------------------------------------


def _simulate(**kw):
    c = dw.controllers.make("linear_tracking")
    args = dict(
        model=dw.DiffDrive(), gains=c.default_gains, q0=[1.1, 0.8, 0.0], reference=FigureEight()
    )
    args.update(kw)
    return dw.simulate(
        args["model"], c, args["gains"], args["q0"], args["reference"], dt=0.033, steps=5
    )


def test_non_finite_reference_parameters_are_refused_not_simulated_to_nan():
    with pytest.raises(ValueError, match="reference.x0 must be finite"):
        _simulate(reference=FigureEight(x0=float("nan")))
    with pytest.raises(ValueError, match="reference.ax must be finite"):
        _simulate(reference=FigureEight(ax=float("inf")))


def test_complex_input_is_refused_naming_the_argument():
    with pytest.raises(TypeError, match="q0 must be real"):
        _simulate(q0=[1.1 + 0.5j, 0.8, 0.0])
    gains = dw.controllers.make("linear_tracking").default_gains
    with pytest.raises(TypeError, match="gains.g must be real"):
        _simulate(gains=gains._replace(g=85 + 1j))


def test_montecarlo_gains_use_the_one_gain_check(tmp_path):
    study = mc.study_from_config(mc.PRESETS["quick"])
    path = tmp_path / "r.json"
    path.write_text('{"controller": "linear_tracking", "gains": {"g": 1e400}}')
    with pytest.raises(ValueError, match="gains.g must be finite"):
        mc.load_gains(path, study)
    path.write_text('{"controller": "linear_tracking", "gains": {"g": true}}')
    with pytest.raises(TypeError, match="gains.g must be a number"):
        mc.load_gains(path, study)
    with pytest.raises(TypeError, match="must be a TrackingGains or a mapping"):
        mc.Study(study.setup, None, 4, 0, None, 8192, None).gains([0.9, 85.0])


def test_vector_gains_of_a_result_reach_a_study_of_a_law_that_needs_the_sampling_time(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text('[study]\ncontroller = "mpc_tracking"\nn_scenarios = 4\n')
    study = mc.study_from_config(mc.load_config(path))  # the law gets the set-up's Ts
    assert study.setup.controller.dt == study.setup.dt
    result = tmp_path / "result.json"
    result.write_text(
        json.dumps(
            {"controller": "mpc_tracking", "gains": {"Q": [1.0, 30.0, 0.2], "R": [2e-3, 1e-3]}}
        )
    )
    gains = mc.load_gains(result, study)
    np.testing.assert_allclose(gains.R, [2e-3, 1e-3])


# --- resume gaps --------------------------------------------------------------------------

TINY = {
    "scenarios": {"n_train": 2, "n_validation": 2},
    "criteria": {"settle_time": 0.0},
    "validation": {"n_scenarios": 0},
    "tuner": {
        "method": "pso",
        "checkpoint_every": 1,
        "pso": {"particles": 2, "generations": 3, "chunk": 1},
    },
}


def test_a_checkpoint_exists_before_the_first_chunk_and_state_and_history_stay_together(
    tmp_path, monkeypatch
):
    from tuning import loop, run

    config = run.resolve(TINY)
    # killed before the first chunk: the iteration-0 checkpoint is there to resume from
    monkeypatch.setattr(loop.Phase, "launch", property(lambda self: _interrupt))
    with pytest.raises(KeyboardInterrupt):
        run.tune(config, tmp_path / "a", progress=False, figures=False)
    meta, _ = checkpoint.load(tmp_path / "a" / "checkpoint.npz", run.config_hash(config))
    assert meta["phase"] == "pso" and meta["history"] == []
    monkeypatch.undo()
    # an interrupt after a chunk's state is computed but before its records are made saves
    # the state of before that chunk together with its history, never a mismatched pair
    real = loop.records
    calls = []

    def late(*args):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(loop, "records", late)
    with pytest.raises(KeyboardInterrupt):
        run.tune(config, tmp_path / "b", progress=False, figures=False)
    meta, _ = checkpoint.load(tmp_path / "b" / "checkpoint.npz", run.config_hash(config))
    assert len(meta["history"]) == 1  # the first chunk's record, with the first chunk's state
    monkeypatch.undo()
    resumed = run.tune(config, tmp_path / "b", resume=True, progress=False, figures=False)
    whole = run.tune(config, tmp_path / "c", progress=False, figures=False)
    assert files.dumps(resumed["history"]) == files.dumps(whole["history"])
    assert resumed["gains"] == whole["gains"]


def _interrupt(*args):
    raise KeyboardInterrupt


@pytest.mark.parametrize(("n_infinite", "q"), [(10, 0.95), (6, 0.95), (90, 0.95), (5, 0.955)])
def test_a_quantile_among_infinite_errors_is_infinite_never_nan(n_infinite, q):
    # diverged scenarios have an infinite largest error; numpy's linear interpolation between
    # two order statistics computes inf − inf (NaN) there, which a study reported as "null"
    values = np.r_[np.linspace(0.1, 0.2, 100 - n_infinite), np.full(n_infinite, np.inf)]
    estimate, lo, hi = mc.quantile_ci(np.random.default_rng(0).permutation(values), q)
    assert estimate == np.inf and hi == np.inf
    finite = np.linspace(0.1, 0.2, 100)  # no infinite value: numpy's estimate, unchanged
    assert mc.quantile_ci(finite, 0.95)[0] == float(np.quantile(finite, 0.95))
