"""The fourth hostile trial (issue 40; issue 39's export): hard goals judged against their own
thresholds, divergence measured from the start's own error, exported parameters that never
collide and say the period they hold for, bounds within the float precision, no stale files
of an older run, files readable under the umask, bounded laws, one-line refusals, SIGTERM
as Ctrl-C. Each test failed before its fix; none compiles more than a few short rollouts."""

import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import diffwmr_cli as cli
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from diffwmr_cli.common import check_out

import diffwmr as dw
from diffwmr import book, controllers, files, metrics, validation
from diffwmr import montecarlo as mc
from diffwmr.controllers import base as laws
from diffwmr.metrics import Criteria
from tests.cli_run import one_line_error
from tests.cli_run import run as run_cli
from tuning import goals, objectives, problem, run

ROOT = Path(__file__).resolve().parents[1]


# --- 1. a hard goal on a continuous quantity is judged against its own threshold ----------


def _raw(late_p95=0.002343, success=1.0, diverged=0.0):
    return {
        "success": success,
        "failure": 1.0 - success,
        "diverged": diverged,
        "late_p95": late_p95,
        "late_cvar": late_p95,
        "ise": 1.0,
        "effort": 1.0,
        "smoothness": 1.0,
        "saturation_time": 0.0,
        "cost": 1.0,
    }


def test_a_continuous_hard_goal_is_not_met_by_a_value_above_it():
    """``late_p95 = 0.0001`` on 64 scenarios: a tuned 2.3 mm was "met" (the threshold was
    floored at 0.5 / 64 = 7.8 mm); the rates keep their floor (one scenario over a zero
    threshold gives g = 2)."""
    goal_set = goals.Goals(late_p95=1e-4, diverged=0.0, success=1.0)
    hard, _ = goals.normalised(goal_set, _raw(), _raw(), 64)
    assert float(hard["late_p95"]) == pytest.approx(0.002343 / 1e-4)
    rows = {r["goal"]: r for r in goals.table(goal_set, _raw(), _raw(), 64) if r["kind"] == "hard"}
    assert rows["late_p95"]["met"] is False and rows["late_p95"]["threshold"] == 1e-4
    assert float(goals.score(hard, {"late_p95": jnp.asarray(1.0)})) > 1.0  # infeasible
    # the rates: one scenario of 64 diverged, one failed, against zero thresholds
    one = _raw(success=63 / 64, diverged=1 / 64)
    hard, _ = goals.normalised(goal_set, one, _raw(), 64)
    assert float(hard["diverged"]) == pytest.approx(2.0)
    assert float(hard["success"]) == pytest.approx(2.0)
    for name in ("saturation_time", "effort"):
        hard, _ = goals.normalised(goals.Goals(**{name: 1e-4}), _raw() | {name: 2e-3}, _raw(), 64)
        assert float(hard[name]) == pytest.approx(20.0)


# --- 7. divergence: beyond the start's own error plus the bound ----------------------------


@pytest.fixture(scope="module")
def example_3_1():
    """Example 3.1 (5 m from its goal, the error first grows by 0.28 m), its first 300
    steps: the stored rollout and its position errors by NumPy."""
    setup = book.example("3.1")._replace(steps=300)
    rollout = setup.run()
    error = np.hypot(
        np.asarray(rollout.q[:, 0]) - float(setup.reference.x),
        np.asarray(rollout.q[:, 1]) - float(setup.reference.y),
    )
    return setup, rollout, error


@pytest.mark.parametrize("bound", [2.0, 0.2])
def test_a_run_from_far_away_that_converges_has_not_diverged(example_3_1, bound):
    """``montecarlo --example 3.1``: every run converged to ≈ 2 cm and all were called
    diverged (5 m start, 2 m bound). Diverged now means: the error ever exceeded the start's
    own error plus the bound — the same in a stored rollout's metrics, the in-scan metrics
    of a study and the tuner's cost."""
    setup, rollout, error = example_3_1
    expected = bool(error.max() > error[0] + bound)
    assert error[0] == pytest.approx(5.0) and expected == (bound < 0.2758)
    criteria = Criteria(bound=bound, settle_time=1.0)
    stored = metrics.scenario_metrics(rollout, setup.reference, criteria)
    args = (setup.model, setup.controller, setup.gains, setup.q0, setup.reference)
    options = {"dt": setup.dt, "steps": setup.steps, **setup.options}
    running = dw.simulate(*args, accumulate=metrics.RunningMetrics(criteria), **options).value
    objective = objectives.Objective(bound=bound, settle_time=1.0)
    totals = dw.simulate(*args, accumulate=objectives.cost_accumulator(objective), **options)
    _, flagged = objectives.terms(objective, totals.value)
    assert bool(stored.diverged) == bool(running.diverged) == bool(flagged) == expected
    assert bool(metrics.diverged(rollout, setup.reference, bound)) == expected


def test_the_divergence_definition_is_the_start_error_plus_the_bound():
    def d(e_max, e0, finite=True):
        return bool(metrics.divergence(jnp.asarray(e_max), jnp.asarray(finite), 2.0, e0))

    assert not d(6.9, 5.0) and d(7.1, 5.0) and d(2.1, 0.0) and not d(1.9, 0.0)
    assert d(float("nan"), 0.0) and d(0.0, 0.0, finite=False) and d(1.0, float("nan"))


# --- 8, 17, 39. export: no value dropped, huge numbers refused, the period -----------------


def _result(tmp_path, data, name="result.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data) if isinstance(data, dict) else data)
    return str(path)


@pytest.mark.parametrize(
    "gains, match",
    [
        ({"base": {"zeta": 1.0}, "base.zeta": 2.0}, "two values would be exported as 'base.zeta'"),
        ({"K": [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], "K_shape": [9.0]}, "as 'K_shape'"),
        ({"controller": 3.0}, "as 'controller'"),
    ],
)
def test_export_refuses_two_values_of_one_parameter_name(tmp_path, gains, match):
    result = {"controller": "linear_tracking", "example": "3.9", "all_gains": gains}
    path = _result(tmp_path, result)
    one_line_error(["export", "--gains", path, "--ros-params", str(tmp_path / "g.yaml")], match)
    assert not (tmp_path / "g.yaml").exists()


def test_export_refuses_an_integer_beyond_any_float_in_one_line(tmp_path):
    text = '{"controller": "linear_tracking", "example": "3.9", "all_gains": {"g": 1%s}}'
    path = _result(tmp_path, text % ("0" * 400))
    one_line_error(
        ["export", "--gains", path, "--ros-params", str(tmp_path / "g.yaml")],
        "gain g must be a finite number",
    )


def _export(tmp_path, result, *flags):
    path = _result(tmp_path, result)
    target = tmp_path / "g.yaml"
    code, out, err = run_cli(["export", "--gains", path, "--ros-params", str(target), *flags])
    assert code == 0, err
    return target.read_text(), out


def test_export_writes_the_law_and_the_control_period_that_load_back(tmp_path):
    yaml = pytest.importorskip("yaml", reason="PyYAML (the test extra) loads the file")
    gains = {"zeta": 0.7, "g": 40.0}
    # the result's own set-up record first, else its book example's sampling time
    for extra, period in (({"setup": {"dt": 0.02}}, 0.02), ({}, book.example("3.9").dt)):
        result = {"controller": "linear_tracking", "example": "3.9", "all_gains": gains, **extra}
        text, out = _export(tmp_path, result, "--force")
        params = yaml.safe_load(text)["linear_tracking"]["ros__parameters"]
        assert params == {"controller": "linear_tracking", "control_period": period, **gains}
        assert f"(control period {period} s)" in out
        assert "# law: Linear tracking law (book Example 3.9)" in text
    # a result that records no period and no example cannot say what the gains hold for
    path = _result(tmp_path, {"controller": "linear_tracking", "all_gains": gains})
    one_line_error(
        ["export", "--gains", path, "--ros-params", str(tmp_path / "h.yaml")],
        "records neither setup.dt nor a book example",
    )
    bad = {"controller": "x", "example": "3.9", "setup": {"dt": -1}, "all_gains": gains}
    one_line_error(
        ["export", "--gains", _result(tmp_path, bad), "--ros-params", str(tmp_path / "h.yaml")],
        "setup.dt must be a positive number (s), got -1",
    )


# --- 12. a dangling link is an existing --ros-params -----------------------------------------


def test_export_does_not_replace_a_dangling_link_without_force(tmp_path):
    target = tmp_path / "g.yaml"
    target.symlink_to(tmp_path / "nowhere.yaml")
    result = {"controller": "linear_tracking", "example": "3.9", "all_gains": {"g": 40.0}}
    path = _result(tmp_path, result)
    argv = ["export", "--gains", path, "--ros-params", str(target)]
    one_line_error(argv, "exists; pass --force")
    assert target.is_symlink() and not (tmp_path / "nowhere.yaml").exists()


# --- 13. files honour the umask ------------------------------------------------------------


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_written_files_have_the_mode_the_umask_gives(tmp_path, mask, mode):
    old = os.umask(mask)
    try:
        files.write_json(tmp_path / "result.json", {"a": 1})
        files.write_npz(tmp_path / "m.npz", meta={"b": 2}, x=np.zeros(3))
        files.save_npz(tmp_path / "s.npz", x=np.zeros(3))
        check_out(tmp_path / "out", ())
    finally:
        os.umask(old)
    for name in ("result.json", "m.npz", "s.npz"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == mode, name
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o777 & ~mask


# --- 9. gain bounds within the float precision ---------------------------------------------


@pytest.mark.parametrize(
    "bounds, match",
    [
        ({"lo": 0.1, "hi": 1e300}, "gains.zeta.hi must lie within the float32 range"),
        ({"lo": 1e-300, "hi": 10.0}, "gains.zeta.lo must lie within the float32 range"),
    ],
)
def test_gain_bounds_beyond_the_float_precision_are_refused(bounds, match):
    config = run.resolve({"gains": {"zeta": {**bounds, "scale": "log"}}})
    with jax.enable_x64(False), pytest.raises(ValueError, match=match):
        problem.prepare(config)
    # float64: 1e300 is a number; an integer beyond any float is not
    huge = run.resolve({"gains": {"zeta": {"lo": 0.1, "hi": 10**400}}})
    with pytest.raises(ValueError, match="gains.zeta.hi must lie within the float64 range"):
        problem.prepare(huge)


# --- 14, 17, 18. bounded laws ------------------------------------------------------------


@pytest.mark.parametrize(
    "name, options, error, match",
    [
        ("pso_tracking", {"dt": 0.1, "particles": 10**8}, ValueError, r"particles .* \[1, 1024\]"),
        ("pso_tracking", {"dt": 0.1, "iterations": 10**6}, ValueError, r"iterations .* 1000"),
        ("pso_tracking", {"dt": 0.1, "horizon": 10**4}, ValueError, r"horizon .* \[1, 100\]"),
        ("pso_tracking", {"dt": 0.1, "seed": 10**20}, ValueError, r"seed .* \[0, 4294967295\]"),
        ("mpc_tracking", {"dt": 0.1, "horizon": 10**6}, ValueError, r"horizon .* \[1, 100\]"),
        ("mpc_tracking", {"dt": 0.1, "iterations": 10**9}, ValueError, r"iterations .* 10000"),
        ("residual", {"hidden": (200000, 200000)}, ValueError, r"hidden width .* \[1, 1024\]"),
        ("residual", {"hidden": "32"}, TypeError, "layer widths, got '32'"),
        ("residual", {"seed": 10**20}, ValueError, r"seed .* \[0, 4294967295\]"),
    ],
)
def test_a_laws_own_sizes_and_seed_are_bounded(name, options, error, match):
    with pytest.raises(error, match=match):
        controllers.make(name, **options)


def test_the_memory_estimate_counts_the_laws_own_arrays(monkeypatch):
    """A swarm law of 1024 particles, 1000 iterations and a 100-step horizon holds MBs a
    scenario: the tuner's estimate (2 KB a rollout before) must see it."""
    setup = book.example("3.14")
    book_bytes = laws.step_bytes(setup.controller, setup.gains, setup.q0, setup.reference)
    big = controllers.make("pso_tracking", dt=setup.dt, particles=1000, horizon=100)
    big_bytes = laws.step_bytes(big, big.default_gains, setup.q0, setup.reference)
    # a step's arrays (its swarm loop's body once) scale with the particles: 40 × the book's
    assert 30 * book_bytes < big_bytes < 4000 * book_bytes
    monkeypatch.setattr(validation, "available_memory", lambda: 8 * 2**30)
    config = run.resolve(
        {
            "controller": "pso_tracking",
            "example": "3.14",
            "controller_options": {"particles": 1000, "horizon": 100},
            "gains": {"Q": {"lo": 0.1, "hi": 100.0}},
            "scenarios": {"n_train": 1000, "n_validation": 100},
        }
    )
    with pytest.raises(ValueError, match="needs about .* GiB of memory; this machine has 8 GiB"):
        problem.prepare(config)
    # a study of 10⁴ scenarios in chunks of at most 8192 (two of 5000) of that law, likewise
    study_setup = setup._replace(controller=big, gains=big.default_gains)
    with pytest.raises(ValueError, match="a chunk of 5000 scenarios of this law needs about"):
        mc.Study(study_setup, None, 10**4, 0, Criteria(), 8192, None)


def test_a_huge_seed_is_a_usage_error_in_one_line(tmp_path, capsys):
    for command in (["identify", "--demo"], ["montecarlo"]):
        with pytest.raises(SystemExit) as stop:
            cli.main([*command, "--seed", str(10**20), "--out", str(tmp_path / "d")])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.count("\n") == 1, err
        assert "argument --seed: must be an integer in [0, 4294967295]" in err
    assert not (tmp_path / "d").exists()


# --- 10. tune --force removes the older run's files first ----------------------------------


def test_an_interrupted_tune_force_leaves_no_file_of_the_older_run(tmp_path, monkeypatch):
    out = tmp_path / "d"
    out.mkdir()
    for name in ("result.json", "convergence.png", "trajectories.png", "checkpoint.npz"):
        (out / name).write_text("run A")

    def interrupted(config, out, **kwargs):
        files.write_json(Path(out) / "config.json", config)
        raise KeyboardInterrupt

    monkeypatch.setattr(run, "tune", interrupted)
    code = None
    with pytest.raises(SystemExit) as stop:
        run_cli(["tune", "--preset", "quick", "--out", str(out), "--force", "--no-progress"])
    code = stop.value.code
    assert code == 130
    assert sorted(p.name for p in out.iterdir()) == ["config.json"]  # B's only


# --- 19. SIGTERM stops a command as Ctrl-C does --------------------------------------------

SLEEPER = textwrap.dedent(
    """
    import sys, time
    from diffwmr_cli import app
    from diffwmr_cli.commands import export
    def run(args):  # a command that saves on Ctrl-C, as tune and montecarlo do
        try:
            print("ready", flush=True)
            time.sleep(120)
        except KeyboardInterrupt:
            print("saved", file=sys.stderr)
            raise SystemExit(130)
    export.run = run
    sys.exit(app.main(["export", "--gains", "x", "--ros-params", "y"]))
    """
)


def test_sigterm_takes_the_ctrl_c_path_of_a_command(tmp_path):
    script = tmp_path / "sleeper.py"
    script.write_text(SLEEPER)
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    process = subprocess.Popen(
        [sys.executable, str(script)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout.readline() == "ready\n", process.stderr.read()
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 130
        assert process.stderr.read() == "saved\n"
    finally:
        process.kill()


@pytest.mark.slow
def test_sigterm_checkpoints_a_study_then_resume_ends_as_a_whole_one(tmp_path):
    """The fast twin above: SIGTERM is Ctrl-C; this one sends it to a real study."""
    from tests.test_montecarlo_resume import CHUNK, DRIVER, SEED, N, _assert_same_outputs

    script, config = tmp_path / "driver.py", tmp_path / "study.toml"
    script.write_text(DRIVER)
    config.write_text(f"[study]\nn_scenarios = {N}\nseed = {SEED}\nchunk_size = {CHUNK}\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT), DIFFWMR_XLA_FLAGS="0")

    def start(moment, out):
        argv = [sys.executable, str(script), moment, str(out), str(config)]
        return subprocess.Popen(argv, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)

    whole, out = tmp_path / "whole", tmp_path / "sigterm"
    assert start("fresh", whole).wait(timeout=300) == 0
    process = start("interrupt", out)
    while len(list((out / "checkpoint" / "1").glob("chunk_*.npz"))) < 2:
        assert process.poll() is None, process.stderr.read()
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=300) == 130
    assert "continue with --resume" in process.stderr.read()
    assert start("resume", out).wait(timeout=300) == 0
    _assert_same_outputs(out, whole)


@pytest.mark.slow
def test_sigterm_checkpoints_a_tune_that_resumes(tmp_path):
    """The fast twin: the sleeper above; this one sends SIGTERM to a real tune after its
    first checkpoint: exit 130, the checkpoint kept, and ``--resume`` finishes the run."""
    from tests.test_runs_reliability import SMALL

    config = tmp_path / "small.toml"
    config.write_text(SMALL)
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", DIFFWMR_XLA_FLAGS="0")
    argv = [sys.executable, "-m", "diffwmr_cli", "tune", "--config", str(config)]
    argv += ["--out", str(out), "--no-progress"]
    process = subprocess.Popen(argv, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (out / "checkpoint.npz").exists():
            assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
            time.sleep(0.02)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=120) == 130
        assert "checkpoint saved" in process.stderr.read()
    finally:
        process.kill()
    assert not (out / "result.json").exists()
    resumed = subprocess.run(
        [*argv, "--resume"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert resumed.returncode == 0, resumed.stderr[-500:]
    assert json.loads((out / "result.json").read_text())["controller"] == "intermediate_point"
