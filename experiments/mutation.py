"""A mutation check of the modules that decide users' answers (issue 44).

Each mutant is one small plausible bug — a sign, an off-by-one, ``<`` for ``<=``, a dropped
wrap — in goals, selection, statistics, metrics, identification, actuators or integrators.
First the listed test files run once unmutated: a test that fails there (a baseline
failure, not the mutant's doing) is deselected from every mutant's run and named in the
table. For each mutant, the script puts it into the working tree, runs the test files it
names (``python -m pytest -n 0 -x -q FILES``, the default suite's marks) and restores the
module in a ``finally`` (its bytes and its modification time). A mutant is *killed* when a
test fails and *survives* when they all pass; a snippet that is not found exactly once is an
*error* (the module changed: update the snippet). The table goes to
``experiments/mutation_results.md``.

    python -m experiments.mutation                 # every mutant (minutes of CPU)
    python -m experiments.mutation --only NAME …   # some of them
    python -m experiments.mutation --list
    python -m experiments.mutation --without tests/test_user_answers.py   # what it adds

Run it from the repository root with the project's environment, alone: it edits the tree
while its tests run. The compiled bytecode of the runs goes to a temporary prefix
(``PYTHONPYCACHEPREFIX``), so no mutant's bytecode outlives it.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "mutation_results.md"
TIMEOUT_S = 900


class Mutant(NamedTuple):
    name: str
    path: str  # relative to the repository root
    original: str  # must occur exactly once in the module
    replacement: str
    tests: tuple  # test files (relative to the root) that must kill it
    why: str  # what a user would read wrong


ANSWERS = "tests/test_user_answers.py"

MUTANTS = (
    Mutant(
        "late_cvar_tail",
        "tuning/goals.py",
        'tail = objectives.aggregate(late, "cvar", goals.alpha, where=regular)',
        'tail = objectives.aggregate(late, "cvar", 1.0 - goals.alpha, where=regular)',
        (ANSWERS, "tests/test_goals.py"),
        "the exact late_cvar averages the 1 − α share instead of the α tail",
    ),
    Mutant(
        "regression_late_error_clause",
        "diffwmr/montecarlo/stats.py",
        "        or significantly_larger_late_error(comparison)\n",
        "",
        (ANSWERS, "tests/test_goals.py"),
        "a significantly larger p95 late error no longer refuses tuned gains",
    ),
    Mutant(
        "criterion_heading_unwrapped",
        "diffwmr/running.py",
        "return dx * dx + dy * dy, wrap_angle(ref.phi - q[2])",
        "return dx * dx + dy * dy, ref.phi - q[2]",
        (ANSWERS, "tests/test_metrics.py"),
        "a robot 0.1 rad off across ±π reads 6.18 rad off and fails",
    ),
    Mutant(
        "paired_difference_sign",
        "diffwmr/montecarlo/stats.py",
        "(y.astype(float) - x.astype(float) for _, x, y in flags())",
        "(x.astype(float) - y.astype(float) for _, x, y in flags())",
        (ANSWERS, "tests/test_montecarlo.py"),
        "the paired success difference reports a − b as b − a",
    ),
    Mutant(
        "laplace_degrees_of_freedom",
        "diffwmr/identify/fitting.py",
        "dof = 3 * float(mask.sum()) - len(names)",
        "dof = float(mask.sum()) - len(names)",
        (ANSWERS,),
        "the Laplace σ about √3 too wide",
    ),
    Mutant(
        "success_tolerance_strict",
        "diffwmr/metrics.py",
        "    inside = e.position <= criteria.tolerance\n",
        "    inside = e.position < criteria.tolerance\n",
        (ANSWERS, "tests/test_metrics.py"),
        "a stored run exactly at the tolerance fails",
    ),
    Mutant(
        "running_success_tolerance_strict",
        "diffwmr/metrics.py",
        "inside = totals.late_error <= c.tolerance",
        "inside = totals.late_error < c.tolerance",
        (ANSWERS, "tests/test_metrics.py"),
        "a study's run exactly at the tolerance fails",
    ),
    Mutant(
        "goal_success_tolerance_strict",
        "tuning/goals.py",
        "inside = late <= criteria.tolerance",
        "inside = late < criteria.tolerance",
        (ANSWERS, "tests/test_goals.py"),
        "the tuner's success goal differs from the study's at the tolerance",
    ),
    Mutant(
        "goal_heading_judged_strict",
        "tuning/goals.py",
        "inside = inside & (heading <= criteria.heading_tolerance)",
        "inside = inside & (heading < criteria.heading_tolerance)",
        (ANSWERS, "tests/test_goals.py"),
        "the tuner's success goal differs from the study's at the heading tolerance",
    ),
    Mutant(
        "cvar_tail_count_off_by_one",
        "diffwmr/metrics.py",
        "return max(1, min(int(n), math.ceil((1.0 - alpha) * n - 1e-9)))",
        "return max(1, min(int(n), math.ceil((1.0 - alpha) * n - 1e-9) + 1))",
        (ANSWERS, "tests/test_metrics.py"),
        "every CVaR averages one run too many",
    ),
    Mutant(
        "goal_quantile_index",
        "tuning/goals.py",
        "    pos = level * (n - 1)\n",
        "    pos = level * n\n",
        ("tests/test_goals.py",),
        "the late_p95 goal reads another percentile than the study's",
    ),
    Mutant(
        "study_quantile_index",
        "diffwmr/montecarlo/stats.py",
        "    h = (count - 1) * q\n",
        "    h = count * q\n",
        ("tests/test_montecarlo.py",),
        "a study's percentiles are not NumPy's",
    ),
    Mutant(
        "discordant_counts_swapped",
        "diffwmr/montecarlo/stats.py",
        '"only_a": sum(int(np.count_nonzero(x & ~y))',
        '"only_a": sum(int(np.count_nonzero(y & ~x))',
        (ANSWERS, "tests/test_montecarlo.py"),
        "comparison.json's only_a counts the runs only b passed",
    ),
    Mutant(
        "significance_both_ends",
        "diffwmr/montecarlo/stats.py",
        "and (lo > 0 or hi < 0):",
        "and (lo > 0 and hi < 0):",
        (ANSWERS, "tests/test_montecarlo.py"),
        "no paired difference is ever called significant",
    ),
    Mutant(
        "reversed_threshold",
        "diffwmr/montecarlo/stats.py",
        "int(np.count_nonzero(x > REVERSED_HEADING))",
        "int(np.count_nonzero(x > REVERSED_HEADING / 2))",
        (ANSWERS, "tests/test_goals.py"),
        "runs ending π/4 off are counted as tracking in reverse",
    ),
    Mutant(
        "wilson_centre",
        "diffwmr/montecarlo/stats.py",
        "centre = (p + z * z / (2 * n)) / (1 + z * z / n)",
        "centre = (p + z * z / n) / (1 + z * z / n)",
        ("tests/test_montecarlo.py",),
        "the success rate's interval is off centre",
    ),
    Mutant(
        "selection_book_misses_too",
        "tuning/report.py",
        'no_worse = row["tuned_normalised"] <= row["book_normalised"] + goals.SLACK',
        'no_worse = row["tuned_normalised"] < row["book_normalised"]',
        ("tests/test_goals.py",),
        "tuned gains as good as the book's on a goal both miss are refused",
    ),
    Mutant(
        "zero_threshold_floor",
        "tuning/goals.py",
        "    floor = 0.5 / n\n",
        "    floor = 1.0 / n\n",
        ("tests/test_goals.py",),
        "one diverged scenario against a zero threshold reads as met",
    ),
    Mutant(
        "divergence_nan",
        "diffwmr/metrics.py",
        "return ~finite | ~(max_error <= start_error + bound)",
        "return ~finite | (max_error > start_error + bound)",
        (ANSWERS, "tests/test_metrics.py"),
        "a run whose error is NaN is not counted as diverged",
    ),
    Mutant(
        "lag_exponent",
        "diffwmr/actuators.py",
        "jnp.exp(-h / jnp.where(active, tau, 1.0))",
        "jnp.exp(-jnp.where(active, tau, 1.0) / h)",
        ("tests/test_orientation.py",),
        "the command filter's time constant is dt² / τ",
    ),
    Mutant(
        "delay_off_by_one",
        "diffwmr/actuators.py",
        "zip(queue[j], u))",
        "zip(queue[j - 1], u))",
        (ANSWERS,),
        "a delay of n steps applies the command n − 1 steps late",
    ),
    Mutant(
        "rate_limit_per_step",
        "diffwmr/actuators.py",
        "jnp.clip(c - p, -r * dt, r * dt)",
        "jnp.clip(c - p, -r, r)",
        ("tests/test_orientation.py",),
        "a rate limit per second acts per step",
    ),
    Mutant(
        "rk4_weights",
        "diffwmr/integrators.py",
        "a + 2.0 * b + 2.0 * c + d",
        "a + 2.0 * b + c + 2.0 * d",
        ("tests/test_models.py",),
        "RK4 is not fourth order",
    ),
    Mutant(
        "rk4_stage",
        "diffwmr/integrators.py",
        "k3 = f(_axpy(0.5 * dt, k2, q), u)",
        "k3 = f(_axpy(0.5 * dt, k1, q), u)",
        (ANSWERS, "tests/test_models.py"),
        "RK4's third stage from the first slope",
    ),
    Mutant(
        "fit_heading_unwrapped",
        "diffwmr/identify/fitting.py",
        "wrap_angle(predicted[:, 2:] - q[:, 2:])",
        "(predicted[:, 2:] - q[:, 2:])",
        (ANSWERS,),
        "a log whose yaw is reported in (−π, π] is fitted wrong",
    ),
    Mutant(
        "arc_chord_angle",
        "diffwmr/plant.py",
        "    half = 0.5 * omega * h\n",
        "    half = omega * h\n",
        ("tests/test_plant.py",),
        "the exact integrator's arc bends twice as far as the robot turns",
    ),
    Mutant(
        "wheel_limit_one_wheel",
        "diffwmr/actuators.py",
        "rates = tuple(jnp.clip(w, -m, m) for w, m in zip(rates, top))",
        "rates = (jnp.clip(rates[0], -top[0], top[0]), rates[1])",
        ("tests/test_plant.py",),
        "wheel_speed_max holds the right wheel only",
    ),
    Mutant(
        "divergence_without_start_error",
        "diffwmr/metrics.py",
        "return ~finite | ~(max_error <= start_error + bound)",
        "return ~finite | ~(max_error <= bound)",
        ("tests/test_hostile4.py",),
        "a run from 5 m that converges is called diverged under a 2 m bound",
    ),
    Mutant(
        "continuous_goal_floor",
        "tuning/goals.py",
        "            hard[name] = values[name] / threshold\n",
        "            hard[name] = values[name] / jnp.maximum(threshold, floor)\n",
        ("tests/test_hostile4.py",),
        "late_p95 = 0.0001 reads as met at 2.3 mm (the rate's 0.5/n floor on metres)",
    ),
    Mutant(
        "feasibility_any_peak_passes",
        "diffwmr/feasibility.py",
        "return self.limit is not None and self.peak > self.limit",
        "return self.limit is not None and self.peak > 2 * self.limit",
        ("tests/test_setup.py",),
        "a reference needing 9.8 rad/s passes a 7 rad/s wheel limit",
    ),
    Mutant(
        "jump_heading_unwrapped",
        "diffwmr/identify/windows.py",
        "turn = np.abs(np.remainder(np.diff(q[:, 2]) + np.pi, 2 * np.pi) - np.pi)",
        "turn = np.abs(np.diff(q[:, 2]))",
        (ANSWERS,),
        "odometry's yaw wrapping at ±π cuts a log as if its frame jumped",
    ),
    Mutant(
        "box_muller_radius",
        "diffwmr/_noise.py",
        "radius = jnp.sqrt(-2 * jnp.log(_unit(w0, dtype, open_zero=True)))",
        "radius = jnp.sqrt(-jnp.log(_unit(w0, dtype, open_zero=True)))",
        ("tests/test_noise.py",),
        "every noise σ is 1/√2 of the one asked for",
    ),
)


def apply(mutant, root=ROOT):
    """``(path, original bytes, stat)`` after writing the mutant; ValueError when its snippet
    does not occur exactly once."""
    path = root / mutant.path
    text = path.read_text()
    count = text.count(mutant.original)
    if count != 1:
        found = "snippet not found" if count == 0 else f"snippet found {count} times"
        raise ValueError(f"{mutant.name}: {found} in {mutant.path}")
    original, stat = path.read_bytes(), path.stat()
    path.write_text(text.replace(mutant.original, mutant.replacement))
    return path, original, stat


def restore(path, original, stat):
    path.write_bytes(original)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))


def _pytest(arguments, cache, timeout):
    """``(returncode or None on a timeout, seconds, stdout)`` of a default-suite pytest run."""
    env = {**os.environ, "PYTHONPYCACHEPREFIX": cache, "PYTHONDONTWRITEBYTECODE": "1"}
    command = [sys.executable, "-m", "pytest", "-n", "0", "-q", "-p", "no:cacheprovider"]
    start = time.perf_counter()
    try:
        run = [*command, *arguments]
        out = subprocess.run(
            run, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return None, time.perf_counter() - start, f"timed out after {timeout} s"
    return out.returncode, time.perf_counter() - start, out.stdout or out.stderr[-200:]


def baseline_failures(files, cache, timeout=3 * TIMEOUT_S):
    """The node ids of the tests of ``files`` that fail (or error) with no mutant in."""
    rc, _, out = _pytest(["-rfE", *files], cache, timeout)
    if rc is None:
        raise RuntimeError(f"the baseline run of {files} {out}")
    failed = []
    for line in out.splitlines():
        for mark in ("FAILED ", "ERROR "):
            if line.startswith(mark):
                failed.append(line[len(mark) :].split(" - ")[0].strip())
    return failed


def run_tests(files, cache, deselect=(), timeout=TIMEOUT_S):
    """``(returncode, seconds, last line)`` of the default-suite run of ``files`` (``-x``)."""
    skipped = [a for node in deselect for a in ("--deselect", node)]
    rc, seconds, out = _pytest(["-x", *skipped, *files], cache, timeout)
    lines = [line for line in out.splitlines() if line.strip()]
    return rc, seconds, lines[-1] if lines else ""


def check(mutant, cache, deselect=()):
    """``{name, outcome, seconds, detail}``: killed, survived or error."""
    try:
        path, original, stat = apply(mutant)
    except ValueError as err:
        return {"name": mutant.name, "outcome": "error", "seconds": 0.0, "detail": str(err)}
    if not mutant.tests:
        restore(path, original, stat)
        return {"name": mutant.name, "outcome": "survived", "seconds": 0.0, "detail": "no tests"}
    try:
        rc, seconds, last = run_tests(mutant.tests, cache, deselect)
    finally:
        restore(path, original, stat)
    if rc == 0:
        outcome = "survived"
    elif rc in (1, 2, None):  # a failing test, a collection error (the mutant broke an import)
        outcome = "killed"
    else:
        outcome = "error"
    return {"name": mutant.name, "outcome": outcome, "seconds": seconds, "detail": last}


def _code(names):
    return ", ".join(f"`{name}`" for name in names)


def table(mutants, rows, without=(), deselected=()):
    by_name = {m.name: m for m in mutants}
    counts = {k: sum(r["outcome"] == k for r in rows) for k in ("killed", "survived", "error")}
    lines = [
        "# Mutation check (`python -m experiments.mutation`)",
        "",
        f"{len(rows)} mutants: {counts['killed']} killed, {counts['survived']} survived, "
        f"{counts['error']} errors. Each mutant is put into the tree alone and the test files it "
        "names are run (`python -m pytest -n 0 -x -q FILES`, the default suite's marks)"
        + (f"; left out: {', '.join(without)}." if without else "."),
        "",
        "| mutant | module | what a user would read wrong | tests | outcome | s |",
        "|---|---|---|---|---|---|",
    ]
    if deselected:
        lines[3:3] = ["", f"Failing with no mutant in, so deselected: {_code(deselected)}."]
    for r in rows:
        m = by_name[r["name"]]
        tests = ", ".join(Path(t).name for t in m.tests)
        outcome = r["outcome"] if r["outcome"] != "error" else f"error: {r['detail']}"
        lines.append(
            f"| `{m.name}` | `{m.path}` | {m.why} | {tests} | {outcome} | {r['seconds']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutants")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument(
        "--without", nargs="+", default=(), metavar="FILE", help="leave these test files out"
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help="the results table (markdown)")
    args = parser.parse_args(argv)
    if args.list:
        for m in MUTANTS:
            print(f"{m.name:34} {m.path:30} {m.why}")
        return 0
    names = {m.name for m in MUTANTS}
    unknown = sorted(set(args.only or ()) - names)
    if unknown:
        parser.error(f"--only names no mutant {unknown}; --list lists them")
    chosen = [
        m._replace(tests=tuple(t for t in m.tests if t not in args.without))
        for m in MUTANTS
        if not args.only or m.name in args.only
    ]
    # a SIGTERM unwinds through check's finally too, so the module is restored
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    rows = []
    with tempfile.TemporaryDirectory(prefix="mutation-pycache-") as cache:
        files = sorted({t for m in chosen for t in m.tests})
        deselected = baseline_failures(files, cache) if files else []
        for node in deselected:
            print(f"failing with no mutant, deselected: {node}")
        for m in chosen:
            row = check(m, cache, deselected)
            rows.append(row)
            print(f"{m.name:34} {row['outcome']:9} {row['seconds']:6.0f} s  {row['detail']}")
    args.out.write_text(table(chosen, rows, args.without, deselected))
    print(f"wrote {args.out}")
    return 0 if all(r["outcome"] == "killed" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
