"""Several processes, one study, on JAX's multi-controller runtime (gloo collectives on CPU):
2 processes × 1 device give the numbers of 1 process × 2 devices, a process that dies makes
the others fail instead of hang, a CLI study killed on every process resumes, and the flags
and environment are checked."""

import argparse
import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from diffwmr import distributed

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 240  # s: the bound on every process

WORKER = textwrap.dedent(
    """
    import argparse, os, sys
    rank, nproc, port, out, mode = sys.argv[1:]
    rank, nproc = int(rank), int(nproc)
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from diffwmr import distributed
    distributed.initialize(argparse.Namespace(
        coordinator=f"127.0.0.1:{port}", num_processes=nproc, process_id=rank,
        distributed_timeout=5))
    if mode == "die" and rank == 1:
        os._exit(3)  # dies after joining, before the study
    from diffwmr import montecarlo as mc, scenarios
    from tests.test_montecarlo import SETUP, SPEC, CRIT
    from tests.test_tuning import short_setup
    from tuning import objectives
    r = mc.run(SETUP, SPEC, n=37, seed=5, criteria=CRIT, chunk_size=8)
    setup = short_setup()
    batch = scenarios.sample(scenarios.ScenarioSpec(q0_box=(0.2, 0.2, 0.3)), setup, 3, 7)
    objective = objectives.Objective(ise_heading=0.1, aggregate="cvar", alpha=0.6)
    J = objectives.objective_fn(setup, objective, batch)
    factors = jax.numpy.array([1.0, 0.8, 1.3, 0.6])  # a swarm of four gain sets
    swarm = jax.tree_util.tree_map(lambda g: g * factors, setup.gains)
    values = jax.jit(jax.vmap(J))(swarm)
    np.savez(f"{out}_{rank}.npz", success=r.success, diverged=r.diverged,
             swarm=np.asarray(values), devices=jax.device_count(), **r.metrics)
    """
)


def _xla_flags(devices):
    """XLA_FLAGS for a process with ``devices`` CPU devices (and the suite's compile flags)."""
    compile_flags = os.environ["DIFFWMR_TEST_XLA_FLAGS"]
    return f"{compile_flags} --xla_force_host_platform_device_count={devices}"


def _port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(script, rank, nproc, port, out, mode, devices):
    env = dict(os.environ, PYTHONPATH=str(ROOT), DIFFWMR_XLA_FLAGS="0",
               XLA_FLAGS=_xla_flags(devices))
    return subprocess.Popen(
        [sys.executable, str(script), str(rank), str(nproc), str(port), str(out), mode],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def _finish(process, timeout=TIMEOUT):
    try:
        output, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        output, _ = process.communicate()
        pytest.fail(f"a process ran past {timeout} s:\n{output[-3000:]}")
    return process.returncode, output


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Start, all at once: 1 process × 2 devices, 2 processes × 1 device, and 2 processes
    of which process 1 dies after joining; the exit codes and outputs of each."""
    tmp = tmp_path_factory.mktemp("distributed")
    script = tmp / "worker.py"
    script.write_text(WORKER)
    ok_port, die_port = _port(), _port()
    started = {
        "one": [_start(script, 0, 1, _port(), tmp / "one", "ok", 2)],
        "two": [_start(script, r, 2, ok_port, tmp / "two", "ok", 1) for r in range(2)],
        "die": [_start(script, r, 2, die_port, tmp / "die", "die", 1) for r in range(2)],
    }
    return tmp, {k: [_finish(p) for p in ps] for k, ps in started.items()}


@pytest.mark.slow  # three processes, about 100 s on two shared cores; one process: test_montecarlo
def test_two_processes_give_the_numbers_of_two_devices_in_one(runs):
    tmp, done = runs
    for rc, output in done["one"] + done["two"]:
        assert rc == 0, output[-3000:]
    one = np.load(tmp / "one_0.npz")
    assert int(one["devices"]) == 2
    for rank in range(2):  # every process gets the whole result
        two = np.load(tmp / f"two_{rank}.npz")
        assert int(two["devices"]) == 2
        np.testing.assert_array_equal(two["success"], one["success"])
        np.testing.assert_array_equal(two["diverged"], one["diverged"])
        assert 0 < one["success"].sum() < one["success"].size  # the study discriminates
        for name in ("rms_error", "max_error", "final_position_error", "settling_time"):
            np.testing.assert_allclose(two[name], one[name], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(two["swarm"], one["swarm"], rtol=1e-12)
        assert np.unique(one["swarm"]).size == 4  # four different objective values


@pytest.mark.slow
def test_a_process_that_dies_makes_the_others_fail_not_hang(runs):
    _, done = runs
    (rc0, output0), (rc1, _) = done["die"]
    assert rc1 == 3
    assert rc0 != 0  # process 0 stopped, within TIMEOUT (else _finish failed the test)
    assert "another task died" in output0 or "unhealthy" in output0, output0[-3000:]


def _args(**kw):
    return argparse.Namespace(**{"coordinator": None, "num_processes": None,
                                 "process_id": None, **kw})


def test_settings_from_flags_or_environment_and_their_errors():
    assert distributed.settings(_args(), {}) is None
    given = _args(coordinator="h:1234", num_processes=4, process_id=3)
    assert distributed.settings(given, {}) == ("h:1234", 4, 3)
    env = {"DIFFWMR_COORDINATOR": "node0:99", "DIFFWMR_NUM_PROCESSES": "8",
           "DIFFWMR_PROCESS_ID": "5"}
    assert distributed.settings(_args(), env) == ("node0:99", 8, 5)
    assert distributed.settings(_args(process_id=1), env) == ("node0:99", 8, 1)  # flag first
    with pytest.raises(ValueError, match="--num-processes, --process-id"):
        distributed.settings(_args(coordinator="h:1"), {})
    with pytest.raises(ValueError, match="DIFFWMR_PROCESS_ID must be an integer"):
        distributed.settings(_args(), env | {"DIFFWMR_PROCESS_ID": "x"})
    for bad, match in (
        (dict(coordinator="nohost", num_processes=2, process_id=0), "HOST:PORT"),
        (dict(coordinator="h:0", num_processes=2, process_id=0), "HOST:PORT"),
        (dict(coordinator="h:1", num_processes=0, process_id=0), "num-processes"),
        (dict(coordinator="h:1", num_processes=2, process_id=2), r"process-id must be in \[0, 1\]"),
    ):
        with pytest.raises(ValueError, match=match):
            distributed.settings(_args(**bad), {})
    # one process, or no cluster to detect: nothing is started
    assert distributed.initialize(_args(coordinator="h:1", num_processes=1, process_id=0), {}) == 1
    assert distributed.initialize(_args(), {"SLURM_STEP_NUM_TASKS": "1"}) == 1
    assert distributed._in_cluster({"SLURM_STEP_NUM_TASKS": "4"})
    with pytest.raises(ValueError, match="distributed-timeout"):
        distributed.initialize(_args(distributed_timeout=0), {})


CLI_WORKER = textwrap.dedent(
    """
    import os, signal, sys
    rank, nproc, port, out, config, mode = sys.argv[1:]
    import jax
    jax.config.update("jax_enable_x64", True)
    from diffwmr import montecarlo as mc
    from diffwmr.montecarlo import resume
    from tests.test_montecarlo import CRIT, SETUP, SPEC
    make = mc.study_from_config
    mc.study_from_config = lambda *a: make(*a)._replace(setup=SETUP, spec=SPEC, criteria=CRIT)
    save = resume.Checkpoint.save
    def saving(self, k, values):  # process 0 writes the checkpoint
        save(self, k, values)
        if mode == "kill" and k == 1:
            os.kill(os.getpid(), signal.SIGKILL)
    resume.Checkpoint.save = saving
    from diffwmr_cli import main
    flags = [] if nproc == "1" else [
        "--coordinator", f"127.0.0.1:{port}", "--num-processes", nproc, "--process-id", rank,
        "--distributed-timeout", "5"]
    sys.exit(main(["montecarlo", "--config", config, "--out", out, "--no-plots",
                   "--no-progress", *flags, *(["--resume"] if mode == "resume" else [])]))
    """
)


@pytest.mark.slow
def test_cli_on_two_processes_killed_then_resumed_gives_the_one_process_study(tmp_path):
    script, config = tmp_path / "cli_worker.py", tmp_path / "study.toml"
    script.write_text(CLI_WORKER)
    config.write_text("[study]\nn_scenarios = 37\nseed = 5\nchunk_size = 8\n")

    def launch(nproc, out, mode):
        port = _port()
        env = dict(os.environ, PYTHONPATH=str(ROOT), DIFFWMR_XLA_FLAGS="0",
                   XLA_FLAGS=_xla_flags(1))
        return [subprocess.Popen(
            [sys.executable, str(script), str(r), str(nproc), str(port), str(out), str(config),
             mode], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True) for r in range(nproc)]

    one, two = tmp_path / "one", tmp_path / "two"
    runs = launch(1, one, "ok") + launch(2, two, "kill")
    (rc_one, output), (rc0, _), (rc1, output1) = [_finish(p) for p in runs]
    assert rc_one == 0, output[-3000:]
    assert rc0 == -9 and rc1 != 0, output1[-3000:]  # process 1 did not wait forever
    saved = sorted(p.name for p in (two / "checkpoint" / "1").glob("chunk_*"))
    assert saved == ["chunk_00000000.npz", "chunk_00000001.npz"]
    assert not (two / "summary.json").exists()
    for rc, output in [_finish(p) for p in launch(2, two, "resume")]:
        assert rc == 0, output[-3000:]
    summary = json.loads((two / "summary.json").read_text())
    expected = json.loads((one / "summary.json").read_text())
    assert (summary["processes"], summary["devices"]) == (2, 2)
    assert summary["failure_indices"] == expected["failure_indices"]
    assert summary["n_diverged"] == expected["n_diverged"]
    with np.load(two / "metrics.npz") as a, np.load(one / "metrics.npz") as b:
        for name in ("success", "diverged"):
            np.testing.assert_array_equal(a[name], b[name])
        for name in ("rms_error", "max_error", "final_position_error", "settling_time"):
            np.testing.assert_allclose(a[name], b[name], rtol=1e-12, atol=1e-12)


TUNE_CONFIG = """
seed = 3
[scenarios]
n_train = 6
n_validation = 4
q0_box = [0.2, 0.2, 0.3]
[validation]
n_scenarios = 8
[tuner]
method = "hybrid"
checkpoint_every = 0
[tuner.pso]
particles = 4
generations = 2
chunk = 1
[tuner.gradient]
steps = 2
chunk = 1
"""


@pytest.mark.slow  # three processes each tuning; one process on two devices: test_tuning
def test_tune_on_two_processes_gives_the_tune_of_two_devices_in_one(tmp_path):
    config = tmp_path / "tune.toml"
    config.write_text(TUNE_CONFIG)

    def launch(nproc, devices, out):
        port = _port()
        env = dict(os.environ, PYTHONPATH=str(ROOT), DIFFWMR_XLA_FLAGS="0", JAX_ENABLE_X64="1",
                   DIFFWMR_COMPILATION_CACHE="0",
                   XLA_FLAGS=_xla_flags(devices))
        env.pop("JAX_COMPILATION_CACHE_DIR")  # each process compiles its own programs
        flags = [] if nproc == 1 else ["--coordinator", f"127.0.0.1:{port}", "--num-processes",
                                       str(nproc), "--distributed-timeout", "30"]
        return [subprocess.Popen(
            [sys.executable, "-m", "diffwmr_cli", "tune", "--config", str(config), "--out",
             str(out), "--no-progress", *flags, *(["--process-id", str(r)] if flags else [])],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            for r in range(nproc)]

    one, two = tmp_path / "one", tmp_path / "two"
    outputs = []
    # three processes each compiling a whole tune: 2–4 min on two shared cores
    for rc, output in [_finish(p, 3 * TIMEOUT) for p in launch(1, 2, one) + launch(2, 1, two)]:
        assert rc == 0, output[-3000:]
        outputs.append(output)
    outputs = outputs[1:]  # the two processes' outputs
    a, b = (json.loads((d / "result.json").read_text()) for d in (two, one))
    assert a["gains"] == pytest.approx(b["gains"], rel=1e-12, abs=1e-12)
    costs = [[r["loss"] for r in x["history"]] for x in (a, b)]
    assert len(costs[0]) == 4 and np.allclose(costs[0], costs[1], rtol=1e-12, atol=0)
    assert a["study"]["tuned"] == b["study"]["tuned"] and a["selected"] == b["selected"]
    assert sorted(p.name for p in two.iterdir() if p.suffix == ".json") == [
        "config.json", "result.json"]  # process 0 wrote the results, process 1 nothing here
    assert "wrote" in outputs[0] and "wrote" not in outputs[1]  # process 0 reports
