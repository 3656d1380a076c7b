"""Tuning runs: configs, results directory, checkpoints, bit-exact resume, the CLI."""

import contextlib
import copy
import json
import logging

import diffwmr_cli as cli
import jax
import numpy as np
import pytest

from diffwmr import _memo, scenarios
from tests import tiny_tuning
from tuning import checkpoint, run


def _tune_cli(argv):
    """``diffwmr tune ARGV``: (exit code, what it printed)."""
    import io

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        rc = cli.main(["tune", *argv, "--no-progress"])
    return rc, buffer.getvalue()


PREPARED = []  # the configs prepare() checked during the tiny run


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """``diffwmr tune --config tiny.toml`` (:mod:`tests.tiny_tuning`): the config, the results
    directory, the CLI's printed table, the result and the functions traced for jit."""
    from tuning import problem

    base = tmp_path_factory.mktemp("tiny")
    (base / "tiny.toml").write_text(tiny_tuning.TOML)
    out = base / "out"
    _memo._FUNCTIONS.clear()  # a fresh run, whatever this process tuned or studied before
    original = problem.prepare

    def counted(config):
        PREPARED.append(copy.deepcopy(config))
        settings = original(config)
        config.clear()  # unreadable from here on: the run must read only the settings
        return settings

    with pytest.MonkeyPatch.context() as patch:
        for module in (problem, run):
            patch.setattr(module, "prepare", counted)
        with _traces() as traced:
            rc, printed = _tune_cli(["--config", str(base / "tiny.toml"), "--out", str(out)])
    assert rc == 0
    config = run.load_config(base / "tiny.toml")
    result = json.loads((out / "result.json").read_text())
    return config, out, printed, result, traced


def test_a_run_prepares_its_config_once(tiny):
    """The config passes one gate (tuning.problem.prepare) and its settings serve the run:
    the fixture's run succeeded with the dict emptied once prepared."""
    assert len(PREPARED) == 1 and PREPARED[0] == tiny[0]
    assert tiny[3]["config"] == tiny[0]  # the record is the settings' copy


@contextlib.contextmanager
def _traces():
    """The names of the functions JAX traces for jit inside the block, in order."""
    names = []

    class Traced(logging.Handler):
        def emit(self, record):
            words = record.getMessage().split()
            if words[:2] == ["Finished", "tracing"]:
                names.append(words[2])

    handler = Traced()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield names
    finally:
        logger.removeHandler(handler)


def test_a_run_prints_the_table_and_writes_the_results(tiny):
    _assert_prints_the_table_and_writes_the_results(*tiny[:4])


def test_book_and_tuned_gains_share_every_compiled_program(tiny):
    """The tuned gains leave the tuner on its device mesh; the validation score (the swarm's
    checks and the candidates'), the validation study, the split of the scenario sets and
    the plots' picks each run by one program; the book's scores, the report's statistics
    and the paired check's quantities by one program per batch size (the sets', the
    check's)."""
    traced = tiny[4]
    for name in ("validation_goal_score", "chunk_fn", "_split_at", "_take", "raw_values"):
        assert traced.count(name) == 1, (name, traced)
    assert traced.count("raw_and_quantities") == 2, traced
    # outside a trace, each operation on a device array is a program of its own
    assert not {"gather", "dynamic_slice", "squeeze", "sort"} & set(traced), traced


@pytest.mark.slow
def test_quick_preset_prints_the_table_and_writes_the_results(tmp_path):
    rc, printed = _tune_cli(["--preset", "quick", "--out", str(tmp_path)])
    assert rc == 0
    result = json.loads((tmp_path / "result.json").read_text())
    config = run.load_config(preset="quick")
    _assert_prints_the_table_and_writes_the_results(config, tmp_path, printed, result)
    _assert_no_worse_on_fresh_scenarios(result, config)
    # the laggy robot: tuning does something, significantly, on its paired study
    assert result["selected"] == "tuned"
    assert result["study"]["success_difference"]["ci"][0] > 0


def _assert_prints_the_table_and_writes_the_results(config, out, printed, result):
    for name in ("result.json", "convergence.png", "trajectories.png", "checkpoint.npz"):
        assert (out / name).stat().st_size > 0
    assert "zeta" in printed and "validation cost" in printed and "book" in printed
    assert "study success" in printed and "paired success difference" in printed
    assert "conditions: " in printed and "selected: " in printed
    assert result["controller"] == "linear_tracking" and result["free"] == ["zeta", "g"]
    assert set(result["gains"]) == {"zeta", "g"}
    assert result["book_gains"] == {"zeta": 0.9, "g": 85.0}  # float32 digits as written
    n_iter = config["tuner"]["pso"]["generations"] + config["tuner"]["gradient"]["steps"]
    assert 0 < len(result["history"]) <= n_iter
    assert [r["iteration"] for r in result["history"]] == list(range(1, len(result["history"]) + 1))
    assert set(result["history"][0]) == {"phase", "iteration", "loss", "validation", "candidate"}
    goals_ = {(r["goal"], r["kind"]) for r in result["goals"]}
    soft = {(name, "soft") for name in config["goals"]["soft"]}
    assert goals_ == {("success", "hard"), ("diverged", "hard")} | soft
    if result["selected"] == "tuned":  # never against a hard goal or a significant regression
        assert all(r["met"] for r in result["goals"] if r["kind"] == "hard")
        assert all(why.startswith("candidate ") for why in result["selection"])  # refused first
        if result["selected_iteration"] is not None:  # else the phase's own result
            chosen = result["history"][result["selected_iteration"] - 1]
            assert chosen["validation"]["feasible"]
            better = [r for r in result["history"] if r["validation"] is not None]
            assert chosen["validation"]["score"] == min(r["validation"]["score"] for r in better)
    else:
        assert result["selection"] and result["gains"] == result["book_gains"]
    study = result["study"]
    assert study["n_scenarios"] == config["validation"]["n_scenarios"]
    for who in ("book", "tuned"):
        lo, hi = study[who]["success_ci"]
        assert lo <= study[who]["success_rate"] <= hi


def test_tuned_gains_are_no_worse_than_the_book_on_fresh_scenarios(tiny):
    config, _, _, result, _ = tiny
    _assert_no_worse_on_fresh_scenarios(result, config)


def _assert_no_worse_on_fresh_scenarios(result, config):
    problem = run.cached_problem(config)
    n = config["scenarios"]["n_validation"]  # the compiled costs of that batch size are reused
    fresh = scenarios.sample(problem.settings.spec, problem.setup, config["seed"] + 1000, n)
    tuned = problem.setup.gains._replace(**result["gains"])
    book = {k: float(v) for k, v in problem.values(problem.setup.gains, fresh)[0].items()}
    new = {k: float(v) for k, v in problem.values(tuned, fresh)[0].items()}
    # the selection is made on the validation set: fresh scenarios allow sampling noise
    assert new["late_p95"] <= 1.05 * book["late_p95"] and new["diverged"] <= book["diverged"]


@pytest.mark.slow
def test_default_preset_is_no_worse_than_the_book_on_fresh_scenarios(tmp_path):
    config = run.load_config(preset="default")
    result = run.tune(config, tmp_path, progress=False)
    cost = config["objective"]["aggregate"]
    assert result["validation"]["tuned"][cost] <= result["validation"]["book"][cost]
    assert not result["study"]["warnings"], result["study"]["warnings"]
    _assert_no_worse_on_fresh_scenarios(result, config)


def _interrupt_at(phase, iteration):
    def callback(p, i):
        if (p, i) == (phase, iteration):
            raise KeyboardInterrupt

    return callback


def test_resume_after_interrupts_equals_the_uninterrupted_run(tiny, tmp_path):
    config, _, _, whole, _ = tiny
    swarm, steps = config["tuner"]["pso"]["chunk"], 2 * config["tuner"]["gradient"]["chunk"]
    # Ctrl-C inside the swarm phase, then inside the gradient phase; resume each time
    with pytest.raises(KeyboardInterrupt):
        run.tune(
            config, tmp_path, progress=False, callback=_interrupt_at("pso", swarm), figures=False
        )
    meta, _ = checkpoint.load(tmp_path / "checkpoint.npz", run.config_hash(config))
    assert meta["phase"] == "pso" and len(meta["history"]) == swarm
    with pytest.raises(KeyboardInterrupt):
        run.tune(
            config,
            tmp_path,
            resume=True,
            progress=False,
            callback=_interrupt_at("gradient", steps),
            figures=False,
        )
    meta, _ = checkpoint.load(tmp_path / "checkpoint.npz", run.config_hash(config))
    assert meta["phase"] == "gradient"
    resumed = run.tune(config, tmp_path, resume=True, progress=False, figures=False)
    for key in ("gains", "all_gains", "train", "validation", "study", "history", "selected"):
        assert _json(resumed[key]) == _json(whole[key]), key


def _json(value):
    from diffwmr.files import dumps

    return dumps(value)


def test_resume_of_a_finished_run_reproduces_it(tiny):
    config, out, _, whole, _ = tiny
    again = run.tune(config, out, resume=True, progress=False, figures=False)
    assert again["gains"] == whole["gains"] and _json(again["history"]) == _json(whole["history"])


def test_corrupt_foreign_or_missing_checkpoints_are_refused(tiny, tmp_path):
    config, out, _, _, _ = tiny
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        run.tune(config, tmp_path, resume=True, progress=False)
    (tmp_path / "checkpoint.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        run.tune(config, tmp_path, resume=True, progress=False)
    other = run.resolve({"seed": 1, **{k: v for k, v in config.items() if k != "seed"}})
    with pytest.raises(ValueError, match="another config"):
        run.tune(other, out, resume=True, progress=False)


def test_cli_resume_uses_the_saved_config(tiny):
    _, out, printed, _, _ = tiny
    assert _tune_cli(["--out", str(out), "--resume"]) == (0, printed)


def test_checkpoints_are_written_atomically(tmp_path):
    path = tmp_path / "checkpoint.npz"
    meta = {"format": checkpoint.FORMAT, "x": 1}
    checkpoint.save(path, meta, {"s": (np.arange(3.0), np.int32(4))})
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.npz"]  # no temporary file left
    with np.load(path) as data:
        np.testing.assert_array_equal(data["s/0"], np.arange(3.0))


@pytest.mark.parametrize(
    "text, message",
    [
        ("sede = 1", "unknown config key sede; allowed keys: seed, controller"),
        (
            "[scenarios]\nn_trian = 3",
            r"unknown config key scenarios.n_trian; allowed keys in \[scenarios\]",
        ),
        ("[tuner.pso]\nparticles = 'many'", "tuner.pso.particles must be an integer"),
        (
            "[tuner]\nmethod = 'annealing'",
            r"tuner.method must be one of \['pso', 'gradient', 'adam', 'hybrid'\]",
        ),
        ("[objective]\naggregate = 'median'", "objective.aggregate must be one of"),
        ("[tuner.gradient]\nlearning_rate = 0.0", "tuner.gradient.learning_rate must be"),
        ("[tuner.gradient]\nclip_norm = -1.0", "tuner.gradient.clip_norm must be"),
        ("[tuner.pso]\nparticles = 1000000000000", r"particles must be an integer in \[2, 4096\]"),
        ("[scenarios]\nn_train = 10000000000", r"n_train must be an integer in \[1, 1000000\]"),
        ("[criteria]\nsettle_time = -1.0", "criteria.settle_time must be"),
        ("[scenarios]\nq0_box = [0.1, 0.2]", "q0_box must have 3 entries"),
        ("seed = [", "invalid TOML"),
        ("scenarios = 3", r"\[scenarios\] must be a table"),
        ("[objective]\nise_position = true", "objective.ise_position must be a number"),
    ],
)
def test_bad_toml_configs_name_the_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        run.load_config(path)


@pytest.mark.parametrize(
    "config, message",
    [
        ({"controller": "pid"}, "controller must be one of"),
        ({"controller_options": {"gain": 2}}, "unknown config key controller_options.gain"),
        ({"gains": {"zeta": {"lo": 0.1, "hi": 10.0, "sclae": "log"}}}, "unknown keys"),
        ({"gains": {"K": {"lo": 0.1, "hi": 1.0}}}, "not a field"),
        ({"gains": {"zeta": 3.0}}, r"gains.zeta must be a table"),
        ({"controller": "nonlinear_tracking", "gains": {}}, r"\[gains\] must name the free gains"),
        ({"objective": {"alpha": 1.5}}, r"alpha must lie in \[0, 1\)"),
        ({"example": "9.9"}, "example must be one of"),
    ],
)
def test_bad_configs_give_clear_errors(config, message):
    with pytest.raises(ValueError, match=message):
        run.build(run.resolve(config))


def test_cli_reports_a_bad_config_in_one_line(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text("[tuner]\nmethd = 'pso'")
    assert cli.main(["tune", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith("diffwmr tune: error: unknown config key tuner.methd")
        and err.count("\n") == 1
    )
    with pytest.raises(SystemExit):
        cli.main(["tune", "--config", str(path), "--preset", "quick", "--out", "x"])


def test_a_toml_config_tunes_feedback_linearization_by_its_poles(tmp_path):
    path = tmp_path / "fl.toml"
    path.write_text(
        """
controller = "feedback_linearization"
example = "3.8"
pole_design = "wn_zeta"
[gains]
wn_x = { lo = 0.5, hi = 5.0, scale = "log" }
[scenarios]
n_train = 4
n_validation = 4
q0_box = [0.05, 0.05, 0.1]
"""
    )
    problem = run.build(run.load_config(path))
    param = problem.param
    assert param.names == ("wn_x", "zeta_x", "wn_y", "zeta_y")
    assert param.fields[0].lo == 0.5 and param.fields[1].lo == 0.2
    book = param.gains(param.theta(param.template))
    np.testing.assert_allclose(list(book), list(problem.setup.gains), rtol=1e-9)  # -2 ± i
    value, grad = jax.jit(jax.value_and_grad(lambda th: problem.train(param.gains(th))))(
        param.theta(param.template)
    )
    assert np.isfinite(float(value)) and np.all(np.isfinite(grad)) and np.any(grad != 0)
