import os
from pathlib import Path

import jax
import pytest

from tests import tuning_alias

tuning_alias.install()  # tuning.X is diffwmr_tuning.X (tests/tuning_alias.py)

jax.config.update("jax_enable_x64", True)
# Compiled programs are shared across tests (and runs) through JAX's persistent cache: many
# tests build the same rollouts as fresh closures, which the in-memory cache cannot match.
# Every program is kept, the small ones too: the suite's ~5000 eager operations (e.g. a
# `multiply` of one shape) took 136 s of compiles, recompiled in every file and worker.
# The commands that tests run, in this process or in others, keep to it too: they would
# otherwise turn to the user's cache (diffwmr._xla.use_compilation_cache), whose state would
# then decide how long the suite takes.
CACHE = str(Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax")
os.environ["JAX_COMPILATION_CACHE_DIR"] = CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
jax.config.update("jax_compilation_cache_dir", CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


# How the default suite compiles (it checks what programs compute, not how fast they run):
# LLVM at -O0, XLA:CPU's classic loop emitters instead of its MLIR fusion emitters, and its
# fast-compile preset. Measured (2 cores, cold cache): the default suite 356 s at -O0 alone,
# 288 s with all three; the gradient and vmapped rollouts of four book examples compiled in
# 4.1 s at -O0, 2.0 s with all three. The book examples' trajectories are those of -O0 to
# ≤ 2e-14 and of XLA's default to ≤ 1e-13 (rounding), except example 3.14's, whose PSO
# search each step picks another particle after a rounding difference (2 cm apart).
FAST_COMPILE = (
    "--xla_backend_optimization_level=0",
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE",
)


def _known_flags(flags):
    """Those of ``flags`` that the installed jaxlib knows: XLA aborts the process on an
    unknown flag, so they are tried once in a child process (≈ 2 s; one at a time, side by
    side, if not all are known) and the answer kept in the pytest cache for this jaxlib."""
    import json
    import subprocess
    import sys

    import jaxlib

    store = Path(CACHE).parent / "diffwmr-xla-flags.json"
    try:
        known = json.loads(store.read_text())
    except (OSError, ValueError):
        known = {}
    key = f"{jaxlib.__version__} {' '.join(flags)}"
    if key not in known:

        def probe(tried):
            return subprocess.Popen(
                [sys.executable, "-c", "import jax; jax.devices()"],
                env={**os.environ, "XLA_FLAGS": " ".join(tried), "JAX_PLATFORMS": "cpu"},
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )

        if probe(flags).wait() == 0:
            known[key] = list(flags)
        else:
            probes = [probe([flag]) for flag in flags]
            known[key] = [flag for flag, child in zip(flags, probes) if child.wait() == 0]
        store.parent.mkdir(parents=True, exist_ok=True)
        store.write_text(json.dumps(known))
    return known[key]


def pytest_configure(config):
    """Compile with :data:`FAST_COMPILE` (those the installed jaxlib knows). A run that
    selects the slow tests (``-m slow``: long computations, where -O0 code costs more than it
    saves) and ``DIFFWMR_TEST_OPTIMIZE=1`` keep XLA's default; the benchmarks
    (experiments/bench) always do. Set before JAX starts its backend (pytest-xdist's workers
    inherit it); tests that start processes with their own XLA_FLAGS add
    ``$DIFFWMR_TEST_XLA_FLAGS``."""
    marks = config.getoption("markexpr", "") or ""
    slow = "slow" in marks and "not slow" not in marks
    optimize = slow or os.environ.get("DIFFWMR_TEST_OPTIMIZE") == "1"
    if "DIFFWMR_TEST_XLA_FLAGS" not in os.environ:  # (a worker has its controller's)
        flags = "" if optimize else " ".join(_known_flags(FAST_COMPILE))
        os.environ["DIFFWMR_TEST_XLA_FLAGS"] = flags  # for the processes that tests start
        if flags and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
            os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()


# The test files that take longest (measured), longest first. pytest-xdist gives each file
# whole to one worker (--dist loadfile), in collection order (--no-loadscope-reorder): the
# longest first, the two workers end within a short file of each other.
LONGEST_FIRST = (
    "test_singular.py",
    "test_tracking.py",
    "test_tuning.py",
    "test_book_examples.py",
    "test_tuning_run.py",
    "test_montecarlo.py",
    "test_runs_reliability.py",
    "test_identify.py",
    "test_metrics.py",
    "test_pose.py",
    "test_velocity_profile.py",
    "test_adjoint.py",
    "test_leaderboard.py",
    "test_montecarlo_store.py",
    "test_simulate.py",
    "test_hostile.py",
    "test_hostile3.py",
    "test_fuzzy.py",
    "test_path.py",
    "test_workflow.py",
    "test_mpc.py",
    "test_math.py",
    "test_readme.py",
    "test_scenarios.py",
    "test_rosbag.py",
)


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file


@pytest.fixture
def fd():
    """Central finite difference of a scalar function along every leaf element."""
    import jax.numpy as jnp
    import numpy as np

    def grad_fd(f, x, h=1e-6):
        leaves, treedef = jax.tree_util.tree_flatten(x)
        grads = []
        for i, leaf in enumerate(leaves):
            leaf = np.asarray(leaf, dtype=float)
            g = np.zeros_like(leaf)
            for j in np.ndindex(leaf.shape):

                def shifted(delta):
                    moved = leaf.copy()
                    moved[j] += delta
                    new = list(leaves)
                    new[i] = jnp.asarray(moved)
                    return float(f(jax.tree_util.tree_unflatten(treedef, new)))

                g[j] = (shifted(h) - shifted(-h)) / (2 * h)
            grads.append(g)
        return jax.tree_util.tree_unflatten(treedef, grads)

    return grad_fd


@pytest.fixture
def on_cpu_devices():
    """``run(script, n)``: run the Python ``script`` in a fresh process whose XLA:CPU has
    ``n`` devices, from the repository root (``tests`` importable)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]

    def run(script, n):
        env = dict(
            os.environ,
            XLA_FLAGS=os.environ["DIFFWMR_TEST_XLA_FLAGS"]
            + f" --xla_force_host_platform_device_count={n}",
            JAX_PLATFORMS="cpu",
            PYTHONPATH=str(root),
        )
        subprocess.run([sys.executable, "-c", script], env=env, cwd=root, check=True, timeout=300)

    return run


RELEASE_ABOVE = 512 << 20  # bytes resident


def _resident():
    """This process's resident memory (bytes), from /proc; where there is none, more than
    :data:`RELEASE_ABOVE` (every file's programs are then dropped)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return RELEASE_ABOVE + 1


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """A test file's compiled programs are dropped from memory when it ends, if the worker
    holds more than :data:`RELEASE_ABOVE` (the next file finds them, if it needs them, in
    the persistent cache): a worker's memory stays about that of one file, not of every file
    it ran, and below that the next files keep the small programs they share."""
    yield
    if _resident() > RELEASE_ABOVE:
        jax.clear_caches()
