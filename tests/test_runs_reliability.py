"""Runs that lose nothing (issue 9): a tuning run killed with SIGKILL at a random moment and
resumed ends bit for bit where the uninterrupted run ends; checkpoints are written atomically;
corrupt or foreign checkpoints are refused, never silently restarted; the tuners never return
worse than their start; a tuning step is NaN-free under ``jax.debug_nans``; Monte Carlo
reports every diverged scenario by its index."""

import contextlib
import io
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import diffwmr_cli as cli
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests import tiny_tuning
from tuning import checkpoint, goals, gradient, pso, run

ROOT = Path(__file__).resolve().parents[1]

# A small hybrid run on the book's intermediate-point example (cheap to compile): a
# checkpoint after every generation and step, so a kill can land anywhere.
SMALL = """
seed = 3
example = "3.3"
controller = "intermediate_point"
[scenarios]
n_train = 8
n_validation = 8
q0_box = [0.2, 0.2, 0.3]
[tuner]
checkpoint_every = 1
[tuner.pso]
particles = 6
generations = 40
chunk = 1
[tuner.gradient]
steps = 20
chunk = 1
learning_rate = 0.1
patience = 0
"""


def _quiet(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        return cli.main(argv), out.getvalue()


def _comparable(result):
    return {k: v for k, v in result.items() if k != "wall_time_s"}


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """A finished run's directory, checkpoint included: the toy run of
    :mod:`tests.tiny_tuning` through the command (in this process), whose compiled programs
    test_tuning_run shares (the persistent cache)."""
    base = tmp_path_factory.mktemp("whole")
    (base / "tiny.toml").write_text(tiny_tuning.TOML)
    out = base / "out"
    code, _ = _quiet(
        ["tune", "--config", str(base / "tiny.toml"), "--out", str(out), "--no-progress"]
    )
    assert code == 0
    return out


@pytest.fixture(scope="module")
def killed_and_whole(tmp_path_factory):
    """A ``python -m diffwmr_cli tune`` subprocess SIGKILLed at a random delay after its first
    checkpoint, while this process runs the same config uninterrupted."""
    base = tmp_path_factory.mktemp("kill")
    config = base / "small.toml"
    config.write_text(SMALL)
    killed, whole = base / "killed", base / "whole"
    # the command would give itself a CPU device per core; this process has one, and the
    # resumed run must end bit for bit where this one does (sums over scenarios sharded
    # over two devices are added in another order)
    env = dict(
        os.environ,
        JAX_ENABLE_X64="1",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=str(ROOT),
        XLA_FLAGS=os.environ["DIFFWMR_TEST_XLA_FLAGS"]
        + " --xla_force_host_platform_device_count=1",
    )
    argv = [sys.executable, "-m", "diffwmr_cli", "tune", "--config", str(config)]
    proc = subprocess.Popen(
        [*argv, "--out", str(killed), "--no-progress"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    delay = random.uniform(0.0, 2.5)
    state = {}

    def kill_after_first_checkpoint():
        deadline = time.monotonic() + 240
        while not (killed / "checkpoint.npz").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                return
            time.sleep(0.005)
        state["checkpoint_seen"] = True
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)

    killer = threading.Thread(target=kill_after_first_checkpoint)
    killer.start()
    try:
        code, printed = _quiet(
            ["tune", "--config", str(config), "--out", str(whole), "--no-progress"]
        )
    finally:
        killer.join()
        proc.kill()
        stderr = proc.communicate(timeout=60)[1].decode()
    assert code == 0
    what = f"killed {delay:.3f} s after the first checkpoint; stderr: {stderr[-500:]}"
    assert state.get("checkpoint_seen") and proc.returncode == -signal.SIGKILL, what
    return killed, whole, printed, what


# A fresh process compiling the run (≈ 30 s of the suite's time); the fast twins are
# test_tuning_run's resume after interrupts, test_hostile's interrupt inside a chunk and the
# crash inside a save below.
@pytest.mark.slow
def test_a_run_killed_at_a_random_moment_resumes_to_the_uninterrupted_result(killed_and_whole):
    killed, whole, printed, what = killed_and_whole
    meta, _ = checkpoint.load(killed / "checkpoint.npz", _small_hash(whole))
    assert meta["phase"] in ("pso", "gradient", "done"), what
    code, resumed_printed = _quiet(["tune", "--out", str(killed), "--resume", "--no-progress"])
    assert code == 0, what
    resumed = json.loads((killed / "result.json").read_text())
    reference = json.loads((whole / "result.json").read_text())
    assert _comparable(resumed) == _comparable(reference), what  # floats compared exactly
    assert resumed["gains"] == reference["gains"] and resumed["train"] == reference["train"]
    assert resumed_printed == printed.replace(str(whole), str(killed))


def _small_hash(out):
    return run.config_hash(run.resolve(json.loads((out / "config.json").read_text())))


def _checkpoint(whole):
    return (whole / "checkpoint.npz").read_bytes()


def _garbled(data):
    """Truncated, garbage and bit-flipped versions of a checkpoint's bytes."""
    rng = np.random.default_rng(0)
    n = len(data)
    cases = {f"truncated to {k}": data[:k] for k in (0, 1, 100, n // 2, n - 22, n - 1)}
    cases["garbage"] = rng.bytes(n)
    cases["garbage prefix"] = rng.bytes(64) + data
    for where in (n // 3, n // 2, 2 * n // 3):  # a flipped byte in the stored arrays
        flipped = bytearray(data)
        flipped[where] ^= 0xFF
        cases[f"byte {where} flipped"] = bytes(flipped)
    buffer = io.BytesIO()
    np.savez(buffer, meta=np.frombuffer(b"[1, 2]", np.uint8))
    cases["metadata not an object"] = buffer.getvalue()
    buffer = io.BytesIO()
    np.savez(buffer, x=np.zeros(3))
    cases["no metadata"] = buffer.getvalue()
    return cases


def test_corrupt_checkpoints_are_refused_and_left_alone(whole, tmp_path):
    config = run.resolve(json.loads((whole / "config.json").read_text()))
    for label, data in _garbled(_checkpoint(whole)).items():
        out = tmp_path / label.replace(" ", "_")
        out.mkdir()
        (out / "config.json").write_text((whole / "config.json").read_text())
        (out / "checkpoint.npz").write_bytes(data)
        with pytest.raises(ValueError, match="corrupt|does not match") as info:
            run.tune(config, out, resume=True, progress=False)
        assert "\n" not in str(info.value), label
        # refused, not restarted: nothing written, the evidence kept
        assert (out / "checkpoint.npz").read_bytes() == data, label
        assert not (out / "result.json").exists(), label
    code, err = _cli_err(["tune", "--out", str(out), "--resume", "--no-progress"])
    assert code == 2 and err.count("\n") == 1 and "corrupt" in err, err


def _cli_err(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(argv)
    return code, err.getvalue()


def test_a_checkpoint_of_another_config_is_refused(whole, tmp_path):
    (tmp_path / "checkpoint.npz").write_bytes(_checkpoint(whole))
    code, err = _cli_err(
        ["tune", "--preset", "quick", "--out", str(tmp_path), "--resume", "--no-progress"]
    )
    assert code == 2 and err.count("\n") == 1 and "written for another config" in err, err
    assert not (tmp_path / "result.json").exists()
    # a corrupt config.json (the saved config a bare --resume reads) is one line too
    (tmp_path / "config.json").write_text('{"seed": ')
    code, err = _cli_err(["tune", "--out", str(tmp_path), "--resume", "--no-progress"])
    assert code == 2 and err.count("\n") == 1 and "config.json is corrupt" in err, err


def test_a_crash_inside_a_save_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoint.npz"
    meta = {
        "format": checkpoint.FORMAT,
        "config_hash": "h",
        "phase": "pso",
        "result": None,
        "history": [],
    }
    checkpoint.save(path, meta, {"pso": (np.arange(3.0),)})
    before = path.read_bytes()

    def crash(src, dst):
        raise OSError("killed between write and rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="between write and rename"):
        checkpoint.save(path, {**meta, "more": 1}, {"pso": (np.arange(5.0),)})
    assert path.read_bytes() == before  # the reader never sees a half-written file
    loaded, arrays = checkpoint.load(path, "h")
    assert loaded == meta
    np.testing.assert_array_equal(arrays["pso/0"], np.arange(3.0))
    monkeypatch.undo()
    run.write_atomic(tmp_path / "result.json", '{"a": 1}')
    assert json.loads((tmp_path / "result.json").read_text()) == {"a": 1}
    # the crashed save removed its temporary file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.npz", "result.json"]


# --- the tuners never return worse than their start -----------------------------------------------

D = 3  # fixed shapes: one compilation per test, the problems vary as traced data


def _bumpy(x, p):
    """A random non-convex function on R^3: a shifted, scaled quadratic plus sine ripples."""
    centre, scale, amp, freq = p[:D], p[D : 2 * D], p[2 * D], p[2 * D + 1]
    return jnp.sum(scale * (x - centre) ** 2) + amp * jnp.sum(jnp.sin(freq * x))


PROBLEMS = st.tuples(
    st.lists(st.floats(-1.5, 1.5), min_size=D, max_size=D),
    st.lists(st.floats(0.01, 50.0), min_size=D, max_size=D),
    st.floats(0.0, 3.0),
    st.floats(0.5, 20.0),
).map(lambda t: jnp.asarray([*t[0], *t[1], t[2], t[3]]))
POINTS = st.lists(st.floats(-1.0, 1.0), min_size=D, max_size=D).map(jnp.asarray)

_SWARM = pso.pso(5, -jnp.ones(D), jnp.ones(D))


@jax.jit
def _swarm_from(p, start, seed, params):
    key = jax.random.key(seed)
    state = pso.place(_SWARM.init(key, params), start[None])
    fitness = jax.vmap(lambda x: _bumpy(x, p))
    return pso.run(_SWARM, params, fitness, jax.random.fold_in(key, 1), state, 4)[0]


@settings(max_examples=25, deadline=None, database=None)
@given(
    PROBLEMS,
    POINTS,
    st.integers(0, 2**31),
    st.tuples(st.floats(-0.5, 1.2), st.floats(0.0, 3.0), st.floats(0.0, 3.0), st.floats(0.05, 1)),
)
def test_swarm_is_never_worse_than_its_start(p, start, seed, params):
    state = _swarm_from(p, start, seed, pso.PSOParams(*params))
    assert float(state.global_fitness) <= _rounding(_bumpy(start, p))
    np.testing.assert_allclose(
        float(_bumpy(state.global_position, p)), float(state.global_fitness), rtol=1e-9, atol=1e-12
    )
    assert np.all(np.abs(np.asarray(state.position)) <= 1.0)


@settings(max_examples=15, deadline=None, database=None)
@given(
    PROBLEMS,
    POINTS,
    st.floats(1e-3, 2.0),
    st.floats(0.01, 100.0),
    st.integers(1, 6),
    st.booleans(),
)
def test_gradient_tuner_is_never_worse_than_its_start(p, start, lr, clip, steps, validated):
    def loss(theta):
        return _bumpy(theta, p)

    def shifted(theta):  # a validation loss that disagrees with the training loss
        return _bumpy(theta + 0.3, p)

    chosen = jax.jit(shifted if validated else loss)
    settings_ = gradient.GradientSettings(steps=steps, learning_rate=lr, clip_norm=clip, chunk=2)
    theta, value, _ = gradient.minimize(loss, start, settings_, shifted if validated else None)
    assert float(chosen(theta)) <= _rounding(chosen(start))
    np.testing.assert_allclose(float(chosen(theta)), float(value), rtol=1e-9, atol=1e-12)


def _rounding(f):
    """``f`` plus rounding: the tuners compile the loss in their own programs, whose rounding
    may differ from a separate evaluation by a few ulps of the loss's largest term (up to
    ≈ 10³ here), which can be many ulps of ``f`` when the terms cancel."""
    f = float(f)
    return f + 1e-12 * (1.0 + abs(f))


# --- NaN-free tuning steps ------------------------------------------------------------------------


def test_a_gradient_step_and_a_swarm_generation_run_under_debug_nans():
    config = run.resolve(
        {
            "example": "3.3",
            "controller": "intermediate_point",
            # starts turned up to 3 rad away: some scenarios go 5 cm beyond their start's
            # error, diverged (the penalty path), some do not (the plain gradient)
            "scenarios": {"n_train": 4, "n_validation": 2, "q0_box": [0.2, 0.2, 3.0]},
            "criteria": {"bound": 0.05},
            "objective": {"smoothness": 1e-3},
        }
    )
    problem = run.build(config)
    param = problem.param
    with jax.debug_nans(True):
        tuner = gradient.gradient_tuner(
            lambda th, k: problem.surrogate(param.gains(th), k), stepwise=True
        )
        state, losses = tuner.run(tuner.init(param.theta(param.template)), 1)
        assert np.all(np.isfinite(losses)) and np.all(np.isfinite(state.theta))
        lower, upper = param.box_bounds
        swarm = pso.pso(3, lower, upper)
        fitness = jax.vmap(lambda b: problem.train(param.gains_from_box(b)))
        key = jax.random.key(0)
        s0 = pso.place(swarm.init(key, pso.PSOParams()), param.box(param.template)[None])
        s1, (best, mean) = pso.run(swarm, pso.PSOParams(), fitness, key, s0, 1)
        assert np.isfinite(float(best[0])) and np.isfinite(float(mean[0]))
    q, diverged = (
        np.asarray(x) for x in problem.values(problem.setup.gains, problem.sets.train)[1]
    )
    costs = q[:, goals.QUANTITIES.index("cost")]
    assert np.any(diverged) and np.any(~diverged), (costs, diverged)


# --- Monte Carlo: diverged scenarios are failures, reported by index ------------------------------


def test_montecarlo_cli_reports_every_diverged_scenario_by_index(tmp_path):
    path = tmp_path / "mc.toml"
    path.write_text(
        "[study]\nexample = '3.9'\nn_scenarios = 20\nseed = 1\nchunk_size = 8\n"
        "[scenarios]\nq0_box = [0.6, 0.6, 3.0]\n[criteria]\nbound = 0.1\ntolerance = 0.05\n"
    )
    out = tmp_path / "out"
    code, _ = _quiet(["montecarlo", "--config", str(path), "--out", str(out), "--no-plots"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    metrics = np.load(out / "metrics.npz")
    assert metrics["index"].tolist() == list(range(20))  # every scenario has its row
    diverged = np.flatnonzero(metrics["diverged"])
    assert 0 < diverged.size < 20 and summary["n_diverged"] == diverged.size
    assert set(diverged) <= set(summary["failure_indices"])
    assert summary["failure_indices"] == np.flatnonzero(~metrics["success"]).tolist()
    assert summary["n_failures"] == len(summary["failure_indices"])
